"""What the benchmark scripts print about the machine they ran on."""
from __future__ import annotations

import platform
import subprocess


def cpu_name() -> str:
    """The CPU model as lscpu reports it (the figures in docs/benchmarks.md cite it)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown CPU"
