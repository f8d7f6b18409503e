"""Lossless compression of feature bytes: zlib (the paper's codec), zstandard, lz4, or none.

The default (:class:`CompressionConfig` ``()``) is zstandard at level 1: on the ``nano`` model's
split-1 features (clipped 10/90; random weights) its frames are within 4 % of zlib-6's size (2 %
larger at fp32, 1 % at fp16, 4 % smaller at fp8) and it compresses 11-19x faster, which is what
keeps the codec's encode time below the model's local compute time (``bevsplit bench
fragments``). The paper's codec is ``CompressionConfig(codec="zlib")`` (level 6).

Bytes are compressed in independent chunks of ``chunk_bytes`` raw bytes (the last one shorter;
``chunk_bytes`` is a multiple of 4, so chunks hold whole elements of every wire dtype).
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

Decoding a chunk (:func:`decompress_chunk_into`) fills a destination of its declared size exactly
and refuses anything else: a chunk shorter than its codec's smallest encoding of that size
(:func:`min_compressed_bytes`; so never an empty one), a bad zlib header or a zstd frame without
the same content size (:func:`check_chunk`, checked before anything is allocated), more or less
output than declared, and bytes after the end (zlib: after the stream; zstd: after the first
frame; lz4: the block must end where the chunk ends).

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
from collections.abc import Callable, Sequence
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
CHUNK_ALIGN = (
    4  # chunk_bytes is a multiple of the largest wire itemsize: chunks hold whole elements
)
ZSTD_BLOCK_BYTES = 128 << 10  # zstd's largest block (Block_Maximum_Size)
_INFLATE_STEP = 64 << 10  # bytes zlib inflates per call: bounds its temporaries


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
        if self.chunk_bytes % CHUNK_ALIGN:
            raise CompressionError(
                f"chunk_bytes must be divisible by {CHUNK_ALIGN} (whole elements of every wire "
                f"dtype), got {self.chunk_bytes}"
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


def min_compressed_bytes(codec: str, raw_size: int) -> int:
    """The fewest bytes any chunk of ``raw_size`` raw bytes takes in ``codec`` (a lower bound).

    A chunk shorter than this is corrupt whatever it holds, so the decoder refuses it before it
    allocates anything. ``zlib``: 2 header + 4 Adler-32 bytes, and deflate spends at least 2 bits
    (a length and a distance symbol) on at most 258 bytes; ``zstd``: a 6-byte frame header (magic,
    descriptor, content size) and at least 4 bytes per block of at most 128 KiB (an RLE block);
    ``lz4``: a byte of the block stands for at most 255 bytes; ``none``: the raw size itself.
    """
    if codec == "none":
        return raw_size
    if codec == "zlib":
        return 6 + raw_size // 1032
    if codec == "zstd":
        return 6 + 4 * -(-raw_size // ZSTD_BLOCK_BYTES)
    if codec == "lz4":
        return max(1, raw_size // 256)
    raise CompressionError(f"unknown codec {codec!r}")


def check_chunk(codec: str, data: bytes | memoryview, raw_size: int) -> None:
    """Cheap checks of a chunk's framing against its declared raw size; allocates nothing.

    The size floor (:func:`min_compressed_bytes`; a zero-length chunk never passes), the zlib
    header (deflate, a window of at most 32 KiB, the check bits, no preset dictionary) and the
    zstd frame header (its content size must be present and equal ``raw_size``).
    """
    floor = min_compressed_bytes(codec, raw_size)
    if len(data) < floor:
        raise CompressionError(
            f"{codec} chunk of {len(data)} bytes cannot hold {raw_size} raw bytes "
            f"(at least {floor})"
        )
    if codec == "zlib":
        cmf, flg = data[0], data[1]
        if cmf & 0x0F != 8 or cmf >> 4 > 7 or ((cmf << 8) | flg) % 31 or flg & 0x20:
            raise CompressionError("zlib chunk has an invalid header")
    elif codec == "zstd":
        try:
            declared = zstandard.frame_content_size(data)
        except zstandard.ZstdError:
            raise CompressionError("zstd chunk has an invalid frame header") from None
        if declared != raw_size:
            what = "no content size" if declared < 0 else f"{declared} content bytes"
            raise CompressionError(f"zstd frame declares {what}, header declares {raw_size}")


def _inflate_into(data: bytes | memoryview, dst: memoryview) -> None:
    """zlib-decompress ``data`` into ``dst``: exactly ``len(dst)`` bytes, one stream, nothing
    after it. Input is fed and output taken in steps of at most 64 KiB (zlib copies what it has
    not consumed, so feeding it all at once would copy the chunk once per step)."""
    d = zlib.decompressobj()
    n, pos = len(dst), 0
    src = memoryview(data)
    for start in range(0, len(src), _INFLATE_STEP):
        buf: bytes | memoryview = src[start : start + _INFLATE_STEP]
        while buf and not d.eof:
            room = n - pos  # when 0, ask for 1 byte: any output is more than declared
            piece = d.decompress(buf, min(_INFLATE_STEP, room) if room else 1)
            if len(piece) > room:
                raise CompressionError(f"zlib chunk holds more than its declared {n} bytes")
            dst[pos : pos + len(piece)] = piece
            pos += len(piece)
            buf = d.unconsumed_tail
        if d.eof:
            if d.unused_data or start + _INFLATE_STEP < len(src):
                raise CompressionError("zlib chunk has bytes after the end of its stream")
            break
    if not d.eof or pos != n:
        raise CompressionError(f"zlib chunk ends after {pos} of its declared {n} bytes")


def decompress_chunk_into(codec: str, data: bytes | memoryview, dst: memoryview) -> None:
    """Decompress ``data`` into ``dst``, which it must fill exactly.

    Trailing bytes are refused in every codec (zlib: after the stream; zstd: after the first
    frame; lz4: the block must end where the chunk ends). The temporaries are at most one copy
    of ``dst`` (zstd: exactly its size; lz4: two copies while its library works; zlib: 64 KiB
    steps written straight into ``dst``), so a decompression bomb cannot allocate more.
    """
    raw_size = len(dst)
    if codec == "none":
        if len(data) != raw_size:
            raise CompressionError(f"uncompressed chunk is {len(data)} bytes, declared {raw_size}")
        dst[:] = data
        return
    check_chunk(codec, data, raw_size)
    try:
        if codec == "zlib":
            _inflate_into(data, dst)
            return
        if codec == "zstd":
            out = zstandard.ZstdDecompressor().decompress(
                data, max_output_size=raw_size, allow_extra_data=False
            )
        else:  # lz4: the block decoder refuses input it does not consume
            out = lz4.block.decompress(data, uncompressed_size=raw_size)
    except CompressionError:
        raise
    except Exception as exc:  # each library has its own error type; all mean "corrupt chunk"
        raise CompressionError(f"{codec} chunk is corrupt: {type(exc).__name__}") from None
    if len(out) != raw_size:
        raise CompressionError(f"{codec} chunk gave {len(out)} bytes, declared {raw_size}")
    dst[:] = out


def decompress_chunk(codec: str, data: bytes | memoryview, raw_size: int) -> bytes:
    """``data`` decompressed: exactly ``raw_size`` bytes (:func:`decompress_chunk_into`)."""
    if codec not in CODECS:
        raise CompressionError(f"unknown codec {codec!r}")
    out = bytearray(raw_size)
    decompress_chunk_into(codec, data, memoryview(out))
    return bytes(out)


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

    def for_each(self, work: Callable[[int], None], count: int, total_bytes: int) -> None:
        """``work(0) .. work(count - 1)``, in the pool when ``total_bytes`` is large enough."""
        if self._parallel(total_bytes, count):
            list(self._executor().map(work, range(count)))
        else:
            for i in range(count):
                work(i)

    def decompress_into(
        self,
        out: bytearray | memoryview,
        codec: str,
        chunks: Sequence[bytes | memoryview],
        raw_sizes: Sequence[int],
        *,
        filter: str = "none",
        itemsize: int = 1,
    ) -> None:
        """Decompress ``chunks`` into ``out`` (whose length is the sum of ``raw_sizes``).

        ``filter``/``itemsize`` are what the chunks were compressed with (undone per chunk).
        Every chunk's framing is checked (:func:`check_chunk`) before any is decompressed.
        """
        if filter not in FILTERS:
            raise CompressionError(f"unknown filter {filter!r}")
        if codec not in CODECS:
            raise CompressionError(f"unknown codec {codec!r}")
        if len(chunks) != len(raw_sizes):
            raise CompressionError(f"{len(chunks)} chunks for {len(raw_sizes)} raw sizes")
        offsets = []
        pos = 0
        for s in raw_sizes:
            offsets.append(pos)
            pos += s
        if pos != len(out):
            raise CompressionError(f"chunks declare {pos} raw bytes, buffer holds {len(out)}")
        if codec != "none":
            for c, s in zip(chunks, raw_sizes, strict=True):
                check_chunk(codec, c, s)
        unshuffle = filter == "shuffle" and itemsize > 1
        dst = memoryview(out).cast("B")

        def work(i: int) -> None:
            a, b = offsets[i], offsets[i] + raw_sizes[i]
            if not unshuffle:
                decompress_chunk_into(codec, chunks[i], dst[a:b])
                return
            scratch = np.empty(raw_sizes[i], np.uint8)
            decompress_chunk_into(codec, chunks[i], memoryview(scratch))
            unshuffle_into(np.frombuffer(dst[a:b], np.uint8), scratch, itemsize)

        self.for_each(work, len(chunks), len(out))
