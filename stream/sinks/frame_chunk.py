"""One frame as the stored chunk of ``/frames/image``: byte shuffle + deflate, done here instead of in HDF5.

``/frames/image`` keeps HDF5's standard filter pipeline (shuffle, then deflate level 1: any HDF5 1.10
tool reads it without plug-ins). Through that pipeline a 512² uint16 frame costs the aggregator about
40 ms (HDF5's shuffle and zlib, on the writer's one thread); the same chunk built here — numpy's byte
transpose, then ISA-L's deflate (python-isal, an ordinary zlib stream) — costs about 3 ms and is written
with ``write_direct_chunk``, so the bytes on disk decode through the very same filters
(``tools/bench_frame_write.py`` measures both; tests/test_frame_chunk.py reads them back exactly, also
with h5dump). Without python-isal, Python's zlib builds the same stream, slower.
"""

from __future__ import annotations

from typing import Any

import h5py
import numpy as np

try:
    from isal import isal_zlib as _deflater

    DEFLATE_LEVEL = 2
    """ISA-L's level 2 of 0..3: at 512² as fast as its level 1 and as small as zlib's level 1 (level 0 can expand)."""
except ImportError:  # pragma: no cover - python-isal is a dependency; Python's zlib makes the same format
    import zlib as _deflater

    DEFLATE_LEVEL = 1

DEFLATE = h5py.h5z.FILTER_DEFLATE
SHUFFLE = h5py.h5z.FILTER_SHUFFLE


def shuffled(image: np.ndarray) -> bytes:
    """The bytes of ``image`` as HDF5's shuffle filter lays them out: every element's byte 0, then byte 1, ..."""
    a = np.ascontiguousarray(image)
    size = a.dtype.itemsize
    if size == 1:
        return a.tobytes()
    return np.ascontiguousarray(a.view(np.uint8).reshape(-1, size).T).tobytes()


def deflated_chunk(image: np.ndarray) -> bytes:
    """``image`` shuffled and deflated: what HDF5's shuffle + deflate filters store for it (any level decodes)."""
    return _deflater.compress(shuffled(image), DEFLATE_LEVEL)


def direct_writable(ds: h5py.Dataset) -> bool:
    """True when ``ds`` holds one frame per chunk through exactly shuffle then deflate (as `deflated_chunk` makes)."""
    if ds.chunks is None or ds.chunks[0] != 1 or tuple(ds.chunks[1:]) != tuple(ds.shape[1:]):
        return False
    plist = ds.id.get_create_plist()
    filters = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
    return filters == [SHUFFLE, DEFLATE]


def write_chunk(ds: h5py.Dataset, row: int, chunk: bytes) -> None:
    """Store ``chunk`` (from `deflated_chunk`) as row ``row`` of ``ds`` (already resized to hold it)."""
    offset: tuple[Any, ...] = (row,) + (0,) * (ds.ndim - 1)
    ds.id.write_direct_chunk(offset, chunk)
