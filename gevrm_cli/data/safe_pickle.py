"""A restricted unpickler for dataset pickles (CALVIN ``.npy`` dicts, Bridge ``.pkl``).

Only plain data may come out: numpy arrays/scalars/dtypes, dict/list/tuple/set, str, bytes,
numbers, None. A pickle that asks to import anything else (``os.system``, a custom class, …) is
refused with :class:`UnsafePickleError` before any of it runs.
"""

from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.data.npz import read_members
from gevrm_cli.errors import DatasetFormatError, UnsafePickleError

# (module, name) pairs a numpy/plain-data pickle legitimately needs.
_ALLOWED = {
    ("builtins", "dict"),
    ("builtins", "list"),
    ("builtins", "tuple"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "str"),
    ("builtins", "bytes"),
    ("builtins", "bytearray"),
    ("builtins", "int"),
    ("builtins", "float"),
    ("builtins", "complex"),
    ("builtins", "bool"),
    ("builtins", "slice"),
    ("collections", "OrderedDict"),
    ("collections", "defaultdict"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy", "bool_"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"),
}


class _PlainDataUnpickler(pickle.Unpickler):
    def __init__(self, file: Any, source: str) -> None:
        super().__init__(file, encoding="latin1")
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED or (module == "numpy.dtypes" and name.endswith("DType")):
            return super().find_class(module, name)
        raise UnsafePickleError(
            self.source, f"pickle refused: it imports {module}.{name}, which is not plain data"
        )


def loads(data: bytes, source: str = "<bytes>") -> Any:
    try:
        return _PlainDataUnpickler(io.BytesIO(data), source).load()
    except UnsafePickleError:
        raise
    except Exception as e:
        raise DatasetFormatError(source, f"corrupt pickle: {type(e).__name__}: {e}") from None


def load_pickle(path: str | Path) -> Any:
    """Read a ``.pkl`` file with the restricted unpickler."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DatasetFormatError(path, f"cannot read: {e.strerror}") from None
    return loads(data, str(path))


def load_npy(path: str | Path) -> Any:
    """``np.load`` for ``.npy`` files that may hold pickled objects (``allow_pickle=True`` in
    CALVIN's code), without executing arbitrary pickles. Returns the array, or the ``.item()`` of a
    0-d object array (CALVIN's dict files)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                _, _, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                _, _, dtype = np.lib.format.read_array_header_2_0(f)
            if not dtype.hasobject:
                f.seek(0)
                return np.load(f, allow_pickle=False)
            obj = loads(f.read(), str(path))
    except (UnsafePickleError, DatasetFormatError):
        raise
    except Exception as e:
        raise DatasetFormatError(path, f"not a readable .npy file: {e}") from None
    if isinstance(obj, np.ndarray) and obj.shape == () and obj.dtype == object:
        return obj.item()
    return obj


def load_npz(path: str | Path, keys: list[str] | None = None) -> dict[str, np.ndarray]:
    """Arrays of an ``.npz`` file (all, or those of ``keys`` present), refusing object arrays; a
    corrupt/truncated file raises DatasetFormatError naming it."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "missing frame file")
    fast = read_members(path, keys)  # CALVIN's frames: 2.7x np.load (data/npz.py)
    if fast is not None:
        return fast
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files if keys is None or k in keys}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
        msg = str(e) or type(e).__name__
        if "allow_pickle" in msg:
            msg = "holds pickled objects (refused)"
        raise DatasetFormatError(path, f"corrupt or truncated npz: {msg}") from None
