"""Which HDF5 filter plugins a file needs, so a user knows whether plain h5py/HDFView can open it.

    needs = plugin_filters(h5py.File("calvin_d.h5"))   # {"blosc": {"id": 32001, "datasets": [...]}}

gzip, shuffle, fletcher32, szip, nbit and scale-offset are built into every HDF5 library. LZF
ships inside h5py only. Everything else (Blosc, Blosc2, Zstd, LZ4, bitshuffle, …) is a dynamically
loaded plugin: h5py finds them after ``import hdf5plugin``, other tools through ``HDF5_PLUGIN_PATH``.
"""

from __future__ import annotations

from typing import Any

import h5py

# HDF5's own filters (H5Zpublic.h): always available.
BUILTIN_FILTERS = {1: "gzip", 2: "shuffle", 3: "fletcher32", 4: "szip", 5: "nbit", 6: "scaleoffset"}
LZF_ID = 32000


def _registered_names() -> dict[int, str]:
    try:
        import hdf5plugin

        return {int(v): k for k, v in hdf5plugin.FILTERS.items()}
    except ImportError:  # pragma: no cover - hdf5plugin is a dependency
        return {}


def dataset_filters(ds: h5py.Dataset) -> list[tuple[int, str]]:
    """(filter id, name) of each filter in a dataset's pipeline, in order."""
    plist = ds.id.get_create_plist()
    out = []
    for i in range(plist.get_nfilters()):
        code, _flags, _values, name = plist.get_filter(i)
        out.append((int(code), name.decode(errors="replace") if isinstance(name, bytes) else str(name)))
    return out


def plugin_filters(f: h5py.File) -> dict[str, dict[str, Any]]:
    """Filters outside HDF5's built-in set, by name: ``{"id", "needs", "datasets"}``.

    ``needs`` says what makes the filter available (``import hdf5plugin``, or h5py for LZF)."""
    names = _registered_names()
    found: dict[str, dict[str, Any]] = {}

    def visit(path: str, obj: Any) -> None:
        if not isinstance(obj, h5py.Dataset):
            return
        for code, raw in dataset_filters(obj):
            if code in BUILTIN_FILTERS:
                continue
            if code == LZF_ID:
                name, needs = "lzf", "h5py (other tools need the LZF plugin)"
            else:
                name = names.get(code, raw or f"filter-{code}")
                needs = "import hdf5plugin" if code in names else f"the HDF5 plugin for filter {code}"
            entry = found.setdefault(name, {"id": code, "needs": needs, "datasets": []})
            entry["datasets"].append(path)

    f.visititems(visit)
    return found


def describe(needs: dict[str, dict[str, Any]]) -> str:
    """One line for `gevrm info`: which plugins the file needs, or that it needs none."""
    if not needs:
        return "none (any HDF5 tool reads it)"
    parts = []
    for name, e in needs.items():
        n = e["datasets"] if isinstance(e["datasets"], int) else len(e["datasets"])
        parts.append(f"{name} (filter {e['id']}, {n} datasets): needs {e['needs']}")
    return "; ".join(parts)
