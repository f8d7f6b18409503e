"""The vehicle node's records of a run: one telemetry line per frame (``telemetry.jsonl``,
flushed as it goes), with ``--record`` each reply's CPM bytes (``cpm.jsonl``, bounded), and the
summary written at exit (``summary.json``), read back from the telemetry file so that nothing
grows in memory per frame."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common.adaptation.profile import Profile
from common.compute.base import VehicleEngine
from common.compute.torch_engine import TorchVehicleEngine
from common.reports.progress import ProgressTracker
from common.reports.run_content import CPM_LOG, MAX_CPM_LOG_BYTES, cpm_line
from vehicle.accuracy import AccuracyRecorder, short_name
from vehicle.results import FrameResult
from vehicle.settings import VehicleSettings
from vehicle.summary import config_accuracies, estimates_summary, summarize, telemetry_line


class RunRecords:
    """The files of one run in ``settings.out``; :meth:`add` each frame's result, :meth:`close`
    at the end, then :meth:`write_summary`."""

    def __init__(
        self,
        settings: VehicleSettings,
        engine: VehicleEngine,
        accuracy: AccuracyRecorder | None,
        truth: Callable[[float], float] | None,
        log: Callable[[str], None],
    ) -> None:
        self.settings = s = settings
        self.engine = engine
        self.accuracy = accuracy
        self._truth = truth
        self._log = log
        label = short_name(accuracy.metric) if accuracy is not None else "accuracy"
        self.progress = ProgressTracker(s.lat_max_ms, s.duration_s, label)
        self._telemetry = (s.out / "telemetry.jsonl").open("w")
        # --record: each reply's CPM bytes, for the recording written when the run ends.
        self._cpm_log = (s.out / CPM_LOG).open("w") if s.record else None
        self._cpm_log_bytes = 0

    def add(self, r: FrameResult) -> None:
        """The frame's telemetry line (and its CPM bytes, and its accuracy), written now."""
        s = self.settings
        rec = telemetry_line(
            r, vehicle_id=s.vehicle_id, lat_max_ms=s.lat_max_ms, decode_cpm=s.decode_cpm,
            bw_true_mbps=self._truth(r.capture_time) if self._truth else None,
            engine=self.engine.name,
        )  # fmt: skip
        if self.accuracy is not None and isinstance(self.engine, TorchVehicleEngine):
            self.accuracy.add(r, self.engine.sample_token(r.seq))
            self.engine.forget(r.seq)
            rec["nds_window"] = self.accuracy.window_nds()
        if self._cpm_log is not None and r.cpm:
            self._keep_cpm(r)
        self._telemetry.write(json.dumps(rec) + "\n")
        self._telemetry.flush()
        self.progress.add(rec)

    def _keep_cpm(self, r: FrameResult) -> None:
        """Append the reply's CPM bytes to cpm.jsonl, up to MAX_CPM_LOG_BYTES (then said once)."""
        assert self._cpm_log is not None
        line = json.dumps(cpm_line(r.seq, r.cpm)) + "\n"
        if self._cpm_log_bytes + len(line) > MAX_CPM_LOG_BYTES:
            if self._cpm_log_bytes <= MAX_CPM_LOG_BYTES:
                self._log(f"vehicle: {CPM_LOG} reached {MAX_CPM_LOG_BYTES >> 20} MiB: later CPMs "
                          "are not recorded")  # fmt: skip
                self._cpm_log_bytes = MAX_CPM_LOG_BYTES + 1
            return
        self._cpm_log.write(line)
        self._cpm_log.flush()
        self._cpm_log_bytes += len(line)

    def closers(self) -> list[Callable[[], None]]:
        """What closes the files (and the accuracy recorder)."""
        out = [self._telemetry.close]
        if self._cpm_log is not None:
            out.append(self._cpm_log.close)
        if self.accuracy is not None:
            out.append(self.accuracy.close)
        return out

    def write_summary(
        self, profile: Profile, node: dict[str, Any], estimates: Any
    ) -> dict[str, Any]:
        """The run's summary (``node``: the driver's status report at the end), written to
        ``summary.json`` and returned."""
        s = self.settings
        # The telemetry file is the record (flushed per frame); nothing grows in memory per frame.
        with (s.out / "telemetry.jsonl").open() as f:
            out = summarize(
                (json.loads(line) for line in f if line.strip()), s.lat_max_ms,
                config_accuracies(profile), profile.accuracy_metric.name,
                profile.accuracy_metric.label,
            )  # fmt: skip
        out["node"] = node
        out["estimates"] = estimates_summary(estimates)
        out["settings"] = json.loads(s.model_dump_json())  # the key as its fingerprint only
        out["warnings"] = s.warnings()
        out["profile"] = profile.name
        out["engine"] = self.engine.name
        out["engine_config"] = self.engine.describe()
        if self.accuracy is not None:
            out["accuracy_vs_ground_truth"] = self.accuracy.summary()
            out["camera_frames"] = {"source": s.source, "dataroot": str(self.accuracy.dataroot)}
        path: Path = s.out / "summary.json"
        path.write_text(json.dumps(out, indent=2) + "\n")
        return out
