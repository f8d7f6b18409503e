"""``bevsplit bench ...``: benchmarks that print a table and can write JSON.

Each command is a thin wrapper; the measuring code lives in ``bevsplit/benchmarks/`` (imported
inside each command, so that ``bevsplit --help`` does not load torch). A bad option or an unwritable
``--json`` path is one line on stderr and exit code 2, found before anything is measured where it can
be.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import typer

from bevsplit.bench_settings import (
    CodecBench,
    CompareBench,
    ConvsBench,
    CoreBench,
    CpmBench,
    DecoderBench,
    EnginesBench,
    FleetBench,
    FragmentsBench,
    LinkBench,
    ModelBench,
    SimBench,
    SystemBench,
    WorldBench,
)
from bevsplit.benchmarks import core as core_bench
from bevsplit.benchmarks import cpm as cpm_bench
from bevsplit.benchmarks import decoder as decoder_bench
from bevsplit.benchmarks import world as world_bench
from bevsplit.benchmarks.report import BenchError, check_json_path
from common.cli.errors import fail
from common.cli.options import node_command
from common.world.build import WorldError, parse_size

app = typer.Typer(
    name="bench", help="Benchmarks (tables on the terminal, --json FILE).", no_args_is_help=True
)


@contextmanager
def _bench(name: str, json_out: Path | None, **counts: int) -> Iterator[None]:
    """Check the output path and the counts (each at least 1), run, and turn a
    :class:`BenchError` into one line and exit code 2."""
    try:
        check_json_path(json_out)
        for option, value in counts.items():
            if value < 1:
                raise BenchError(f"--{option.replace('_', '-')} must be at least 1, got {value}")
        yield
    except BenchError as exc:
        fail(str(exc), f"bench {name}")


def _ints(text: str, option: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise BenchError(f"{option} takes comma-separated integers, got {text[:80]!r}") from None


@app.command("core")
@node_command(CoreBench, "bench core")
def bench_core(s: CoreBench) -> None:
    """optPar call time and the whole default evaluation grid over a 654-sample trace."""
    json_out, repeats = s.json_out, s.repeats
    with _bench("core", json_out, repeats=repeats):
        core_bench.run(json_out=json_out, repeats=repeats)


@app.command("world")
@node_command(WorldBench, "bench world")
def bench_world(s: WorldBench) -> None:
    """Six-camera samples (images and masks) per second, and a dataroot written end to end."""
    json_out, sizes, samples, scenes, samples_per_scene, workers = (
        s.json_out,
        s.sizes,
        s.samples,
        s.scenes,
        s.samples_per_scene,
        s.workers,
    )
    with _bench("world", json_out, samples=samples, scenes=scenes, workers=workers):
        try:
            parsed = tuple(parse_size(x) for x in sizes.split(",") if x.strip())
        except WorldError as exc:
            raise BenchError(str(exc).replace("--image-size", "--sizes")) from None
        if not parsed:
            raise BenchError("--sizes names no image size")
        if samples_per_scene < 2:
            raise BenchError(f"--samples-per-scene must be at least 2, got {samples_per_scene}")
        world_bench.run(json_out, parsed, samples, scenes, samples_per_scene, workers)


@app.command("codec")
@node_command(CodecBench, "bench codec")
def bench_codec(s: CodecBench) -> None:
    """Feature size, ratio, encode/decode time per precision x codec x clip, per model and split."""
    json_out, models, splits, repeats, threads, source, dataroot, checkpoint = (
        s.json_out,
        s.models,
        s.splits,
        s.repeats,
        s.threads,
        s.source,
        s.dataroot,
        s.checkpoint,
    )
    with _bench("codec", json_out, repeats=repeats, threads=threads):
        # lazy: loads torch, which --help need not wait for.
        from bevsplit.benchmarks import codec
        from common.datasets.nuscenes import NuScenesSourceError
        from common.world.source import check_source

        try:
            check_source(source, dataroot)
        except NuScenesSourceError as exc:
            raise BenchError(str(exc)) from None
        try:
            codec.run(
                json_out=json_out,
                models=tuple(m for m in models.split(",") if m),
                splits=_ints(splits, "--splits") or None,
                repeats=repeats,
                threads=threads,
                source=source,
                dataroot=dataroot,
                checkpoint=checkpoint,
            )
        except NuScenesSourceError as exc:
            raise BenchError(str(exc)) from None


@app.command("decoder")
@node_command(DecoderBench, "bench decoder")
def bench_decoder(s: DecoderBench) -> None:
    """Frame decoder peak memory vs max_raw_bytes, valid and adversarial frames (target 2x)."""
    json_out, max_raw_mb, precisions, codecs = s.json_out, s.max_raw_mb, s.precisions, s.codecs
    with _bench("decoder", json_out):
        chosen_p = tuple(x for x in precisions.split(",") if x.strip())
        chosen_c = tuple(x for x in codecs.split(",") if x.strip())
        bad = [x for x in chosen_p if x not in decoder_bench.PRECISIONS]
        bad += [x for x in chosen_c if x not in decoder_bench.CODECS]
        if bad or not chosen_p or not chosen_c:
            raise BenchError(f"unknown or no precisions/codecs: {', '.join(bad)[:80]}")
        if not 0.0625 <= max_raw_mb <= 4096:
            raise BenchError(f"--max-raw-mb must be in [0.0625, 4096], got {max_raw_mb}")
        decoder_bench.run(
            json_out=json_out, max_raw_mb=max_raw_mb, precisions=chosen_p, codecs=chosen_c
        )


@app.command("fragments")
@node_command(FragmentsBench, "bench fragments")
def bench_fragments(s: FragmentsBench) -> None:
    """Fragment + reassemble throughput (1200 B, 8 KiB) and nano split-1 encode vs compute."""
    json_out, frame_mb, seconds, repeats, skip_model, model = (
        s.json_out,
        s.frame_mb,
        s.seconds,
        s.repeats,
        s.skip_model,
        s.model,
    )
    with _bench("fragments", json_out, repeats=repeats):
        if not (frame_mb > 0 and seconds > 0):
            raise BenchError("--frame-mb and --seconds must be above 0")
        # lazy: loads torch, which --help need not wait for.
        from bevsplit.benchmarks import fragments as fragments_bench

        fragments_bench.run(
            json_out=json_out,
            frame_mb=frame_mb,
            seconds=seconds,
            repeats=repeats,
            skip_model=skip_model,
            model=model,
        )


@app.command("link")
@node_command(LinkBench, "bench link")
def bench_link(s: LinkBench) -> None:
    """Link model offers/s and schedule queries/s; live shaper rate accuracy and lateness."""
    json_out, seconds, budget, load_factor, skip_live, offers, queries = (
        s.json_out,
        s.seconds,
        s.budget,
        s.load_factor,
        s.skip_live,
        s.offers,
        s.queries,
    )
    with _bench("link", json_out, offers=offers, queries=queries):
        # lazy: loads ZeroMQ, which --help need not wait for.
        from bevsplit.benchmarks import link

        link.run(
            json_out=json_out,
            seconds=seconds,
            budget=budget,
            load_factor=load_factor,
            skip_live=skip_live,
            offers=offers,
            queries=queries,
        )


@app.command("model")
@node_command(ModelBench, "bench model")
def bench_model(s: ModelBench) -> None:
    """BEVFormer: unsplit forward per config (1/2 threads, peak RSS), local time and feature size
    per split k for nano and base, and a Figure-4-style plot. base at 1600x928 takes minutes."""
    json_out, plot_out, configs, split_configs, threads, split_threads, repeats, slow_s = (
        s.json_out,
        s.plot_out,
        s.configs,
        s.split_configs,
        s.threads,
        s.split_threads,
        s.repeats,
        s.slow_s,
    )
    with _bench("model", json_out, repeats=repeats):
        # lazy: loads torch, which --help need not wait for.
        from bevsplit.benchmarks import model as model_bench

        model_bench.run(
            json_out=json_out,
            plot_out=plot_out,
            configs=configs,
            split_configs=split_configs,
            threads=threads,
            repeats=repeats,
            slow_s=slow_s,
            split_threads=split_threads,
        )


@app.command("engines")
@node_command(EnginesBench, "bench engines")
def bench_engines(s: EnginesBench) -> None:
    """Engines side by side: per model, split and part, median and p10/p90 ms, first-call cost
    (export, compile), speed-up against torch eager, the issue's targets and the load average."""
    json_out, models, splits, engines, repeats, threads, provider, device, cache_dir, compile = (
        s.json_out,
        s.models,
        s.splits,
        s.engines,
        s.repeats,
        s.threads,
        s.provider,
        s.device,
        s.cache_dir,
        s.compile,
    )
    with _bench("engines", json_out, repeats=repeats, threads=threads):
        # lazy: loads torch, which --help need not wait for.
        from bevsplit.benchmarks import engines as engines_bench

        engines_bench.run(
            json_out=json_out,
            models=tuple(m for m in models.split(",") if m),
            splits=_ints(splits, "--splits"),
            engines=tuple(e for e in engines.split(",") if e),
            repeats=repeats,
            threads=threads,
            cache_dir=cache_dir,
            compile=compile,
            provider=provider,
            device=device,
        )


