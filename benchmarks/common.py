"""What the benchmark scripts share: the machine's description and load, progress output."""

from __future__ import annotations

import functools
import json
import os
import platform
import resource
import subprocess
import sys
import time


def log(*args) -> None:
    """Progress to stderr (stdout carries the JSON lines)."""
    print(*args, file=sys.stderr, flush=True)


def peak_rss_mb() -> float:
    """Peak resident memory of this process (MB, one decimal)."""
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kilobytes on Linux, bytes on macOS
    return round(kb / (1024.0 if sys.platform != "darwin" else 1024.0**2), 1)


def load_avg() -> float | None:
    """The machine's 1-minute load average (other work on the machine slows every case)."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


@functools.cache
def code_version(checkout: str | None = None) -> str | None:
    """The commit of ``checkout`` (default: this one) as a short hash, ``+dirty`` with uncommitted
    changes, or None outside git. Changes under ``benchmarks/results/`` (a results file being
    written) do not count."""
    here = checkout or os.path.dirname(os.path.abspath(__file__))
    try:
        run = lambda *cmd: subprocess.run(
            ["git", "-C", here, *cmd], check=False, capture_output=True, text=True
        )
        rev, dirty = (
            run("rev-parse", "--short", "HEAD"),
            run("status", "--porcelain", "--", ":(top)", ":(top,exclude)benchmarks/results"),
        )
    except OSError:
        return None
    if rev.returncode:
        return None
    return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def machine() -> dict:
    """CPU model, cores (all and usable), Python, platform and the JAX packages' versions.

    Reads the versions from the installed metadata, so it does not import JAX (a parent process
    that only launches the cases stays light)."""
    from importlib import metadata

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.lower().startswith("model name"))
    except (OSError, StopIteration):
        pass
    info = {"cpu": cpu, "cores": os.cpu_count()}
    if hasattr(os, "sched_getaffinity"):
        info["cores_usable"] = len(os.sched_getaffinity(0))
    info.update(python=platform.python_version(), platform=platform.platform())
    for package in ("jax", "jaxlib"):
        try:
            info[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            pass
    return info


def emit(row: dict, machine_info: dict) -> None:
    """Print one result line on stdout: ``row`` with the checkout's commit (``code``) and the
    machine's description added."""
    print(json.dumps({**row, "code": code_version(), "machine": machine_info}), flush=True)


def load_against(path: str):
    """The ``jaxerode`` package of another checkout at ``path``, copied and imported as
    ``jaxerode_against`` (so both versions run in one process), and that checkout's commit
    (``+dirty`` with uncommitted changes). Exits with a message where the package is missing or
    imports itself by name (only relative imports can be aliased)."""
    import atexit
    import importlib
    import pathlib
    import re
    import shutil
    import tempfile

    src = pathlib.Path(path, "jaxerode")
    if not (src / "__init__.py").exists():
        raise SystemExit(f"--against: no jaxerode package in {path}")
    for f in src.rglob("*.py"):
        if re.search(r"^\s*(from|import) jaxerode\b", f.read_text(), re.MULTILINE):
            raise SystemExit(f"--against: {f} imports jaxerode by name; only relative imports can be aliased")
    root = tempfile.mkdtemp(prefix="jaxerode-against-")
    atexit.register(shutil.rmtree, root, True)
    shutil.copytree(src, pathlib.Path(root, "jaxerode_against"))
    sys.path.insert(0, root)
    return importlib.import_module("jaxerode_against"), code_version(path)


def interleaved(calls: dict, rounds: int, per_call: int = 1) -> dict:
    """Milliseconds per call (divided by ``per_call``) of each zero-argument function in ``calls``
    (each ends with ``jax.block_until_ready``), ``rounds`` times, the functions taking turns and
    their order reversed every other round, so that each sees the same machine."""
    times = {k: [] for k in calls}
    for i in range(rounds):
        for k in list(calls) if i % 2 == 0 else list(calls)[::-1]:
            t0 = time.perf_counter()
            calls[k]()
            times[k].append((time.perf_counter() - t0) * 1e3 / per_call)
    return times


def medians(times: dict, digits: int = 3) -> dict:
    """``ms_{key}`` (the median) and ``ms_{key}_min`` of each entry of ``interleaved``'s result, in ms."""
    import statistics

    out = {}
    for key, ms in times.items():
        out[f"ms_{key}"] = round(statistics.median(ms), digits)
        out[f"ms_{key}_min"] = round(min(ms), digits)
    return out


def spread(times: list, prefix: str = "") -> dict:
    """``ms_per_step`` (the median of ``times``, ms) and its ``_min`` and ``_max``, keys prefixed."""
    import statistics

    return {
        f"{prefix}ms_per_step": round(statistics.median(times), 3),
        f"{prefix}ms_per_step_min": round(min(times), 3),
        f"{prefix}ms_per_step_max": round(max(times), 3),
    }


def timed(fn, repeats):
    """``fn()`` once to compile and warm, then ``repeats`` times: the median, least and most
    wall time (ms)."""
    import statistics

    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times), 1e3 * min(times), 1e3 * max(times)


def timing_fields(med, lo, hi, repeats, load, t_start) -> dict:
    """The keys every per-case line of a timing benchmark carries, float32 cases (see
    ``levelset.py``, ``rigid.py``)."""
    return {
        "ms_per_step": round(med, 3),
        "ms_per_step_min": round(lo, 3),
        "ms_per_step_max": round(hi, 3),
        "repeats": repeats,
        "load_avg_1min_before": load,
        "peak_rss_mb": peak_rss_mb(),
        "wall_s": round(time.perf_counter() - t_start, 1),
        "dtype": "float32",
        "machine": machine(),
    }
