"""The originating station's state: who sends the CPM, where it is, where it heads, and when.

Conventions: latitude and longitude in degrees (WGS84), altitude in metres; ``heading_deg`` is the
direction of the station's x axis (forward) in degrees from true North, clockwise, as ETSI's
``Wgs84Angle`` (0 = North, 90 = East). Confidences are the standard's 95 % accuracies in metres or
degrees; ``None`` means unavailable.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime

from pydantic import BaseModel, ConfigDict, Field, field_validator

STATION_TYPE_PASSENGER_CAR = 5


class StationState(BaseModel):
    """State of the originating ITS station at the CPM's reference time."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    station_id: int = Field(ge=0, le=4294967295)
    station_type: int = Field(
        default=STATION_TYPE_PASSENGER_CAR,
        ge=0,
        le=255,
        description="TrafficParticipantType; kept by the sender, a CPM does not carry it",
    )
    latitude_deg: float = Field(ge=-90.0, le=90.0)
    longitude_deg: float = Field(ge=-180.0, le=180.0)
    altitude_m: float | None = None
    heading_deg: float = Field(ge=-360.0, le=720.0)
    reference_time: datetime
    position_semi_major_m: float | None = Field(default=None, ge=0)
    position_semi_minor_m: float | None = Field(default=None, ge=0)
    position_semi_major_orientation_deg: float | None = None
    altitude_confidence_m: float | None = Field(default=None, ge=0)
    heading_confidence_deg: float | None = Field(default=None, ge=0)

    @field_validator(
        "latitude_deg",
        "longitude_deg",
        "altitude_m",
        "heading_deg",
        "position_semi_major_orientation_deg",
    )
    @classmethod
    def _finite(cls, value: float | None) -> float | None:
        if value is not None and not math.isfinite(value):
            raise ValueError(f"must be finite, got {value}")
        return value

    @field_validator("reference_time")
    @classmethod
    def _aware(cls, value: datetime) -> datetime:
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError("reference_time must be timezone-aware")
        if value < datetime(2004, 1, 1, tzinfo=UTC):
            raise ValueError("reference_time is before the ITS epoch 2004-01-01T00:00:00Z")
        return value.astimezone(UTC)
