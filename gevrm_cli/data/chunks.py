"""Direct reads and writes of uint8 camera datasets: chunk bytes straight from a memory map of
the file, Blosc (de)compression through c-blosc's thread-safe context API, and the HWC → CHW
split from the cache-resident chunk into the caller's output. The writing side (whole chunks
compressed here and stored with ``write_direct_chunk``) is :mod:`gevrm_cli.data.appender`.

Why not h5py: a hyperslab read through HDF5 copies every chunk three times (file → filter buffer
→ chunk cache → the selection) under HDF5's global lock. Here a chunk is read once (from the page
cache, through the memory map), decompressed once into a reused chunk-sized scratch buffer, and
split from there into the output while it is still in cache (figures: bench/README.md §2.1).

Only layouts whose bytes are plain frames are read this way: contiguous storage, or chunks of
whole frames ``(c, H, W, C)`` that are stored raw or through the Blosc filter (id 32001; any
Blosc compressor: lz4 is the default, zstd too). Everything else (gzip, lzf, shuffle filters,
unallocated chunks, no c-blosc) is left to h5py: :func:`direct_camera` returns None and the caller
keeps its h5py path. c-blosc comes from hdf5plugin's own filter library (it exports the
``blosc_*`` API); nothing else is loaded.
"""

from __future__ import annotations

import ctypes
import logging
import mmap
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

import cv2
import h5py
import numpy as np

from gevrm_cli.errors import DatasetFormatError

log = logging.getLogger(__name__)

BLOSC_FILTER = 32001


@lru_cache(maxsize=1)
def blosc_lib() -> ctypes.CDLL | None:
    """c-blosc from hdf5plugin's Blosc filter library, or None (then h5py decodes)."""
    try:
        import hdf5plugin
    except ImportError:  # pragma: no cover - hdf5plugin is a dependency
        return None
    try:
        lib = ctypes.CDLL(str(Path(hdf5plugin.PLUGIN_PATH) / "libh5blosc.so"))
        dec = lib.blosc_decompress_ctx
        sizes = lib.blosc_cbuffer_sizes
    except (OSError, AttributeError) as e:
        log.info("direct Blosc reads disabled (%s): h5py decodes", e)
        return None
    # int blosc_decompress_ctx(const void *src, void *dest, size_t destsize, int numinternalthreads)
    dec.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    dec.restype = ctypes.c_int
    # void blosc_cbuffer_sizes(const void *cbuffer, size_t *nbytes, size_t *cbytes, size_t *blocksize)
    sizes.argtypes = [ctypes.c_void_p] + [ctypes.POINTER(ctypes.c_size_t)] * 3
    sizes.restype = None
    try:
        comp, names = lib.blosc_compress_ctx, lib.blosc_compcode_to_compname
    except AttributeError as e:
        log.info("direct Blosc reads disabled (%s): h5py decodes", e)
        return None
    # int blosc_compress_ctx(int clevel, int doshuffle, size_t typesize, size_t nbytes,
    #     const void *src, void *dest, size_t destsize, const char *compressor,
    #     size_t blocksize, int numinternalthreads)
    comp.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_size_t, ctypes.c_size_t, ctypes.c_void_p]
    comp.argtypes += [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_int]
    comp.restype = ctypes.c_int
    # int blosc_compcode_to_compname(int compcode, const char **compname)
    names.argtypes = [ctypes.c_int, ctypes.POINTER(ctypes.c_char_p)]
    names.restype = ctypes.c_int
    return lib


