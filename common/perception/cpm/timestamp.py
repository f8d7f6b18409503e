"""``TimestampIts``: milliseconds since 2004-01-01T00:00:00.000 UTC, leap seconds included.

TimestampIts counts the SI milliseconds elapsed since the epoch, so each UTC leap second inserted
after 2004-01-01 adds 1000 to the value (ETSI TS 102 894-2, ``TimestampIts``). Five leap seconds
were inserted between 2004 and 2017 (at the end of 2005-12-31, 2008-12-31, 2012-06-30, 2015-06-30
and 2016-12-31); none has been inserted since (the IERS announced none as of 2026). Extend
:data:`LEAP_SECONDS_AFTER_2004` when a new one is announced.

A time inside a leap second (23:59:60.xxx UTC) has no ``datetime``;
:func:`timestamp_its_to_datetime` maps such a value to the first instant after it (00:00:00.000 of
the next day).
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

ITS_EPOCH = datetime(2004, 1, 1, tzinfo=UTC)
TIMESTAMP_ITS_MAX = 4398046511103

# UTC instants from which one more leap second has elapsed since the ITS epoch.
LEAP_SECONDS_AFTER_2004: tuple[datetime, ...] = (
    datetime(2006, 1, 1, tzinfo=UTC),
    datetime(2009, 1, 1, tzinfo=UTC),
    datetime(2012, 7, 1, tzinfo=UTC),
    datetime(2015, 7, 1, tzinfo=UTC),
    datetime(2017, 1, 1, tzinfo=UTC),
)
_LEAP_UTC_MS = tuple((t - ITS_EPOCH) // timedelta(milliseconds=1) for t in LEAP_SECONDS_AFTER_2004)


def leap_seconds_since_2004(when: datetime) -> int:
    """Leap seconds inserted between the ITS epoch and ``when`` (an aware datetime)."""
    return sum(1 for t in LEAP_SECONDS_AFTER_2004 if when >= t)


def _require_aware(when: datetime) -> datetime:
    if when.tzinfo is None or when.utcoffset() is None:
        raise ValueError(f"datetime must be timezone-aware, got naive {when.isoformat()}")
    return when.astimezone(UTC)


def timestamp_its(when: datetime) -> int:
    """TimestampIts of ``when`` (aware datetime at or after 2004-01-01 UTC), truncated to 1 ms."""
    when = _require_aware(when)
    if when < ITS_EPOCH:
        raise ValueError(f"time {when.isoformat()} is before the ITS epoch 2004-01-01T00:00:00Z")
    utc_ms = (when - ITS_EPOCH) // timedelta(milliseconds=1)
    value = utc_ms + 1000 * leap_seconds_since_2004(when)
    if value > TIMESTAMP_ITS_MAX:
        raise ValueError(f"time {when.isoformat()} is beyond the TimestampIts range")
    return value


def timestamp_its_to_datetime(value: int) -> datetime:
    """Aware UTC datetime of a TimestampIts (inverse of :func:`timestamp_its`)."""
    if not 0 <= value <= TIMESTAMP_ITS_MAX:
        raise ValueError(f"TimestampIts {value} outside 0..{TIMESTAMP_ITS_MAX}")
    leaps = 0
    for k, leap_utc_ms in enumerate(_LEAP_UTC_MS, start=1):
        start_of_leap = leap_utc_ms + 1000 * (k - 1)  # ITS value at 23:59:60.000
        if value >= start_of_leap + 1000:
            leaps = k
        elif value >= start_of_leap:
            return ITS_EPOCH + timedelta(milliseconds=leap_utc_ms)  # inside the leap second
        else:
            break
    return ITS_EPOCH + timedelta(milliseconds=value - 1000 * leaps)


def timestamp_its_from_unix(seconds: float) -> int:
    """TimestampIts of a POSIX time (seconds since 1970, which ignore leap seconds)."""
    return timestamp_its(datetime.fromtimestamp(seconds, tz=UTC))
