"""Lossless compression of feature bytes: zlib (the paper's codec), zstandard, lz4, or none.

Bytes are compressed in independent chunks of ``chunk_bytes`` raw bytes (the last one shorter).
Chunking does two things: every chunk's decompressed size is known in advance, so decompression
is bounded per chunk (no decompression bombs), and large tensors can be compressed by several
threads at once: zlib, zstandard and lz4 all release the GIL while they work, so a
:class:`Compressor` with ``threads > 1`` uses a thread pool when a tensor is at least
``parallel_min_bytes`` long.

Levels (``CompressionConfig.level``; ``None`` means the codec's default):

- ``zlib``: 0-9 (``None`` = zlib's default, level 6; the paper does not state its level);
- ``zstd``: 1-22 (``None`` = 3); frames carry their content size, which decoding checks;
- ``lz4``: block format without a size prefix; ``None`` or 0 = the default fast mode, 1-12 = the
  high-compression mode at that level, a negative value ``-a`` = fast mode with acceleration ``a``;
- ``none``: chunks are the raw bytes.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

CODECS: tuple[str, ...] = ("none", "zlib", "zstd", "lz4")
MAX_CHUNK_BYTES = 64 << 20
MIN_CHUNK_BYTES = 4 << 10


class CompressionError(ValueError):
    """A chunk could not be compressed or did not decompress to exactly its declared size."""


@dataclass(frozen=True)
class CompressionConfig:
    codec: str = "zlib"
    level: int | None = None
    chunk_bytes: int = 1 << 20
    threads: int = 1
    parallel_min_bytes: int = 2 << 20

    def __post_init__(self) -> None:
        if self.codec not in CODECS:
            raise CompressionError(
                f"unknown codec {self.codec!r}; expected one of {', '.join(CODECS)}"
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
        return self.codec if self.level is None else f"{self.codec}-{self.level}"


def _compress_one(codec: str, level: int | None, data: memoryview) -> bytes:
    if codec == "none":
        return bytes(data)
    if codec == "zlib":
        return zlib.compress(data, -1 if level is None else level)
    if codec == "zstd":
        import zstandard

        cctx = zstandard.ZstdCompressor(
            level=3 if level is None else level, write_content_size=True
        )
        return cctx.compress(data)
    import lz4.block

    if level is None or level == 0:
        return lz4.block.compress(data, store_size=False)
    if level > 0:
        return lz4.block.compress(
            data, mode="high_compression", compression=level, store_size=False
        )
    return lz4.block.compress(data, mode="fast", acceleration=-level, store_size=False)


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
            import zstandard

            declared = zstandard.frame_content_size(data)
            if declared != raw_size:
                raise CompressionError(
                    f"zstd frame declares {declared} content bytes, header declares {raw_size}"
                )
            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=raw_size)
        elif codec == "lz4":
            import lz4.block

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

    def compress(self, data: memoryview) -> list[bytes]:
        """Compressed chunks of ``data`` (a byte view), in order."""
        cfg = self.config
        view = memoryview(data).cast("B")
        sizes = chunk_sizes(len(view), cfg.chunk_bytes)
        pieces = []
        start = 0
        for s in sizes:
            pieces.append(view[start : start + s])
            start += s
        if self._parallel(len(view), len(pieces)):
            return list(
                self._executor().map(lambda p: _compress_one(cfg.codec, cfg.level, p), pieces)
            )
        return [_compress_one(cfg.codec, cfg.level, p) for p in pieces]

    def decompress_into(
        self,
        out: bytearray,
        codec: str,
        chunks: Sequence[memoryview],
        raw_sizes: Sequence[int],
    ) -> None:
        """Decompress ``chunks`` into ``out`` (whose length is the sum of ``raw_sizes``)."""
        offsets = []
        pos = 0
        for s in raw_sizes:
            offsets.append(pos)
            pos += s
        if pos != len(out):
            raise CompressionError(f"chunks declare {pos} raw bytes, buffer holds {len(out)}")
        dst = memoryview(out)

        def work(i: int) -> None:
            got = decompress_chunk(codec, chunks[i], raw_sizes[i])
            dst[offsets[i] : offsets[i] + raw_sizes[i]] = got

        if self._parallel(len(out), len(chunks)):
            list(self._executor().map(work, range(len(chunks))))
        else:
            for i in range(len(chunks)):
                work(i)