class FileMap:
    """A read-only memory map of a whole file, opened lazily (one per process)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._arr: np.ndarray | None = None
        self._mm: mmap.mmap | None = None

    @property
    def array(self) -> np.ndarray:
        if self._arr is None:
            with open(self.path, "rb") as fh:
                self._mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            self._arr = np.frombuffer(self._mm, np.uint8)
        return self._arr

    def close(self) -> None:
        self._arr = None
        if self._mm is not None:
            try:
                self._mm.close()
            except BufferError:  # a view handed out is still alive; the map goes with it
                pass
            self._mm = None


def _split_into(src: np.ndarray, out: np.ndarray) -> None:
    """(t, H, W, C) uint8 → ``out`` (t, C, H, W) in one pass (OpenCV writes the strided planes)."""
    t, h, w, c = src.shape
    if t == 0:
        return
    if c == 1:
        out[:, 0] = src[..., 0]
        return
    planes = [out[:, k].reshape(t, h * w) for k in range(c)]
    got = cv2.split(src.reshape(t, h * w, c), planes)
    for k, g in enumerate(got):  # OpenCV reallocates when it dislikes a destination: copy then
        if not np.may_share_memory(g, out):
            out[:, k] = g.reshape(t, h, w)


class DirectCamera:
    """Rows of one uint8 (N, H, W, C) camera dataset read without HDF5 (see the module doc)."""

    def __init__(
        self,
        fmap: FileMap,
        shape: tuple[int, ...],
        chunk_rows: int,
        offsets: np.ndarray,
        sizes: np.ndarray,
        raw: np.ndarray,
        threads: int = 1,
    ) -> None:
        self.fmap = fmap
        self.n, self.frame = int(shape[0]), tuple(int(s) for s in shape[1:])
        self.rows = int(chunk_rows)
        self.frame_bytes = int(np.prod(self.frame))
        self.chunk_bytes = self.rows * self.frame_bytes
        self.offsets, self.sizes, self.raw = offsets, sizes, raw
        self.threads = max(1, int(threads))
        self._scratch: np.ndarray | None = None  # one decompressed chunk, allocated on first use
        self._scratch_chunk = -1  # which chunk the scratch holds (the goal frame often reuses it)
        self._lib = blosc_lib() if not raw.all() else None

    def _chunk(self, ci: int, into: np.ndarray | None = None) -> np.ndarray:
        """Chunk ``ci`` as (rows, H, W, C): a view of the map (stored raw), else decompressed into
        ``into`` (a C-contiguous chunk-sized array) or into the reused scratch buffer."""
        off, size = int(self.offsets[ci]), int(self.sizes[ci])
        mm = self.fmap.array
        if off + (self.chunk_bytes if self.raw[ci] else size) > len(mm):
            raise DatasetFormatError(
                self.fmap.path, f"chunk {ci} at byte {off} lies beyond the end of the file"
            )
        if self.raw[ci]:
            return mm[off : off + self.chunk_bytes].reshape(self.rows, *self.frame)
        if into is None:
            if self._scratch_chunk == ci:
                return self._scratch
            if self._scratch is None:
                self._scratch = np.empty((self.rows, *self.frame), np.uint8)
            self._scratch_chunk = -1
            into = self._scratch
        assert self._lib is not None  # raw.all() is False only with c-blosc loaded (direct_camera)
        # The header's sizes first: a damaged one must not send c-blosc past the stored chunk.
        nbytes, cbytes, block = ctypes.c_size_t(), ctypes.c_size_t(), ctypes.c_size_t()
        src = mm[off:].ctypes.data
        self._lib.blosc_cbuffer_sizes(src, ctypes.byref(nbytes), ctypes.byref(cbytes), ctypes.byref(block))
        if size < 16 or nbytes.value != self.chunk_bytes or cbytes.value > size:
            raise DatasetFormatError(
                self.fmap.path,
                f"Blosc chunk {ci} at byte {off}: header says {nbytes.value} bytes from "
                f"{cbytes.value}, expected {self.chunk_bytes} from at most {size}",
            )
        got = self._lib.blosc_decompress_ctx(src, into.ctypes.data, self.chunk_bytes, self.threads)
        if got != self.chunk_bytes:
            raise DatasetFormatError(
                self.fmap.path,
                f"Blosc chunk {ci} at byte {off} decoded to {got} bytes, expected {self.chunk_bytes}",
            )
        if into is self._scratch:
            self._scratch_chunk = ci
        return into

    def _pieces(
        self, start: int, count: int, step: int, out: np.ndarray | None = None
    ) -> Iterator[tuple[int, np.ndarray, bool]]:
        """(output row, frames, already in ``out``) runs covering rows start, start+step, ...
        (count of them). A run may view the scratch buffer: use it before asking for the next
        one. With ``out`` (the (count, H, W, C) destination), whole chunks are decompressed
        straight into it."""
        if count <= 0:
            return
        last = start + (count - 1) * step
        if start < 0 or last >= self.n:
            raise IndexError(f"rows {start}..{last} outside 0..{self.n - 1}")
        i = 0
        while i < count:
            row = start + i * step
            ci = row // self.rows
            end_row = (ci + 1) * self.rows  # first row of the next chunk
            k = min(count - i, (end_row - row + step - 1) // step)  # output rows this chunk holds
            local = row - ci * self.rows
            if out is not None and step == 1 and k == self.rows and not self.raw[ci]:
                yield i, self._chunk(ci, out[i : i + k]), True
            else:
                yield i, self._chunk(ci)[local : local + (k - 1) * step + 1 : step], False
            i += k

    def read_chw(self, start: int, count: int, step: int = 1) -> np.ndarray:
        """uint8 (count, C, H, W) for rows start, start+step, ...: each chunk is split into the
        output straight from the memory map (stored raw) or from the chunk-sized scratch it was
        decompressed into, while those bytes are still in cache. Staging the whole window first
        and splitting it after reads every byte from RAM twice (bench/README.md §2.1)."""
        h, w, c = self.frame
        out = np.empty((count, c, h, w), np.uint8)
        for o, frames, _ in self._pieces(start, count, step):
            _split_into(frames, out[o : o + len(frames)])
        return out

    def read_hwc(self, start: int, count: int, step: int = 1, out: np.ndarray | None = None) -> np.ndarray:
        """uint8 (count, H, W, C) for rows start, start+step, ... (into ``out`` if given)."""
        if out is None:
            out = np.empty((count, *self.frame), np.uint8)
        for o, frames, done in self._pieces(start, count, step, out):
            if not done:
                out[o : o + len(frames)] = frames
        return out


def _storage(ds: h5py.Dataset) -> tuple[int, np.ndarray, np.ndarray, np.ndarray] | None:
    """(chunk rows, byte offsets, stored sizes, stored-raw flags) per chunk, or None if this
    dataset's bytes are not plain (or Blosc-compressed) whole frames."""
    n = int(ds.shape[0])
    frame_bytes = int(np.prod(ds.shape[1:]))
    if ds.chunks is None:  # contiguous: one "chunk" of all rows
        off = ds.id.get_offset()
        if off is None or n == 0:
            return None
        return max(1, n), np.array([off], np.int64), np.array([n * frame_bytes], np.int64), np.ones(1, bool)
    if tuple(ds.chunks[1:]) != tuple(ds.shape[1:]):
        return None
    dcpl = ds.id.get_create_plist()
    codes = [dcpl.get_filter(i)[0] for i in range(dcpl.get_nfilters())]
    if codes not in ([], [BLOSC_FILTER]):
        return None
    if codes and blosc_lib() is None:
        return None
    rows = int(ds.chunks[0])
    n_chunks = -(-n // rows)
    offsets = np.full(n_chunks, -1, np.int64)
    sizes = np.zeros(n_chunks, np.int64)
    raw = np.ones(n_chunks, bool)

    def visit(info: h5py.h5d.StoreInfo) -> None:
        ci = int(info.chunk_offset[0]) // rows
        if ci < n_chunks:
            offsets[ci], sizes[ci] = info.byte_offset, info.size
            # bit 0 set: the (optional) Blosc filter was skipped for this chunk, stored as is
            raw[ci] = not codes or bool(info.filter_mask & 1)

    ds.id.chunk_iter(visit)
    if (offsets < 0).any():  # chunks never written read as the fill value: leave that to HDF5
        return None
    return rows, offsets, sizes, raw


def direct_camera(ds: h5py.Dataset, fmap: FileMap, threads: int = 1) -> DirectCamera | None:
    """A :class:`DirectCamera` for ``ds``, or None where h5py must decode (see the module doc)."""
    if ds.dtype != np.uint8 or ds.ndim != 4:
        return None
    try:
        layout = _storage(ds)
    except (AttributeError, RuntimeError, ValueError) as e:  # an h5py/HDF5 without chunk_iter
        log.info("direct reads of %s disabled: %s", ds.name, e)
        return None
    if layout is None:
        return None
    rows, offsets, sizes, raw = layout
    return DirectCamera(fmap, tuple(ds.shape), rows, offsets, sizes, raw, threads)


__all__ = [
    "BLOSC_FILTER",
    "DirectCamera",
    "FileMap",
    "blosc_lib",
    "direct_camera",
]
