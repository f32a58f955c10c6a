"""TFRecord shards and ``tf.train.Example`` protobufs, read without TensorFlow.

    records = scan_tfrecord("bridge_dataset-train.tfrecord-00000-of-01024")   # [(offset, length)]
    ex = parse_example(read_record(path, *records[0]))                         # {key: Feature}

Two layers, each small enough to check by eye (docs/bridge_policy.md §1.3):

1. TFRecord framing: ``uint64 len (LE) | uint32 masked_crc32c(len) | data | uint32 masked_crc32c(data)``.
   Both CRCs are verified; a short read or a CRC mismatch is a DatasetFormatError naming the shard
   and the byte offset of the record.
2. A minimal protobuf wire-format decoder for ``tf.train.Example`` (features=1) and
   ``tf.train.SequenceExample`` (context=1, feature_lists=2): Features{map<string, Feature>
   feature=1}, Feature{bytes_list=1 | float_list=2 | int64_list=3}, each list ``repeated value=1``,
   floats and ints either packed or not.

What the features mean for one dataset (``bridge_dataset``) is rlds.py's business.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.errors import DatasetFormatError

try:
    import google_crc32c as _google_crc32c
except ImportError:  # pragma: no cover - a dependency; the numpy path is tested on its own
    _google_crc32c = None

# --------------------------------------------------------------------------------------------
# CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), as TFRecord uses it.


def _make_table() -> np.ndarray:
    table = np.zeros(256, np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table[i] = c
    return table


_TABLE = _make_table()
_TABLE_PY = [int(v) for v in _TABLE]
_ROW = 1024  # bytes per row in the vectorised path


def _crc_update_py(crc: int, data: bytes | memoryview) -> int:
    t = _TABLE_PY
    for b in bytes(data):
        crc = t[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc


@lru_cache(maxsize=4)
def _zero_shift_tables(n: int) -> tuple[list[int], list[int], list[int], list[int]]:
    """Byte-sliced tables of the linear map 'feed n zero bytes' on a raw CRC register."""
    basis = []
    for bit in range(32):
        c = 1 << bit
        for _ in range(n):
            c = _TABLE_PY[c & 0xFF] ^ (c >> 8)
        basis.append(c)
    tables = []
    for byte in range(4):
        tab = []
        for v in range(256):
            acc = 0
            for k in range(8):
                if v >> k & 1:
                    acc ^= basis[byte * 8 + k]
            tab.append(acc)
        tables.append(tab)
    return tables[0], tables[1], tables[2], tables[3]


def _make_table16() -> np.ndarray:
    """Two bytes per lookup: after state c and little-endian word w, the register is
    ``T16[(c ^ w) & 0xFFFF] ^ (c >> 16)`` with T16[x] = T[(T[x0] ^ x1) & 0xFF] ^ (T[x0] >> 8)."""
    x = np.arange(1 << 16, dtype=np.int64)
    t0 = _TABLE.astype(np.int64)[x & 0xFF]
    return (_TABLE.astype(np.int64)[(t0 ^ (x >> 8)) & 0xFF] ^ (t0 >> 8)).astype(np.intp)


_TABLE16 = _make_table16()


def crc32c(data: bytes | memoryview) -> int:
    """CRC-32C of ``data``: google-crc32c's C (SSE4.2/ARMv8 CRC instructions where the CPU has
    them; the record checks are a noticeable share of RLDS decoding, bench/README.md §2.7), else
    :func:`crc32c_numpy`."""
    if _google_crc32c is not None:
        return int(_google_crc32c.value(data))
    return crc32c_numpy(data)


def crc32c_numpy(data: bytes | memoryview) -> int:
    """CRC-32C of ``data`` in numpy (no compiled dependency). Long inputs are cut into 1 KiB rows
    whose raw CRCs (zero initial register) are computed side by side, two bytes per table lookup,
    then chained with the 'feed 1 KiB of zeros' map (CRC linearity); the tail goes byte by byte."""
    view = memoryview(data).cast("B")
    n = len(view)
    crc = 0xFFFFFFFF
    rows = n // _ROW
    if rows >= 16:
        words = np.frombuffer(view[: rows * _ROW], "<u2").reshape(rows, _ROW // 2).T.copy()  # (ROW/2, rows)
        raw = np.zeros(rows, np.intp)
        tmp = np.empty(rows, np.intp)
        for j in range(_ROW // 2):
            np.bitwise_xor(raw, words[j], out=tmp)
            np.bitwise_and(tmp, 0xFFFF, out=tmp)
            np.right_shift(raw, 16, out=raw)
            np.bitwise_xor(raw, np.take(_TABLE16, tmp), out=raw)
        t0, t1, t2, t3 = _zero_shift_tables(_ROW)
        for r in raw.tolist():
            crc = t0[crc & 0xFF] ^ t1[(crc >> 8) & 0xFF] ^ t2[(crc >> 16) & 0xFF] ^ t3[crc >> 24] ^ r
        view = view[rows * _ROW :]
    return _crc_update_py(crc, view) ^ 0xFFFFFFFF


def masked_crc32c(data: bytes | memoryview) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


# --------------------------------------------------------------------------------------------
# TFRecord framing


def scan_tfrecord(path: str | Path) -> list[tuple[int, int]]:
    """(offset, length) of every record in a shard; checks each length header's CRC and that the
    file holds every record it announces (a truncated shard is an error at the record's offset)."""
    path = Path(path)
    out: list[tuple[int, int]] = []
    size = path.stat().st_size
    with open(path, "rb") as f:
        off = 0
        while off < size:
            head = f.read(12)
            if len(head) < 12:
                raise DatasetFormatError(
                    path, f"truncated TFRecord header at byte offset {off} (file is {size} bytes)"
                )
            (length,) = struct.unpack("<Q", head[:8])
            (crc,) = struct.unpack("<I", head[8:])
            if masked_crc32c(head[:8]) != crc:
                raise DatasetFormatError(
                    path,
                    f"corrupt TFRecord length header at byte offset {off} (CRC mismatch): not a TFRecord file?",
                )
            end = off + 12 + length + 4
            if end > size:
                raise DatasetFormatError(
                    path,
                    f"truncated TFRecord record at byte offset {off}: needs {length + 16} bytes, {size - off} left",
                )
            out.append((off, length))
            f.seek(end)
            off = end
    return out


def read_record(path: str | Path, offset: int, length: int) -> bytes:
    """The data of the record at ``offset`` (from :func:`scan_tfrecord`), CRC-checked."""
    with open(path, "rb") as f:
        f.seek(offset + 12)
        data = f.read(length)
        tail = f.read(4)
    if len(data) != length or len(tail) != 4:
        raise DatasetFormatError(path, f"truncated TFRecord record at byte offset {offset}")
    if masked_crc32c(data) != struct.unpack("<I", tail)[0]:
        raise DatasetFormatError(path, f"corrupt TFRecord record at byte offset {offset} (data CRC mismatch)")
    return data


# --------------------------------------------------------------------------------------------
# Protobuf wire format (varint=0, fixed64=1, length-delimited=2, fixed32=5)


class _WireError(ValueError):
    pass


def _varint(buf: memoryview, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        if i >= len(buf):
            raise _WireError("truncated varint")
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7
        if shift > 63:
            raise _WireError("varint too long")


def _fields(buf: memoryview) -> list[tuple[int, int, Any]]:
    """(field number, wire type, value) of one message; LEN values are memoryviews."""
    out = []
    i = 0
    n = len(buf)
    while i < n:
        key, i = _varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 1:
            if i + 8 > n:
                raise _WireError("truncated fixed64")
            v, i = buf[i : i + 8], i + 8
        elif wt == 2:
            ln, i = _varint(buf, i)
            if i + ln > n:
                raise _WireError("truncated length-delimited field")
            v, i = buf[i : i + ln], i + ln
        elif wt == 5:
            if i + 4 > n:
                raise _WireError("truncated fixed32")
            v, i = buf[i : i + 4], i + 4
        else:
            raise _WireError(f"unsupported wire type {wt}")
        out.append((num, wt, v))
    return out


@dataclass
class Feature:
    """One tf.train.Feature: ``kind`` is 'bytes', 'float' or 'int64'; ``value`` a list of bytes or
    a 1-D numpy array."""

    kind: str
    value: Any

    def __len__(self) -> int:
        return len(self.value)


def _to_signed(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


def _parse_feature(buf: memoryview) -> Feature:
    kinds = {1: "bytes", 2: "float", 3: "int64"}
    feats = _fields(buf)
    if not feats:
        return Feature("bytes", [])  # an empty Feature (no list set)
    num, _, lst = feats[-1]
    if num not in kinds:
        raise _WireError(f"unknown Feature field {num}")
    kind = kinds[num]
    if kind == "bytes":
        return Feature(kind, [bytes(v) for n_, _, v in _fields(lst) if n_ == 1])
    if kind == "float":
        parts = []
        for n_, wt, v in _fields(lst):
            if n_ != 1:
                continue
            if wt not in (2, 5):
                raise _WireError(f"float_list value with wire type {wt}")
            parts.append(np.frombuffer(v, "<f4"))  # packed (wt 2) or one fixed32 (wt 5)
        return Feature(kind, np.concatenate(parts) if parts else np.zeros(0, np.float32))
    vals: list[int] = []
    for n_, wt, v in _fields(lst):
        if n_ != 1:
            continue
        if wt == 0:
            vals.append(_to_signed(v))
        else:
            j = 0
            while j < len(v):
                x, j = _varint(v, j)
                vals.append(_to_signed(x))
    return Feature(kind, np.asarray(vals, dtype=np.int64))


def _parse_features(buf: memoryview) -> dict[str, Feature]:
    out: dict[str, Feature] = {}
    for num, _, entry in _fields(buf):
        if num != 1:
            continue
        key, value = "", memoryview(b"")
        for n_, _, v in _fields(entry):
            if n_ == 1:
                key = bytes(v).decode("utf-8")
            elif n_ == 2:
                value = v
        out[key] = _parse_feature(value)
    return out


def parse_example(data: bytes, sequence: bool | None = None) -> tuple[dict[str, Feature], int | None]:
    """Decode a serialized Example (or SequenceExample) into ``{key: Feature}``.

    For a SequenceExample, context features are returned as is and each feature list is
    concatenated over its steps (the same flat layout TFDS writes into an Example); the second
    return value is then the step count of the longest feature list, else None."""
    buf = memoryview(data)
    try:
        top = _fields(buf)
        has_lists = any(num == 2 for num, _, _ in top)
        if sequence is None:
            sequence = has_lists
        feats: dict[str, Feature] = {}
        steps: int | None = None
        for num, _, v in top:
            if num == 1:
                feats.update(_parse_features(v))
            elif num == 2 and sequence:
                steps = 0
                for n_, _, entry in _fields(v):
                    if n_ != 1:
                        continue
                    key, items = "", []
                    for k, _, x in _fields(entry):
                        if k == 1:
                            key = bytes(x).decode("utf-8")
                        elif k == 2:
                            items = [_parse_feature(f) for m, _, f in _fields(x) if m == 1]
                    steps = max(steps, len(items))
                    feats[key] = _concat(items)
    except (_WireError, UnicodeDecodeError) as e:
        raise ValueError(f"not a tf.train.Example: {e}") from None
    return feats, steps


def _concat(items: list[Feature]) -> Feature:
    if not items:
        return Feature("bytes", [])
    kind = items[0].kind
    if kind == "bytes":
        return Feature(kind, [b for f in items for b in f.value])
    return Feature(kind, np.concatenate([np.asarray(f.value) for f in items]))
