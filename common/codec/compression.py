"""Lossless compression of feature bytes: zlib (the paper's codec), zstandard, lz4, or none.

The default (:class:`CompressionConfig` ``()``) is zstandard at level 1: on the ``nano`` model's
split-1 features (clipped 10/90; random weights) its frames are within 4 % of zlib-6's size (2 %
larger at fp32, 1 % at fp16, 4 % smaller at fp8) and it compresses 11-19x faster, which is what
keeps the codec's encode time below the model's local compute time (``bevsplit bench
fragments``). The paper's codec is ``CompressionConfig(codec="zlib")`` (level 6).

Bytes are compressed in independent chunks of ``chunk_bytes`` raw bytes (the last one shorter).
Chunking does two things: every chunk's decompressed size is known in advance, so decompression
is bounded per chunk (no decompression bombs), and large tensors can be compressed by several
threads at once: zlib, zstandard and lz4 all release the GIL while they work, so a
:class:`Compressor` with ``threads > 1`` uses a thread pool when a tensor is at least
``parallel_min_bytes`` long.

Levels (``CompressionConfig.level``; ``None`` means the codec's default):

- ``zlib``: 0-9 (``None`` = zlib's default, level 6; the paper does not state its level);
- ``zstd``: 1-22 (``None`` = 1, the fastest regular level; the zstd library's own default is 3);
  frames carry their content size, which decoding checks;
- ``lz4``: block format without a size prefix; ``None`` or 0 = the default fast mode, 1-12 = the
  high-compression mode at that level, a negative value ``-a`` = fast mode with acceleration ``a``;
- ``none``: chunks are the raw bytes.

Filter (``CompressionConfig.filter``), applied to every chunk before the codec and undone after:

- ``none``: the bytes as they are;
- ``shuffle``: a byte shuffle over elements of ``itemsize`` bytes (the dtype's size): the chunk's
  ``k = len // itemsize`` elements are rewritten as all their first bytes, then all their second
  bytes, and so on (the transpose of the ``k x itemsize`` byte matrix). The exponent bytes of
  floats then sit together, which can help the codec; for 1-byte dtypes it is the identity.
  Chunks must hold whole elements, so a shuffled config needs ``chunk_bytes % 4 == 0``. Measured
  on ``nano`` split 1 with zstd-1: fp16 frames 5 % smaller (ratio 2.16 -> 2.28) for 2-5 ms more,
  fp32 frames 2 % larger and 6-8 ms slower, so it is off by default.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import lz4.block
import numpy as np
import zstandard

CODECS: tuple[str, ...] = ("none", "zlib", "zstd", "lz4")
FILTERS: tuple[str, ...] = ("none", "shuffle")
ZSTD_DEFAULT_LEVEL = 1
MAX_CHUNK_BYTES = 64 << 20
MIN_CHUNK_BYTES = 4 << 10


class CompressionError(ValueError):
    """A chunk could not be compressed or did not decompress to exactly its declared size."""


@dataclass(frozen=True)
class CompressionConfig:
    """Codec, level, filter, chunking and threads; the defaults are zstandard level 1, no filter."""

    codec: str = "zstd"
    level: int | None = None
    chunk_bytes: int = 1 << 20
    threads: int = 1
    parallel_min_bytes: int = 2 << 20
    filter: str = "none"

    def __post_init__(self) -> None:
        if self.codec not in CODECS:
            raise CompressionError(
                f"unknown codec {self.codec!r}; expected one of {', '.join(CODECS)}"
            )
        if self.filter not in FILTERS:
            raise CompressionError(
                f"unknown filter {self.filter!r}; expected one of {', '.join(FILTERS)}"
            )
        if self.filter == "shuffle" and self.chunk_bytes % 4:
            raise CompressionError(
                f"a shuffled config needs chunk_bytes divisible by 4, got {self.chunk_bytes}"
            )
        if not (MIN_CHUNK_BYTES <= self.chunk_bytes <= MAX_CHUNK_BYTES):
            raise CompressionError(
                f"chunk_bytes must be in [{MIN_CHUNK_BYTES}, {MAX_CHUNK_BYTES}], "
                f"got {self.chunk_bytes}"
            )
        if self.threads < 1:
            raise CompressionError(f"threads must be >= 1, got {self.threads}")
        lvl = self.level
        if lvl is None:
            return
        ok = {
            "none": lvl == 0,
            "zlib": 0 <= lvl <= 9,
            "zstd": 1 <= lvl <= 22,
            "lz4": -65537 <= lvl <= 12,
        }[self.codec]
        if not ok:
            raise CompressionError(f"level {lvl} is not valid for codec {self.codec!r}")

    @property
    def label(self) -> str:
        """``codec-level[+filter]``, with the level a ``None`` stands for (zlib 6, zstd 1)."""
        level = (
            {"zlib": 6, "zstd": ZSTD_DEFAULT_LEVEL}.get(self.codec)
            if self.level is None
            else self.level
        )
        name = self.codec if level is None else f"{self.codec}-{level}"
        return name if self.filter == "none" else f"{name}+{self.filter}"


def shuffle_bytes(data: memoryview | bytes, itemsize: int) -> memoryview:
    """The bytes of ``data`` grouped by significance: byte 0 of every element, then byte 1, ..."""
    if itemsize == 1:
        return memoryview(data)
    a = np.frombuffer(data, np.uint8)
    if a.size % itemsize:
        raise CompressionError(f"{a.size} bytes do not hold whole {itemsize}-byte elements")
    return memoryview(np.ascontiguousarray(a.reshape(-1, itemsize).T).reshape(-1))


def unshuffle_into(dst: np.ndarray, src: bytes | memoryview, itemsize: int) -> None:
    """Undo :func:`shuffle_bytes`: write the elements of shuffled ``src`` into uint8 ``dst``."""
    a = np.frombuffer(src, np.uint8)
    if a.size != dst.size or a.size % itemsize:
        raise CompressionError(
            f"{a.size} shuffled bytes cannot fill {dst.size} bytes of {itemsize}-byte elements"
        )
    dst.reshape(-1, itemsize)[...] = a.reshape(itemsize, -1).T


def _compress_one(codec: str, level: int | None, data: memoryview, cctx: object = None) -> bytes:
    if codec == "none":
        return bytes(data)
    if codec == "zlib":
        return zlib.compress(data, -1 if level is None else level)
    if codec == "zstd":
        if cctx is None:
            cctx = _zstd_compressor(level)
        return cctx.compress(data)  # type: ignore[attr-defined]
    if level is None or level == 0:
        return lz4.block.compress(data, store_size=False)
    if level > 0:
        return lz4.block.compress(
            data, mode="high_compression", compression=level, store_size=False
        )
    return lz4.block.compress(data, mode="fast", acceleration=-level, store_size=False)


def _zstd_compressor(level: int | None):
    return zstandard.ZstdCompressor(
        level=ZSTD_DEFAULT_LEVEL if level is None else level, write_content_size=True
    )


def decompress_chunk(codec: str, data: bytes | memoryview, raw_size: int) -> bytes:
    """``data`` decompressed; allocates at most ``raw_size`` bytes and must yield exactly that."""
    if codec == "none":
        if len(data) != raw_size:
            raise CompressionError(f"uncompressed chunk is {len(data)} bytes, declared {raw_size}")
        return bytes(data)
    try:
        if codec == "zlib":
            d = zlib.decompressobj()
            out = d.decompress(data, raw_size)
            if not d.eof or d.unconsumed_tail or d.unused_data:
                raise CompressionError(
                    f"zlib chunk does not decompress to exactly its declared {raw_size} bytes"
                )
        elif codec == "zstd":
            declared = zstandard.frame_content_size(data)
            if declared != raw_size:
                raise CompressionError(
                    f"zstd frame declares {declared} content bytes, header declares {raw_size}"
                )
            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=raw_size)
        elif codec == "lz4":
            out = lz4.block.decompress(data, uncompressed_size=raw_size)
        else:
            raise CompressionError(f"unknown codec {codec!r}")
    except CompressionError:
        raise
    except Exception as exc:  # each library has its own error type; all mean "corrupt chunk"
        raise CompressionError(f"{codec} chunk is corrupt: {type(exc).__name__}: {exc}") from None
    if len(out) != raw_size:
        raise CompressionError(f"{codec} chunk gave {len(out)} bytes, declared {raw_size}")
    return out


def chunk_sizes(total: int, chunk_bytes: int) -> list[int]:
    """Raw sizes of the chunks ``total`` bytes are cut into."""
    full, rest = divmod(total, chunk_bytes)
    return [chunk_bytes] * full + ([rest] if rest else [])


class Compressor:
    """Compresses and decompresses chunked buffers, with a lazily started thread pool."""

    def __init__(self, config: CompressionConfig) -> None:
        self.config = config
        self._pool: ThreadPoolExecutor | None = None

    def _executor(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=self.config.threads)
        return self._pool

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> Compressor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _parallel(self, total: int, n_chunks: int) -> bool:
        return self.config.threads > 1 and n_chunks > 1 and total >= self.config.parallel_min_bytes

    def compress(self, data: memoryview, itemsize: int = 1) -> list[bytes]:
        """Compressed chunks of ``data`` (a byte view of ``itemsize``-byte elements), in order."""
        cfg = self.config
        view = memoryview(data).cast("B")
        sizes = chunk_sizes(len(view), cfg.chunk_bytes)
        pieces = []
        start = 0
        for s in sizes:
            pieces.append(view[start : start + s])
            start += s
        shuffle = cfg.filter == "shuffle" and itemsize > 1
        if shuffle and cfg.chunk_bytes % itemsize:
            raise CompressionError(f"chunk_bytes {cfg.chunk_bytes} splits {itemsize}-byte elements")

        def one(p: memoryview, cctx: object = None) -> bytes:
            src = shuffle_bytes(p, itemsize) if shuffle else p
            return _compress_one(cfg.codec, cfg.level, src, cctx)

        if self._parallel(len(view), len(pieces)):
            return list(self._executor().map(one, pieces))
        cctx = _zstd_compressor(cfg.level) if cfg.codec == "zstd" else None
        return [one(p, cctx) for p in pieces]

    def decompress_into(
        self,
        out: bytearray,
        codec: str,
        chunks: Sequence[memoryview],
        raw_sizes: Sequence[int],
        *,
        filter: str = "none",
        itemsize: int = 1,
    ) -> None:
        """Decompress ``chunks`` into ``out`` (whose length is the sum of ``raw_sizes``).

        ``filter``/``itemsize`` are what the chunks were compressed with (undone per chunk).
        """
        if filter not in FILTERS:
            raise CompressionError(f"unknown filter {filter!r}")
        unshuffle = filter == "shuffle" and itemsize > 1
        offsets = []
        pos = 0
        for s in raw_sizes:
            offsets.append(pos)
            pos += s
        if pos != len(out):
            raise CompressionError(f"chunks declare {pos} raw bytes, buffer holds {len(out)}")
        dst = memoryview(out)
        dst_np = np.frombuffer(out, np.uint8) if unshuffle and len(out) else None

        def work(i: int) -> None:
            got = decompress_chunk(codec, chunks[i], raw_sizes[i])
            a, b = offsets[i], offsets[i] + raw_sizes[i]
            if dst_np is not None:
                unshuffle_into(dst_np[a:b], got, itemsize)
            else:
                dst[a:b] = got

        if self._parallel(len(out), len(chunks)):
            list(self._executor().map(work, range(len(chunks))))
        else:
            for i in range(len(chunks)):
                work(i)
