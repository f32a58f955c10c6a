"""Appends to uint8 camera datasets chunk by chunk, written with ``write_direct_chunk``
(:class:`ChunkAppender`): the writing side of :mod:`gevrm_cli.data.chunks`.

Why not h5py's writes: whole chunks compressed here through c-blosc's context API (which releases
the GIL, so a thread pool compresses while the writer goes on) skip HDF5's chunk cache and its
filter pipeline; 4-10 % faster in one process, and the compression can use the cores that a
``--workers`` ingest lent (bench/README.md).
"""

from __future__ import annotations

import ctypes
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor

import h5py
import numpy as np

from gevrm_cli.data.chunks import BLOSC_FILTER, blosc_lib
from gevrm_cli.data.stats import all_zero

BLOSC_MAX_OVERHEAD = 16  # c-blosc's header: a chunk never grows by more (it is stored "memcpyed")


def compress_chunk(
    frames: np.ndarray, params: tuple[bytes, int, int] | None, out: np.ndarray | None = None
) -> np.ndarray:
    """The bytes (1-D uint8) HDF5 stores for one whole chunk of uint8 frames: c-blosc with
    ``params`` (compressor, clevel, shuffle), as the Blosc filter writes them, or raw (``params``
    None). With ``out``, the result is a view of it (valid until its next use)."""
    src = np.ascontiguousarray(frames, dtype=np.uint8)
    if params is None:
        return src.reshape(-1)
    lib = blosc_lib()
    if lib is None:  # ChunkAppender.for_dataset checks this first
        raise RuntimeError("c-blosc is not available")
    # Room for exactly nbytes + 16: c-blosc then either compresses into it or stores the chunk
    # as is. (Given more, it keeps compressed output that is larger than the input.)
    need = src.nbytes + BLOSC_MAX_OVERHEAD
    if out is None:
        out = np.empty(need, np.uint8)
    elif len(out) < need or not out.flags.c_contiguous:
        raise ValueError(f"output buffer of {len(out)} bytes, need {need} contiguous")
    name, level, shuffle = params
    n = lib.blosc_compress_ctx(
        level, shuffle, 1, src.nbytes, src.ctypes.data, out.ctypes.data, need, name, 0, 1
    )
    if n <= 0:  # cannot happen with the overhead reserved; never write a bad chunk
        raise RuntimeError(f"c-blosc failed to compress a chunk ({n})")
    return out[:n]


def blosc_params(ds: h5py.Dataset) -> tuple[bytes, int, int] | bool | None:
    """(compressor, clevel, shuffle) of a dataset stored with Blosc alone, None if it has no
    filter, False if its chunks cannot be written here (other filters, or no c-blosc)."""
    dcpl = ds.id.get_create_plist()
    filters = [dcpl.get_filter(i) for i in range(dcpl.get_nfilters())]
    if not filters:
        return None
    lib = blosc_lib()
    if len(filters) != 1 or filters[0][0] != BLOSC_FILTER or lib is None or len(filters[0][2]) < 7:
        return False
    cd = filters[0][2]  # hdf5-blosc's cd_values: versions, typesize, chunk bytes, clevel, shuffle, code
    name = ctypes.c_char_p()
    if lib.blosc_compcode_to_compname(int(cd[6]), ctypes.byref(name)) < 0 or not name.value:
        return False
    return (name.value, int(cd[4]), int(cd[5]))


