"""The helper of ``scripts/gpu-check.sh``: diagnose the machine, then tabulate what was measured.

``python -m bevsplit.gpu_check diagnose --device cuda`` prints torch's version and build, whether
CUDA is available, the GPUs, and what each precision computes in there (fp8: float16, or float8
where torch and the GPU run it); it exits 3 with one line when the device is not there (the
script has checked the modules the profiler imports before).

``python -m bevsplit.gpu_check table --out DIR --steps STEPS FILE.json ...`` turns the profiles the
script measured (or, for a step cut short by its time box, the configurations its
``FILE.json.partial.json`` holds) into ``DIR/gpu-check.md`` and ``DIR/gpu-check.json``: per
configuration, the measured stage means beside the paper's latency-breakdown figures for the same
(split, precision) (``paper`` profile: BEVFormer base on a Jetson Orin and V100s), labelled as the
paper's. ``STEPS`` is the script's log of its steps (name, status, seconds), copied into both.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.adaptation.profile import ConfigProfile, Profile, ProfileError, load_profile
from common.perception.device import DeviceError, describe_device, resolve_device

PAPER_LABEL = "paper (Table 4: Jetson Orin + V100, BEVFormer base)"
EXIT_NO_DEVICE = 3

# Columns: (key, heading). Times in ms; encode = clip + quantize + compression (the paper's
# "compression" covers its clipping, quantization and zlib).
COLUMNS = (
    ("model", "model"),
    ("split", "split"),
    ("precision", "prec."),
    ("source", "source"),
    ("backbone_ms", "backbone"),
    ("encode_ms", "encode"),
    ("decompression_ms", "decompr."),
    ("head_ms", "head"),
    ("cpm_ms", "CPM"),
    ("local_ms", "local"),
    ("cloud_ms", "cloud"),
    ("v2c_ms", "V2C"),
    ("c2v_ms", "C2V"),
    ("e2e_ms", "e2e"),
    ("payload_kb", "payload kB"),
    ("vehicle_device_mb", "veh. GPU MB"),
    ("cloud_device_mb", "cloud GPU MB"),
)


# ------------------------------------------------------------------------------ diagnose


def diagnose(device: str, out=sys.stdout) -> int:
    """Print what this machine has; 0 if ``device`` is usable, else :data:`EXIT_NO_DEVICE`."""
    # lazy: torch and the profiler (the model), which the table step does not need
    import torch

    from common.profiling.profiler import compute_dtypes

    say = lambda line: print(line, file=out, flush=True)  # noqa: E731
    say(
        f"python {sys.version.split()[0]}; torch {torch.__version__}, CUDA build {torch.version.cuda}"
    )
    available = torch.cuda.is_available()
    say(f"torch.cuda.is_available(): {available}; devices: {torch.cuda.device_count()}")
    for i in range(torch.cuda.device_count() if available else 0):
        cap = torch.cuda.get_device_capability(i)
        mem = torch.cuda.get_device_properties(i).total_memory / 2**30
        say(
            f"  cuda:{i}: {torch.cuda.get_device_name(i)}, capability {cap[0]}.{cap[1]}, {mem:.0f} GiB"
        )
    try:
        dev = resolve_device(device, "BEVSPLIT_GPU_CHECK_DEVICE")
    except DeviceError as exc:
        say(f"gpu-check: {exc}: nothing measured")
        return EXIT_NO_DEVICE
    dtypes = compute_dtypes(("fp32", "fp16", "fp8"), dev)
    say(
        f"device {describe_device(dev)}: "
        + ", ".join(f"{p} computes in {d}" for p, d in dtypes.items())
    )
    return 0


# --------------------------------------------------------------------------------- table


def _mean(cfg: ConfigProfile, *names: str) -> float | None:
    found = [c.mean_ms for n in names if (c := cfg.component(n)) is not None]
    return sum(found) if found else None


def measured_row(model: str, cfg: ConfigProfile, device: str, partial: bool) -> dict[str, Any]:
    peaks = cfg.peak_memory_mb or {}
    return {
        "model": model,
        "split": cfg.split,
        "precision": cfg.precision,
        "source": f"measured, {device}" + (" (partial: step cut short)" if partial else ""),
        "backbone_ms": _mean(cfg, "backbone"),
        "encode_ms": _mean(cfg, "clip", "quantize", "compression"),
        "decompression_ms": _mean(cfg, "decompression"),
        "head_ms": _mean(cfg, "head"),
        "cpm_ms": _mean(cfg, "cpm"),
        "local_ms": cfg.local_ms,
        "cloud_ms": cfg.cloud_ms,
        "v2c_ms": None,  # no link in a profile run
        "c2v_ms": None,
        "e2e_ms": None,
        "payload_kb": cfg.payload_bits / 8e3,
        "vehicle_device_mb": peaks.get("vehicle_device"),
        "cloud_device_mb": peaks.get("cloud_device"),
    }


def paper_row(cfg: ConfigProfile) -> dict[str, Any]:
    return {
        "model": "base",
        "split": cfg.split,
        "precision": cfg.precision,
        "source": PAPER_LABEL,
        "backbone_ms": _mean(cfg, "backbone"),
        "encode_ms": _mean(cfg, "compression"),
        "decompression_ms": _mean(cfg, "decompression"),
        "head_ms": _mean(cfg, "head"),
        "cpm_ms": None,
        "local_ms": cfg.local_ms,
        "cloud_ms": cfg.cloud_ms,
        "v2c_ms": _mean(cfg, "v2c"),
        "c2v_ms": _mean(cfg, "c2v"),
        "e2e_ms": cfg.measured_e2e.mean_ms if cfg.measured_e2e else None,
        "payload_kb": cfg.payload_bits / 8e3,
        "vehicle_device_mb": None,
        "cloud_device_mb": None,
    }


def _partial_configs(path: Path) -> tuple[str, list[ConfigProfile]]:
    """The device and the configurations a cut-short profiler run had finished (its
    ``.partial.json``)."""
    # lazy: the profiler imports torch and the pipelines
    from common.profiling.profiler import Measurement, to_config

    data = json.loads(path.read_text())
    device = str(data.get("settings", {}).get("device", "?"))
    return device, [to_config(Measurement(**m)) for m in data.get("done", [])]


def load_measured(path: Path) -> tuple[str, str, list[ConfigProfile], bool] | None:
    """(model, device, configurations, partial) of one step's output; None if it left nothing."""
    model = path.stem
    if path.is_file():
        prof: Profile = load_profile(path)
        return model, prof.source.device or "?", list(prof.configs), False
    part = path.with_name(path.name + ".partial.json")
    if part.is_file():
        device, configs = _partial_configs(part)
        return (model, device, configs, True) if configs else None
    return None


