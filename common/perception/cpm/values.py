"""Physical values <-> the CDD's integer codes, vectorised, never out of the ASN.1 ranges.

Every function maps any float (NaN and infinities included) to a valid code: values beyond a range
become the standard's out-of-range code, NaN the unavailable code where the type has one. Rounding
is to the nearest step (the code is the mean of the measured distribution, as ObjectDimension
states).
"""

from __future__ import annotations

import numpy as np

# CartesianCoordinateLarge, 0.01 m
COORD_MIN, COORD_MAX = -131072, 131071
COORD_CONFIDENCE_UNAVAILABLE = 4096
# VelocityComponentValue, 0.01 m/s
VEL_MIN, VEL_MAX, VEL_UNAVAILABLE = -16383, 16382, 16383
SPEED_CONFIDENCE_UNAVAILABLE = 127
# CartesianAngleValue / Wgs84AngleValue / HeadingValue, 0.1 degree
ANGLE_UNAVAILABLE = 3601
ANGLE_CONFIDENCE_UNAVAILABLE = 127
# ObjectDimensionValue, 0.1 m
DIM_MIN, DIM_OUT_OF_RANGE, DIM_UNAVAILABLE = 1, 255, 256
DIM_CONFIDENCE_UNAVAILABLE = 32
# ConfidenceLevel (percent), ObjectPerceptionQuality (0..15)
CONFIDENCE_LEVEL_UNAVAILABLE = 101
QUALITY_MAX = 15
# DeltaTimeMilliSecondSigned
DELTA_TIME_MIN, DELTA_TIME_MAX = -2048, 2047
# ReferencePosition
LATITUDE_UNAVAILABLE = 900000001
LONGITUDE_UNAVAILABLE = 1800000001
SEMI_AXIS_OUT_OF_RANGE, SEMI_AXIS_UNAVAILABLE = 4094, 4095
ALTITUDE_MIN, ALTITUDE_MAX, ALTITUDE_UNAVAILABLE = -100000, 800000, 800001
WGS84_CONFIDENCE_OUT_OF_RANGE, WGS84_CONFIDENCE_UNAVAILABLE = 126, 127
ALTITUDE_CONFIDENCE_STEPS_M: tuple[tuple[float, str], ...] = (
    (0.01, "alt-000-01"),
    (0.02, "alt-000-02"),
    (0.05, "alt-000-05"),
    (0.1, "alt-000-10"),
    (0.2, "alt-000-20"),
    (0.5, "alt-000-50"),
    (1.0, "alt-001-00"),
    (2.0, "alt-002-00"),
    (5.0, "alt-005-00"),
    (10.0, "alt-010-00"),
    (20.0, "alt-020-00"),
    (50.0, "alt-050-00"),
    (100.0, "alt-100-00"),
    (200.0, "alt-200-00"),
)
_ALTITUDE_CONFIDENCE_M = {name: m for m, name in ALTITUDE_CONFIDENCE_STEPS_M}


def _scaled(values: np.ndarray, scale: float, lo: int, hi: int) -> np.ndarray:
    """round(values * scale) clipped to [lo, hi], NaN -> lo (callers mask NaN themselves)."""
    v = np.nan_to_num(np.asarray(values, dtype=np.float64), nan=lo / scale)
    v = np.clip(v, (lo - 1) / scale, (hi + 1) / scale) * scale
    return np.clip(np.rint(v), lo, hi).astype(np.int64)


def coordinate_codes(metres: np.ndarray) -> np.ndarray:
    """CartesianCoordinateLarge (out-of-range at both ends; callers drop NaN positions)."""
    return _scaled(metres, 100.0, COORD_MIN, COORD_MAX)


def velocity_codes(mps: np.ndarray) -> np.ndarray:
    """VelocityComponentValue; NaN -> unavailable."""
    codes = _scaled(mps, 100.0, VEL_MIN, VEL_MAX)
    codes[np.isnan(np.asarray(mps, dtype=np.float64))] = VEL_UNAVAILABLE
    return codes


def angle_codes(degrees: np.ndarray) -> np.ndarray:
    """CartesianAngleValue / Wgs84AngleValue in 0..3599, NaN or infinite -> unavailable (3601)."""
    d = np.asarray(degrees, dtype=np.float64)
    finite = np.isfinite(d)
    codes = np.full(d.shape, ANGLE_UNAVAILABLE, dtype=np.int64)
    codes[finite] = np.rint(np.mod(d[finite], 360.0) * 10.0).astype(np.int64) % 3600
    return codes


def dimension_codes(metres: np.ndarray) -> np.ndarray:
    """ObjectDimensionValue; above 25.4 m -> out-of-range (255), NaN -> unavailable (256)."""
    codes = _scaled(metres, 10.0, DIM_MIN, DIM_OUT_OF_RANGE)
    codes[np.isnan(np.asarray(metres, dtype=np.float64))] = DIM_UNAVAILABLE
    return codes


def confidence_level_codes(scores: np.ndarray) -> np.ndarray:
    """ConfidenceLevel (1..100 percent) from scores in [0, 1]; NaN -> unavailable (101)."""
    codes = _scaled(scores, 100.0, 1, 100)
    codes[np.isnan(np.asarray(scores, dtype=np.float64))] = CONFIDENCE_LEVEL_UNAVAILABLE
    return codes


def quality_codes(scores: np.ndarray) -> np.ndarray:
    """ObjectPerceptionQuality (0 no confidence .. 15 full confidence) from scores; NaN -> 0."""
    return _scaled(scores, float(QUALITY_MAX), 0, QUALITY_MAX)


def delta_time_code(ms: float) -> int:
    return int(_scaled(np.array([ms]), 1.0, DELTA_TIME_MIN, DELTA_TIME_MAX)[0])


def latitude_code(deg: float) -> int:
    return int(np.clip(round(deg * 1e7), -900000000, 900000000))


def longitude_code(deg: float) -> int:
    return int(np.clip(round(deg * 1e7), -1799999999, 1800000000))


def semi_axis_code(metres: float | None) -> int:
    """SemiAxisLength in cm: 1..4093, >40.93 m out of range, None unavailable (0 is not used)."""
    if metres is None:
        return SEMI_AXIS_UNAVAILABLE
    return int(_scaled(np.array([metres]), 100.0, 1, SEMI_AXIS_OUT_OF_RANGE)[0])


def altitude_code(metres: float | None) -> int:
    if metres is None:
        return ALTITUDE_UNAVAILABLE
    return int(_scaled(np.array([metres]), 100.0, ALTITUDE_MIN, ALTITUDE_MAX)[0])


def altitude_confidence_code(metres: float | None) -> str:
    """AltitudeConfidence: the smallest step at or above ``metres``; beyond 200 m out of range."""
    if metres is None:
        return "unavailable"
    for step, name in ALTITUDE_CONFIDENCE_STEPS_M:
        if metres <= step:
            return name
    return "outOfRange"


def altitude_confidence_m(code: str) -> float | None:
    """Metres of an AltitudeConfidence step; ``None`` for outOfRange and unavailable."""
    return _ALTITUDE_CONFIDENCE_M.get(code)


def wgs84_confidence_code(degrees: float | None) -> int:
    """Wgs84AngleConfidence / AngleConfidence in 0.1 degree: 1..125, 126 out of range."""
    if degrees is None:
        return WGS84_CONFIDENCE_UNAVAILABLE
    return int(_scaled(np.array([degrees]), 10.0, 1, WGS84_CONFIDENCE_OUT_OF_RANGE)[0])
