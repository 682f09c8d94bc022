"""What the benchmark scripts share: the machine's description and load, progress output."""

from __future__ import annotations

import os
import platform
import resource
import sys


def log(*args) -> None:
    """Progress to stderr (stdout carries the JSON lines)."""
    print(*args, file=sys.stderr, flush=True)


def peak_rss_mb() -> float:
    """Peak resident memory of this process (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def load_avg() -> float | None:
    """The machine's 1-minute load average (other work on the machine slows every case)."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def machine() -> dict:
    """CPU model, usable cores, Python, platform and JAX version."""
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import jax

    return {
        "cpu": cpu,
        "cores_usable": len(os.sched_getaffinity(0)),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "jax": jax.__version__,
    }
