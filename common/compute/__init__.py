"""Compute engines: what the vehicle and the cloud run for a frame, behind one interface.

- :mod:`common.compute.base`: the engines' interface (:class:`VehicleEngine`,
  :class:`CloudEngine`) and their results, which carry the stage timings and the time the work
  takes (:attr:`LocalResult.duration_s`);
- :mod:`common.compute.torch_engine`: the model pipelines of :mod:`common.perception.pipeline`,
  measured;
- :mod:`common.compute.emulated`: a profile's stage-time distributions, payload and reply sizes,
  drawn from a seeded generator, with real frames and real CPMs.

Sans-IO: an engine never sleeps and opens nothing; it *returns* how long its work must take, and a
live driver waits that out, a simulator advances its virtual clock by it.
"""

from common.compute.base import (
    ENGINES,
    CloudEngine,
    CloudFailure,
    CloudResult,
    LocalResult,
    OnboardResult,
    VehicleEngine,
)

__all__ = [
    "ENGINES",
    "CloudEngine",
    "CloudFailure",
    "CloudResult",
    "LocalResult",
    "OnboardResult",
    "VehicleEngine",
]