class ChunkAppender:
    """Appends rows to a uint8 (N, H, W, C) camera dataset chunk by chunk, written with
    ``write_direct_chunk``: whole chunks are compressed here (c-blosc, with the dataset's own
    compressor, level and shuffle) or written raw, and never pass through HDF5's chunk cache.

    Rows that do not yet fill a chunk wait in a carry buffer; :meth:`flush` writes them through
    h5py (a partial chunk, as HDF5 stores the last one anyway), and the next :meth:`append`
    completes that chunk and replaces it directly. With a ``pool``, chunks are compressed on its
    threads (c-blosc releases the GIL) and written in order as they finish: in a 2-worker ingest
    the writer is the serial stage and compression was half of its CPU.
    """

    def __init__(
        self, ds: h5py.Dataset, params: tuple[bytes, int, int] | None, pool: ThreadPoolExecutor | None = None
    ) -> None:
        self.ds, self.params = ds, params  # params: (compressor, clevel, shuffle), None = raw
        self.rows = int(ds.chunks[0])
        self.frame = tuple(int(s) for s in ds.shape[1:])
        self.chunk_bytes = self.rows * int(np.prod(self.frame))
        self._carry = np.empty((self.rows, *self.frame), np.uint8)
        self._carry_n = 0  # rows held, from the chunk boundary ``self._carry_row``
        self._carry_row = -1
        self._out = np.empty(self.chunk_bytes + BLOSC_MAX_OVERHEAD, np.uint8)
        self._zero: np.ndarray | None = None  # the stored bytes of an all-zero chunk, once made
        self._zero_base: object = None  # the zero frame behind the last broadcast view written
        self._pool = pool if params is not None else None
        self._pending: deque[tuple[int, Future[np.ndarray]]] = deque()
        self._max_pending = 8  # chunks in flight: bounded memory
        # Each chunk in flight gets its own output (and carry copy) from a ring made on first
        # use. A fresh np.empty per chunk was mmapped and page-faulted every time: in a 2-worker
        # CALVIN ingest 21 000 faults and a quarter of the writer's CPU. At most max_pending + 1
        # chunks are undrained when the next is submitted, so a ring one longer never reuses a
        # buffer a thread or the drain still reads.
        self._ring: list[tuple[np.ndarray, np.ndarray]] = []
        self._ring_next = 0

    def _write_chunk(self, row: int, frames: np.ndarray) -> None:
        if frames.strides[0] == 0 and (frames.base is self._zero_base or all_zero(frames)):
            # An all-zero camera (transfer.Zeros, a broadcast view): every chunk is the same bytes,
            # and the frame behind the view is checked once per block, not once per chunk.
            self._zero_base = frames.base
            if self._zero is None:
                self._zero = compress_chunk(np.zeros(frames.shape, np.uint8), self.params).copy()
            self.ds.id.write_direct_chunk((row, 0, 0, 0), self._zero)
            return
        if self._pool is None:
            self.ds.id.write_direct_chunk((row, 0, 0, 0), compress_chunk(frames, self.params, self._out))
            return
        if not self._ring:
            self._ring = [
                (np.empty_like(self._out), np.empty_like(self._carry)) for _ in range(self._max_pending + 2)
            ]
        out, copy = self._ring[self._ring_next % len(self._ring)]
        self._ring_next += 1
        if frames is self._carry:  # the carry buffer is reused at once: the thread gets a copy
            np.copyto(copy, frames)
            frames = copy
        self._pending.append((row, self._pool.submit(compress_chunk, frames, self.params, out)))
        self._drain(block=len(self._pending) > self._max_pending)

    def _drain(self, block: bool = False, everything: bool = False) -> None:
        """Write finished chunks in order (waiting for the oldest when ``block``, for all when
        ``everything``)."""
        while self._pending and (everything or block or self._pending[0][1].done()):
            row, fut = self._pending.popleft()
            self.ds.id.write_direct_chunk((row, 0, 0, 0), fut.result())
            block = False

    def append(self, n0: int, frames: np.ndarray) -> None:
        """Write ``frames`` at rows ``n0`` … (the dataset is already resized to hold them)."""
        t = len(frames)
        if t == 0:
            return
        first = n0 - n0 % self.rows  # chunk boundary at or before n0
        if self._carry_row != first or self._carry_row + self._carry_n != n0:
            # No carry for this chunk (first append, or after a resume): what is stored is it.
            self._carry_row, self._carry_n = first, n0 - first
            if self._carry_n:
                self.ds.read_direct(self._carry, np.s_[first:n0], np.s_[: self._carry_n])
        i = 0
        if self._carry_n:  # complete the carried chunk
            k = min(t, self.rows - self._carry_n)
            self._carry[self._carry_n : self._carry_n + k] = frames[:k]
            self._carry_n += k
            i = k
            if self._carry_n < self.rows:
                return
            self._write_chunk(self._carry_row, self._carry)
            self._carry_row, self._carry_n = self._carry_row + self.rows, 0
        while t - i >= self.rows:
            self._write_chunk(n0 + i, frames[i : i + self.rows])
            i += self.rows
        self._carry_row = n0 + i
        self._carry_n = t - i
        self._carry[: self._carry_n] = frames[i:]

    def wait(self) -> None:
        """Write every chunk in flight (after this no thread reads the appended frames)."""
        self._drain(everything=True)

    def flush(self) -> None:
        """Write every chunk in flight, and store the carried rows (a partial chunk, through h5py),
        so everything appended is in the file."""
        self.wait()
        if self._carry_n:
            self.ds[self._carry_row : self._carry_row + self._carry_n] = self._carry[: self._carry_n]

    @staticmethod
    def for_dataset(ds: h5py.Dataset, pool: ThreadPoolExecutor | None = None) -> ChunkAppender | None:
        """An appender for a chunked uint8 camera dataset stored raw or with Blosc alone, or None
        (other filters, or no c-blosc: h5py writes)."""
        if ds.dtype != np.uint8 or ds.ndim != 4 or ds.chunks is None or tuple(ds.chunks[1:]) != ds.shape[1:]:
            return None
        params = blosc_params(ds)
        return None if params is False else ChunkAppender(ds, params, pool)  # type: ignore[arg-type]


__all__ = ["BLOSC_MAX_OVERHEAD", "ChunkAppender", "blosc_params", "compress_chunk"]
