"""Imports go at the top of the module, so that the dependency graph is visible. An import inside
a function is allowed only in a CLI entry point (:data:`ENTRY_POINTS`), for a slow or optional
dependency that ``--help`` should not wait for, with the reason in a ``# lazy:`` comment on its
line or on the comment lines just above its group of imports.

The modules that still import inside functions are listed in :data:`PENDING` with how many such
imports they have; the count may only go down (a new one fails, and so does a stale entry)."""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "vehicle", "cloud", "link", "bevsplit")
#: The console script and the modules that define its commands (and ``python -m
#: bevsplit.gpu_check``, the helper of scripts/gpu-check.sh).
ENTRY_POINTS = frozenset(
    {"bevsplit/cli.py", "bevsplit/bench.py", "bevsplit/offline.py", "vehicle/cli.py",
     "cloud/cli.py", "link/cli.py", "bevsplit/gpu_check.py"}
    | {str(p.relative_to(ROOT)) for p in (ROOT / "bevsplit").glob("*_cli.py")}
)  # fmt: skip
MARK = "lazy:"
#: Modules with function-level imports that break the rule today -> how many (only down).
PENDING: dict[str, int] = {
    "bevsplit/benchmarks/convs.py": 1,  # onnx, the optional extra, only for --algorithms onnx
    "bevsplit/benchmarks/report.py": 2,  # torch (machine()): every benchmark and bench --help import this
    "bevsplit/demo.py": 4,  # torch and rerun: the emulated runs (simulation, compare) go without
    "common/cli/recording.py": 3,  # the viz extra, per --record kind
    "common/codec/frame.py": 2,  # torch: the codec loads without it (the cloud's protocol)
    "common/codec/quantization.py": 2,  # torch: as frame.py
    "common/compute/export.py": 1,  # onnxscript, the onnx extra
    "common/compute/fused_attention.py": 1,  # cpp_extension (setuptools), only to build
    "common/compute/onnx_engine.py": 2,  # onnxruntime, the onnx extra
    "common/datasets/accuracy.py": 4,  # nuscenes-devkit, not a dependency
    "common/datasets/ground_truth.py": 1,  # nuscenes-devkit
    "common/datasets/nds.py": 7,  # nuscenes-devkit
    "common/datasets/nuscenes.py": 2,  # the devkit's CAN bus; Pillow, not at the vehicle's start
    "common/datasets/splits.py": 1,  # nuscenes-devkit
    "common/datasets/targets.py": 1,  # nuscenes-devkit
    "common/perception/cpm/spec.py": 1,  # asn1tools (40 ms): --help imports this
    "common/perception/model/__init__.py": 2,  # the network's code: the emulated vehicle starts without it
    "common/perception/device.py": 3,  # torch: the settings (--help) parse devices
    "common/perception/pipeline.py": 2,  # torch: the emulated engine imports this
    "common/reports/progress_bar.py": 1,  # rich's bar (14 ms at the vehicle's start), only on a terminal
    "common/profiling/memory.py": 1,  # torch, only on CUDA: --help imports this
    "bevsplit/runner.py": 1,  # Ray, the optional extra, only when --ray asks for it
    "common/world/meshes.py": 2,  # panda3d: --help imports this
    "common/world/source.py": 1,  # the world's renderer and writer (20 ms at the vehicle's start)
    "common/world/build.py": 2,  # Pillow: bench and world import this at --help
    "common/world/render.py": 3,  # panda3d: bench and world import this at --help
    "link/settings.py": 1,  # the trace reader (4 ms at the link's start), only with a trace
    "vehicle/accuracy.py": 1,  # the world's build (20 ms at the vehicle's start)
    "vehicle/checks.py": 1,  # torch (the model package): --help imports this
}  # fmt: skip


def function_imports(text: str) -> list[ast.stmt]:
    """Every import statement inside a function body (nested functions' counted once)."""
    seen: dict[int, ast.stmt] = {}
    for fn in ast.walk(ast.parse(text)):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    seen.setdefault(id(node), node)
    return sorted(seen.values(), key=lambda n: n.lineno)


def is_marked(lines: list[str], node: ast.stmt) -> bool:
    """A ``# lazy:`` comment on the import's lines, or above its group of imports (the import
    lines and comments just above it, blank lines between isort's sections included)."""
    first, last = node.lineno - 1, (node.end_lineno or node.lineno) - 1
    if any(MARK in line.lower() for line in lines[first : last + 1]):
        return True
    i = first - 1
    while i >= 0:
        s = lines[i].strip()
        if s.startswith("#"):
            if MARK in s.lower():
                return True
        elif s and not (s.startswith(("import ", "from ", ")")) or s.endswith(",")):
            return False  # code: the imports above belong to something else
        i -= 1
    return False


def violations(root: Path = ROOT) -> Counter:
    """Module path -> function-level imports that break the rule."""
    bad: Counter = Counter()
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            rel = str(path.relative_to(root))
            text = path.read_text()
            lines = text.splitlines()
            for node in function_imports(text):
                if rel not in ENTRY_POINTS or not is_marked(lines, node):
                    bad[rel] += 1
    return bad


def test_function_level_imports_only_at_entry_points_with_a_reason():
    bad = violations()
    grown = {m: n for m, n in bad.items() if n > PENDING.get(m, 0)}
    assert not grown, (
        "imports inside functions outside a CLI entry point, or without a '# lazy:' reason "
        f"(module: count now, allowed): {[(m, n, PENDING.get(m, 0)) for m, n in grown.items()]}"
    )
    stale = {m: n for m, n in PENDING.items() if bad.get(m, 0) < n}
    assert not stale, f"PENDING is stale, lower these counts: {stale} (now {dict(bad)})"


def test_the_checker_sees_marked_and_unmarked_imports(tmp_path):
    (tmp_path / "bevsplit").mkdir()
    (tmp_path / "bevsplit" / "x_cli.py").write_text(
        "import json\n\n\ndef a():\n    # Lazy: torch takes a second.\n    import torch\n"
        "    from common import y\n\n    import json as j\n    x = 1\n    import os\n\n\ndef b():\n"
        "    import numpy  # lazy: slow\n\n\ndef c():\n    import zlib\n"
    )
    (tmp_path / "bevsplit" / "lib.py").write_text("def d():\n    import torch  # lazy: slow\n")
    for pkg in ("common", "vehicle", "cloud", "link"):
        (tmp_path / pkg).mkdir()
    text = (tmp_path / "bevsplit" / "x_cli.py").read_text()
    lines = text.splitlines()
    marks = [is_marked(lines, n) for n in function_imports(text)]
    # torch, y (the same group), j (the next isort section), os (after code), numpy, zlib
    assert marks == [True, True, True, False, True, False]
    global ENTRY_POINTS
    saved = ENTRY_POINTS
    ENTRY_POINTS = frozenset({"bevsplit/x_cli.py"})
    try:
        assert violations(tmp_path) == {"bevsplit/x_cli.py": 2, "bevsplit/lib.py": 1}
    finally:
        ENTRY_POINTS = saved


def test_the_cli_starts_without_torch():
    """``bevsplit --help`` and every command's flags load without torch (about a second of start
    on this machine): torch is imported where a command computes, not where it is declared."""
    code = "import sys, bevsplit.cli; print(sorted(m for m in ('torch', 'onnxruntime', 'panda3d') if m in sys.modules))"
    got = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
        cwd=Path(__file__).resolve().parents[1],
    )  # fmt: skip
    assert got.returncode == 0, got.stderr
    assert got.stdout.strip() == "[]", got.stdout