@app.command("convs")
@node_command(ConvsBench, "bench convs")
def bench_convs(s: ConvsBench) -> None:
    """The backbone's convolutions one at a time on ONNX Runtime, torch (oneDNN), NNPACK's
    Winograd (3x3 stride 1) and as one GEMM: ms, GFLOP/s, error, and the backbone's total (and
    each split's vehicle and cloud part) on each convolution's fastest algorithm against ONNX
    Runtime's (what a faster algorithm could gain)."""
    json_out, models, algorithms, splits, repeats, threads = (
        s.json_out,
        s.models,
        s.algorithms,
        s.splits,
        s.repeats,
        s.threads,
    )
    with _bench("convs", json_out, repeats=repeats, threads=threads):
        # lazy: loads torch, which --help need not wait for.
        from bevsplit.benchmarks import convs as convs_bench

        convs_bench.run(
            json_out=json_out,
            models=tuple(m for m in models.split(",") if m),
            algorithms=tuple(a for a in algorithms.split(",") if a),
            splits=_ints(splits, "--splits"),
            repeats=repeats,
            threads=threads,
        )


@app.command("cpm")
@node_command(CpmBench, "bench cpm")
def bench_cpm(s: CpmBench) -> None:
    """CPM codec: encode and decode time and size for 1, 10, 50, 100, 255 objects."""
    json_out, rounds, objects = s.json_out, s.rounds, s.objects
    with _bench("cpm", json_out, rounds=rounds):
        cpm_bench.run(json_out=json_out, rounds=rounds, counts=_ints(objects, "--objects"))


