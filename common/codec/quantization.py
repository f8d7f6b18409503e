"""Quantization of float32 feature tensors to a frame's precision, and back.

=========  =================  ========  ==========================================================
precision  wire dtype         bytes/el  what happens to values the format cannot hold
=========  =================  ========  ==========================================================
``fp32``   ``float32``        4         nothing: sent as is (scale 1).
``fp16``   ``float16``        2         saturates: values beyond +-65504 become +-65504 (never
                                        inf); magnitudes below 2**-24 round to zero (scale 1).
``fp8``    ``float8_e4m3fn``  1         real value = stored value * scale, with scale =
                                        max(|low|, |high|) / 448 for the clipped range [low, high]
                                        (or the tensor's min/max without clipping), so the range
                                        maps onto the format's full +-448; anything beyond
                                        saturates to +-448 * scale; an all-zero range gets
                                        scale 1. e4m3fn has no infinity.
=========  =================  ========  ==========================================================

Decoding (:func:`dequantize_into`) writes float32 values into a given output, a chunk at a time,
without temporaries as large as the input: fp16 is cast in place, fp8 goes through a 256-entry
table (:func:`fp8_table`) in blocks of 16 Ki elements.

Rounding is round-to-nearest-even in every case. The conversions run in torch (one pass each; a
known ``value_range`` inside +-65504 skips fp16's saturation pass). NaN and infinite inputs are not quantized: the
codec rejects non-finite features before they get here (:class:`QuantizationError` if they do).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.adaptation.keys import PRECISIONS, Precision

WIRE_DTYPES: dict[Precision, str] = {"fp32": "float32", "fp16": "float16", "fp8": "float8_e4m3fn"}
ITEMSIZE: dict[str, int] = {"float32": 4, "float16": 2, "float8_e4m3fn": 1}
FP16_MAX = 65504.0
FP8_E4M3_MAX = 448.0


class QuantizationError(ValueError):
    """Unknown precision, bad scale, or data that cannot be quantized."""


@dataclass(frozen=True)
class Quantized:
    """A tensor in its wire dtype: ``data`` is C-contiguous (fp8 is carried as its uint8 bits)."""

    data: np.ndarray
    dtype: str
    scale: float

    def tobytes_view(self) -> memoryview:
        """The raw bytes, without a copy."""
        return memoryview(self.data.reshape(-1).view(np.uint8))


def check_precision(precision: str) -> Precision:
    if precision not in PRECISIONS:
        raise QuantizationError(
            f"unknown precision {precision!r}; expected one of {', '.join(PRECISIONS)}"
        )
    return precision  # type: ignore[return-value]


def choose_scale(precision: str, low: float, high: float) -> float:
    """Scale that maps the range [low, high] onto the precision's full range (1 except for fp8)."""
    check_precision(precision)
    if precision != "fp8":
        return 1.0
    amax = max(abs(float(low)), abs(float(high)))
    if not np.isfinite(amax):
        raise QuantizationError(f"cannot choose an fp8 scale for the range [{low}, {high}]")
    if amax == 0.0:
        return 1.0
    scale = amax / FP8_E4M3_MAX
    # A range so small that the scale underflows float32 is sent unscaled (it is ~0 anyway).
    return scale if np.float32(scale) > 0 else 1.0


def quantize(
    x: np.ndarray,
    precision: str,
    scale: float = 1.0,
    *,
    value_range: tuple[float, float] | None = None,
) -> Quantized:
    """``x`` (float32) in the wire dtype of ``precision``; ``scale`` is used by fp8 only.

    ``value_range``, if given, must be bounds that every value of ``x`` lies within (the codec
    passes the clip thresholds or the tensor's min/max); it only lets fp16 skip its saturation.
    """
    check_precision(precision)
    arr = np.ascontiguousarray(x, dtype=np.float32)
    if precision == "fp32":
        return Quantized(arr, "float32", 1.0)
    import torch  # lazy: the codec loads without torch (the cloud's protocol peeks at frames)

    t = torch.from_numpy(arr)
    if precision == "fp16":
        inside = (
            value_range is not None and -FP16_MAX <= value_range[0] <= value_range[1] <= FP16_MAX
        )
        if not inside:
            t = torch.clamp(t, -FP16_MAX, FP16_MAX)
        return Quantized(t.to(torch.float16).numpy(), "float16", 1.0)
    if not (np.isfinite(scale) and scale > 0):
        raise QuantizationError(f"fp8 scale must be finite and > 0, got {scale}")
    q = torch.div(t, float(scale))
    q.clamp_(-FP8_E4M3_MAX, FP8_E4M3_MAX)
    return Quantized(
        q.to(torch.float8_e4m3fn).view(torch.uint8).numpy(), "float8_e4m3fn", float(scale)
    )


def fp8_table(scale: float = 1.0) -> np.ndarray:
    """The 256 float32 values ``fp8(bits) * scale`` of every ``float8_e4m3fn`` bit pattern.

    Made with torch's own conversion and float32 multiply: the same values as
    ``t.float() * scale`` (NaN patterns give NaN).
    """
    import torch  # lazy: the codec loads without torch (the cloud's protocol peeks at frames)

    lut = torch.arange(256, dtype=torch.uint8).view(torch.float8_e4m3fn).float()
    if scale != 1.0:
        lut.mul_(float(scale))
    return lut.numpy()


def fp8_to_float32(bits: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """float32 values ``fp8(bits) * scale`` of ``float8_e4m3fn`` bit patterns (uint8 array).

    A table lookup (:func:`fp8_table`) done in blocks, so the only temporary is one block's
    indices (the gather needs them as intp), never an int64 copy of the whole input.
    """
    bits = np.asarray(bits, dtype=np.uint8)
    out = np.empty(bits.shape, np.float32)
    dequantize_into(out.reshape(-1), bits.reshape(-1), "float8_e4m3fn", fp8_table(scale))
    return out


# Elements converted per step: bounds a conversion's temporaries (the gather's intp indices)
# to 128 KiB.
BLOCK_ELEMENTS = 1 << 14


def dequantize_into(
    out: np.ndarray, raw: np.ndarray, dtype: str, table: np.ndarray | None = None
) -> None:
    """Write the float32 values of the wire bytes ``raw`` (uint8) into ``out`` (float32, 1-D).

    ``table`` is :func:`fp8_table` of the tensor's scale (fp8 only; fp32 and fp16 have scale 1).
    Nothing as large as the input is allocated: fp16 is cast in place and fp8 is looked up
    block by block.
    """
    if dtype not in ITEMSIZE:
        raise QuantizationError(f"unknown wire dtype {dtype!r}")
    if raw.size != out.size * ITEMSIZE[dtype]:
        raise QuantizationError(f"{raw.size} bytes cannot hold {out.size} {dtype} values")
    if dtype == "float32":
        out.view(np.uint8)[...] = raw
    elif dtype == "float16":
        np.copyto(out, raw.view(np.float16), casting="safe")
    else:
        lut = fp8_table() if table is None else table
        for a in range(0, out.size, BLOCK_ELEMENTS):
            b = min(a + BLOCK_ELEMENTS, out.size)
            # mode="clip": every uint8 index is in range, and "raise" would buffer ``out``.
            np.take(lut, raw[a:b], out=out[a:b], mode="clip")
