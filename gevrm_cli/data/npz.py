"""Reading ``.npz`` members straight from the zip bytes: CALVIN's per-frame files, fast.

``np.load`` on an npz opens each member through :mod:`zipfile`, copies it through 256 KB reads
and parses each ``.npy`` header; for CALVIN's small per-frame files (~15 members,
``np.savez_compressed``) that overhead was half of the read (bench/README.md §2.5). Members are
inflated with ISA-L (python-isal) where it is installed, else zlib.

:func:`read_members` reads the file once, walks the central directory with :mod:`struct`,
inflates the wanted members with :mod:`zlib`, checks their CRC-32 and views the arrays. It
returns ``None`` for anything it does not handle exactly as numpy would (zip64, encryption,
other compression methods, non-``.npy`` members, unusual headers), and the caller falls back to
``np.load``; dtypes holding Python objects are refused either way.
"""

from __future__ import annotations

import ast
import math
import re
import struct
import zlib
from pathlib import Path

import numpy as np

from gevrm_cli.errors import DatasetFormatError

try:  # ISA-L's inflate: faster than zlib, same bytes out (bench/README.md §2.5)
    from isal.isal_zlib import decompress as _inflate
    from isal.isal_zlib import error as _InflateError
except ImportError:  # pragma: no cover - isal is a dependency; a platform without its wheel
    from zlib import decompress as _inflate
    from zlib import error as _InflateError

_EOCD = b"PK\x05\x06"
_CENTRAL = struct.Struct("<IHHHHHHIIIHHHHHII")  # central directory file header, 46 bytes
_LOCAL_NAME = struct.Struct("<HH")  # name and extra lengths at offset 26 of a local header
_NPY_MAGIC = b"\x93NUMPY"
_HEADER = re.compile(r"\{'descr': '([^']+)', 'fortran_order': (True|False), 'shape': \(([\d, ]*)\), \}\s*$")


class _UnhandledError(Exception):
    """Something np.load should decide."""


def _array(buf: bytes | memoryview, path: Path, name: str) -> np.ndarray:
    if bytes(buf[:6]) != _NPY_MAGIC or len(buf) < 10:
        raise _UnhandledError
    major = buf[6]
    if major == 1:
        (hlen,), start = struct.unpack_from("<H", buf, 8), 10
    elif major in (2, 3):
        (hlen,), start = struct.unpack_from("<I", buf, 8), 12
    else:
        raise _UnhandledError
    try:
        text = bytes(buf[start : start + hlen]).decode("utf8" if major == 3 else "latin1")
        m = _HEADER.match(text)
        if m:  # the layout numpy writes: a regex is much faster than literal_eval
            descr, fortran, shape = m[1], m[2] == "True", tuple(int(s) for s in m[3].split(",") if s.strip())
        else:
            header = ast.literal_eval(text)
            descr, fortran = header["descr"], bool(header["fortran_order"])
            shape = tuple(int(s) for s in header["shape"])
        dtype = np.dtype(descr)
    except (ValueError, SyntaxError, KeyError, TypeError, UnicodeDecodeError):
        raise _UnhandledError from None
    if dtype.hasobject:
        raise DatasetFormatError(path, f"corrupt or truncated npz: {name} holds pickled objects (refused)")
    count = math.prod(shape)
    offset = start + hlen
    if offset + count * dtype.itemsize != len(buf):
        raise _UnhandledError
    # A copy, so callers get writable arrays as from np.load (the inflated bytes are read-only).
    flat = np.frombuffer(buf, dtype, count, offset).copy()
    return flat.reshape(shape[::-1]).T if fortran else flat.reshape(shape)


def read_members(path: Path, keys: list[str] | None = None) -> dict[str, np.ndarray] | None:
    """The arrays of ``path`` (all, or those named in ``keys``) in member order, or None where
    np.load should read the file. Damage it can see (a bad CRC, a truncated member) raises
    DatasetFormatError naming the file."""
    data = path.read_bytes()
    end = data.rfind(_EOCD, max(0, len(data) - 65_557))  # the record, within the comment limit
    if end < 0 or end + 22 > len(data):
        return None
    entries, _, offset = struct.unpack_from("<HII", data, end + 10)
    out: dict[str, np.ndarray] = {}
    p = offset
    try:
        for _ in range(entries):
            fields = _CENTRAL.unpack_from(data, p)
            sig, flags, method, crc, csize, usize = (
                fields[0],
                fields[3],
                fields[4],
                fields[7],
                fields[8],
                fields[9],
            )
            nlen, elen, clen, local = fields[10], fields[11], fields[12], fields[16]
            if (
                sig != 0x02014B50
                or flags & 0x1
                or method not in (0, 8)
                or 0xFFFFFFFF in (csize, usize, local)
            ):
                return None  # not a central header, encrypted, another method, or zip64
            name = data[p + 46 : p + 46 + nlen].decode("utf8" if flags & 0x800 else "cp437")
            p += 46 + nlen + elen + clen
            if not name.endswith(".npy") or name[:-4] in out:
                return None  # np.load hands non-.npy members back as bytes
            key = name[:-4]
            if keys is not None and key not in keys:
                continue
            if data[local : local + 4] != b"PK\x03\x04":
                raise _UnhandledError
            n2, e2 = _LOCAL_NAME.unpack_from(data, local + 26)
            start = local + 30 + n2 + e2
            raw = memoryview(data)[start : start + csize]
            if len(raw) != csize:
                raise DatasetFormatError(path, f"corrupt or truncated npz: member {name} is cut short")
            try:
                buf = _inflate(raw, -15, usize) if method == 8 else raw
            except (_InflateError, zlib.error) as e:
                raise DatasetFormatError(path, f"corrupt or truncated npz: member {name}: {e}") from None
            if len(buf) != usize or zlib.crc32(buf) != crc:
                raise DatasetFormatError(path, f"corrupt or truncated npz: bad CRC-32 in member {name}")
            out[key] = _array(buf, path, name)
    except (_UnhandledError, struct.error):
        return None
    return out


__all__ = ["read_members"]