def build_rows(paths: Sequence[Path], paper: Profile) -> tuple[list[dict[str, Any]], list[str]]:
    """Measured rows (each base row followed by the paper's for the same configuration) and the
    names of the steps that left nothing."""
    by_key = {(c.split, c.precision): c for c in paper.configs if c.mode == "hybrid"}
    rows: list[dict[str, Any]] = []
    empty: list[str] = []
    for path in paths:
        got = load_measured(path)
        if got is None:
            empty.append(path.stem)
            continue
        model, device, configs, partial = got
        for cfg in configs:
            rows.append(measured_row(model, cfg, device, partial))
            ref = by_key.get((cfg.split, cfg.precision))
            if model == "base" and ref is not None:
                rows.append(paper_row(ref))
    return rows, empty


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value)


def markdown(rows: list[dict[str, Any]], steps: list[str], empty: list[str]) -> str:
    lines = [
        "# bevsplit GPU check",
        "",
        "Stage means in ms. encode = clip + quantize + compression (the paper's 'compression' "
        "column); local = backbone + encode; cloud = decompression + head (+ CPM, measured "
        "only). V2C, C2V and e2e are the paper's (a profile run has no link). Rows labelled "
        f"'{PAPER_LABEL}' are the paper's latency-breakdown figures (the shipped `paper` "
        "profile), not measurements of this machine; measured rows use random weights and "
        "synthetic inputs.",
        "",
        "| " + " | ".join(h for _, h in COLUMNS) + " |",
        "|" + "|".join("---" for _ in COLUMNS) + "|",
    ]
    lines += ["| " + " | ".join(_cell(r[k]) for k, _ in COLUMNS) + " |" for r in rows]
    if empty:
        lines += ["", f"Nothing measured for: {', '.join(empty)} (see the steps below)."]
    lines += ["", "## Steps", "", "```", *steps, "```", ""]
    return "\n".join(lines)


def write_table(out: Path, paths: Sequence[Path], steps_file: Path | None) -> list[dict[str, Any]]:
    paper = load_profile("paper")
    rows, empty = build_rows(paths, paper)
    steps = steps_file.read_text().splitlines() if steps_file and steps_file.is_file() else []
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu-check.md").write_text(markdown(rows, steps, empty))
    (out / "gpu-check.json").write_text(
        json.dumps({"rows": rows, "not_measured": empty, "steps": steps}, indent=2)
    )
    return rows


# ---------------------------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bevsplit.gpu_check")
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("diagnose", help="What this machine has; exit 3 without the device.")
    d.add_argument("--device", default="cuda")
    t = sub.add_parser("table", help="The measured profiles beside the paper's figures.")
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--steps", type=Path, default=None)
    t.add_argument("profiles", type=Path, nargs="+")
    args = ap.parse_args(argv)
    if args.command == "diagnose":
        return diagnose(args.device)
    try:
        rows = write_table(args.out, args.profiles, args.steps)
    except (ProfileError, OSError, ValueError) as exc:
        print(f"gpu-check: table: {exc}", file=sys.stderr)
        return 2
    print(f"gpu-check: {len(rows)} rows in {args.out}/gpu-check.md and gpu-check.json")
    print((args.out / "gpu-check.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
