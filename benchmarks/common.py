"""Shared helpers of the benchmarks: machine description, targets, timing, RESULTS.md sections."""

from __future__ import annotations

import datetime
import os
import platform
import re
import statistics
import time
from pathlib import Path

import torch

RESULTS = Path(__file__).with_name("RESULTS.md")


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            m = re.search(r"model name\s*:\s*(.+)", f.read())
            if m:
                cpu = m.group(1).strip()
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (
        f"{cpu}, {os.cpu_count()} logical cores, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), {gpu}, Python {platform.python_version()}, {platform.system()}"
    )


def today() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def workspace_targets(B: int, seed: int, length: float = 1000.0, rmin: float = 0.3, rmax: float = 0.95):
    """Reachable targets of the hanging robot: uniform directions in the lower half-space
    (below the base, z ≤ 0) and distances uniform in [rmin, rmax]·L. float64 (B, 3), mm."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(B, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    d[:, 2] = -d[:, 2].abs()
    r = rmin + (rmax - rmin) * torch.rand(B, 1, generator=g, dtype=torch.float64)
    return d * r * length


def median_time(fn, repeats: int) -> tuple[float, object]:
    """Median wall-clock seconds of ``fn()`` over ``repeats`` runs, and the last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def write_section(name: str, body: str) -> None:
    """Replace (or append) the section ``<!-- name -->`` … ``<!-- /name -->`` of RESULTS.md."""
    text = (
        RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n\nWritten by the scripts in `benchmarks/`.\n"
    )
    block = f"<!-- {name} -->\n{body.rstrip()}\n<!-- /{name} -->"
    pattern = re.compile(rf"<!-- {re.escape(name)} -->.*?<!-- /{re.escape(name)} -->", re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    RESULTS.write_text(text)
