"""The latency model of the paper's Equation 4 (``eq:latency_total``).

``lat_total = lat_local + lat_upl + lat_cloud + lat_dwn`` where the upload time is the payload over
the uplink bandwidth and the downlink time is the profile's measured cloud-to-vehicle time, unless the
configuration declares a downlink payload and a downlink bandwidth is given. Bandwidths are in Mbit/s,
times in milliseconds, payloads in bits.

Bandwidth 0 (or less) means a transfer never completes: the latency is ``inf``, not an error. A
configuration with no payload (onboard-only) needs no uplink at all.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np


class LatencyTerms(Protocol):
    """What the model needs of a configuration (a :class:`~common.adaptation.profile.ConfigProfile` has it)."""

    @property
    def local_ms(self) -> float: ...
    @property
    def cloud_ms(self) -> float: ...
    @property
    def downlink_ms(self) -> float: ...
    @property
    def payload_bits(self) -> float: ...
    @property
    def downlink_payload_bits(self) -> float | None: ...


def transfer_ms(bits: float, bw_mbps: float) -> float:
    """Time to move ``bits`` at ``bw_mbps``; ``inf`` on a dead link, 0 for nothing to move."""
    if bits <= 0:
        return 0.0
    if not bw_mbps > 0:
        return float("inf")
    return bits / (bw_mbps * 1e3)


def lat_total(config: LatencyTerms, bw_up: float, bw_down: float | None = None) -> float:
    """Equation 4 for one configuration (ms)."""
    down_bits = config.downlink_payload_bits
    if down_bits is not None and bw_down is not None:
        down = transfer_ms(down_bits, bw_down)
    else:
        down = config.downlink_ms
    return config.local_ms + transfer_ms(config.payload_bits, bw_up) + config.cloud_ms + down


@dataclass(frozen=True)
class LatencyTable:
    """Equation 4 for many configurations and many bandwidths at once (numpy)."""

    keys: tuple[Hashable, ...]  # each configuration's ``key`` (its index when it has none)
    accuracy: np.ndarray
    local_ms: np.ndarray
    cloud_ms: np.ndarray
    downlink_ms: np.ndarray
    payload_bits: np.ndarray
    downlink_payload_bits: np.ndarray  # nan where the configuration declares none

    @classmethod
    def from_configs(cls, configs: Sequence[LatencyTerms]) -> LatencyTable:
        def col(name: str) -> np.ndarray:
            return np.array([getattr(c, name) for c in configs], dtype=np.float64)

        down_bits = [c.downlink_payload_bits for c in configs]
        return cls(
            keys=tuple(getattr(c, "key", str(i)) for i, c in enumerate(configs)),
            accuracy=np.array([getattr(c, "accuracy", np.nan) for c in configs], dtype=np.float64),
            local_ms=col("local_ms"),
            cloud_ms=col("cloud_ms"),
            downlink_ms=col("downlink_ms"),
            payload_bits=col("payload_bits"),
            downlink_payload_bits=np.array(
                [np.nan if b is None else b for b in down_bits], dtype=np.float64
            ),
        )

    def __len__(self) -> int:
        return len(self.keys)

    def totals(self, bw_up: np.ndarray, bw_down: np.ndarray | None = None) -> np.ndarray:
        """Latency (ms) of every configuration at every bandwidth: shape ``(len(bw_up), n)``."""
        up = np.asarray(bw_up, dtype=np.float64)[:, None]
        fixed = self.local_ms + self.cloud_ms
        upload = _transfer(self.payload_bits[None, :], up)
        if bw_down is None:
            down = np.broadcast_to(self.downlink_ms, upload.shape)
        else:
            dn = np.asarray(bw_down, dtype=np.float64)[:, None]
            has = ~np.isnan(self.downlink_payload_bits)
            down = np.where(
                has[None, :],
                _transfer(np.nan_to_num(self.downlink_payload_bits)[None, :], dn),
                self.downlink_ms[None, :],
            )
        return fixed[None, :] + upload + down


def _transfer(bits: np.ndarray, bw: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = bits / (bw * 1e3)
    t = np.where(bw > 0, t, np.inf)
    return np.where(bits > 0, t, 0.0)