@app.command("system")
@node_command(SystemBench, "bench system")
def bench_system(s: SystemBench) -> None:
    """Per-frame system overhead on an unshaped link; cloud frames/s with 1, 2 and 4 vehicles."""
    json_out, model, frames, seconds, pool, period_ms, vehicles, send_rates, record = (
        s.json_out,
        s.model,
        s.frames,
        s.seconds,
        s.pool,
        s.period_ms,
        s.vehicles,
        s.send_rates,
        s.record,
    )
    with _bench("system", json_out, frames=frames, pool=pool):
        try:
            rates = tuple(float(x) for x in send_rates.split(",") if x.strip())
        except ValueError:
            raise BenchError(f"--send-rates takes numbers, got {send_rates[:80]!r}") from None
        # lazy: loads ZeroMQ, which --help need not wait for.
        from bevsplit.benchmarks import system

        if record is not None:
            # lazy: loads torch, which --help need not wait for.
            from common.cli.recording import RECORD_FORMATS, missing_package

            if record not in RECORD_FORMATS:
                raise BenchError(
                    f"--record {record[:40]!r}: expected one of {', '.join(RECORD_FORMATS)}"
                )
            if (package := missing_package(record)) is not None:
                raise BenchError(f'--record {record} needs {package}: pip install -e ".[viz]"')
        system.run(
            json_out=json_out,
            model=model,
            frames=frames,
            seconds=seconds,
            pool=pool,
            period_ms=period_ms,
            vehicle_counts=_ints(vehicles, "--vehicles"),
            send_rates_mbps=rates,
            record=record,
        )


@app.command("sim")
@node_command(SimBench, "bench sim")
def bench_sim(s: SimBench) -> None:
    """A fleet point's time by the cores' entry points (datagram, frame, timer paths) and the
    speed the per-datagram path alone allows, against the 10x target."""
    json_out, vehicles, workers, duration, seed = (
        s.json_out,
        s.vehicles,
        s.workers,
        s.duration,
        s.seed,
    )
    with _bench("sim", json_out):
        # lazy: loads ZeroMQ, which --help need not wait for.
        from bevsplit.benchmarks import sim

        sim.run(
            vehicles=vehicles, workers=workers, duration_s=duration, seed=seed, json_out=json_out
        )


@app.command("fleet")
@node_command(FleetBench, "bench fleet")
def bench_fleet(s: FleetBench) -> None:
    """A city's speed through local Ray against the 1x real-time target (100 cells of 10
    vehicles, 10 simulated minutes, flow level), and the speed-up from 1 to 2 Ray workers."""
    with _bench("fleet", s.json_out):
        # lazy: the simulation and Ray, which --help need not wait for.
        from bevsplit.benchmarks import fleet

        if s.ray not in ("local", "none"):
            raise BenchError(f"--ray must be local or none, got {s.ray[:40]!r}")
        fleet.run(
            city=s.city, duration_s=s.duration, ray_workers=_ints(s.ray_workers, "--ray-workers"),
            ray=s.ray, trace_cell=s.trace_cell, cell_model=s.cell_model, seed=s.seed,
            json_out=s.json_out,
        )  # fmt: skip


@app.command("compare")
@node_command(CompareBench, "bench compare")
def bench_compare(s: CompareBench) -> None:
    """Live runs against their simulation: violation rate, selection shares, prediction error."""
    json_out, engine, seeds, duration, sim_seeds, out, runs = (
        s.json_out,
        s.engine,
        s.seeds,
        s.duration,
        s.sim_seeds,
        s.out,
        s.runs,
    )
    with _bench("compare", json_out, sim_seeds=sim_seeds):
        if engine not in ("emulated", "torch"):
            raise BenchError(f"--engine {engine[:40]!r}: expected emulated or torch")
        if not duration > 0:
            raise BenchError(f"--duration must be positive, got {duration}")
        # lazy: loads ZeroMQ, which --help need not wait for.
        from bevsplit import compare_bench
        from bevsplit.compare import CompareError

        try:
            compare_bench.run(
                engine=engine, live_seeds=_ints(seeds, "--seeds"), duration_s=duration,
                sim_seeds=sim_seeds, out=out, runs=runs, json_out=json_out,
            )  # fmt: skip
        except (CompareError, RuntimeError) as exc:
            raise BenchError(str(exc)) from None
