"""Peak memory of this process: resident set (Linux ``VmHWM``) and, on a CUDA device, what torch's
allocator held (``torch.cuda.max_memory_allocated``), each with a reset between measured phases.

The device functions take ``cuda`` (standing in for ``torch.cuda``: ``reset_peak_memory_stats``,
``max_memory_allocated``) for tests; for a CPU device they do nothing and return None.
"""

from __future__ import annotations

import resource
from pathlib import Path
from typing import Any

_MB = 1024.0 * 1024.0


def reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark of this process (Linux ``clear_refs`` 5); False if not possible."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def peak_rss_mb() -> float:
    """Peak resident set since the process started or the last :func:`reset_peak_rss`, MB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cuda(device: Any, cuda: Any) -> Any:
    if device is None or getattr(device, "type", str(device).partition(":")[0]) != "cuda":
        return None
    if cuda is None:
        import torch  # lazy: only a CUDA device needs it

        cuda = torch.cuda
    return cuda


def reset_peak_device(device: Any, *, cuda: Any = None) -> bool:
    """Reset torch's peak-allocation mark on a CUDA ``device``; False for any other device."""
    c = _cuda(device, cuda)
    if c is None:
        return False
    c.reset_peak_memory_stats(device)
    return True


def peak_device_mb(device: Any, *, cuda: Any = None) -> float | None:
    """Most memory torch's allocator held on a CUDA ``device`` since the last reset, MB
    (``torch.cuda.max_memory_allocated``); None for any other device."""
    c = _cuda(device, cuda)
    if c is None:
        return None
    return float(c.max_memory_allocated(device)) / _MB
