#!/usr/bin/env python
"""How much of a command-line run is compilation, and what the on-disk compilation cache saves.

Runs the same ``jaxerode`` command three times in fresh processes: with the cache off
(``JAXERODE_CACHE=off``), then twice with an empty cache folder (the first fills it, the second
reads it), always in that order, one run each. Each run's wall time includes starting Python and
importing JAX. Prints one JSON object per scene: ``off_s``, ``first_s``, ``cached_s`` (seconds),
``saved_s`` (``first_s - cached_s``), ``cache_entries`` and ``cache_mib`` (what the first run
wrote, MiB), ``same_output`` (every frame file of the cached run equals the uncached run's, to
the bit) and the machine. ``JAX_COMPILATION_CACHE_DIR`` is removed from the runs' environment
(it would override ``JAXERODE_CACHE``).

Usage::

    python benchmarks/compile_cache.py [--scenes plume,dissolve] [--frames 3]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from common import emit, load_avg, log, machine


def _run(scene: str, frames: int, out: str, cache: str) -> float:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["JAXERODE_CACHE"] = cache
    cmd = [sys.executable, "-m", "jaxerode", "run", scene, "--out", out, "--frames", str(frames), "--quiet"]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True)
    return time.perf_counter() - t0


def _frames(out: str) -> dict:
    """Every frame file's arrays, by file name."""
    import numpy as np

    folder = os.path.join(out, "frames")
    found = {}
    for name in sorted(f for f in os.listdir(folder) if f.endswith(".npz")):
        with np.load(os.path.join(folder, name)) as z:
            found[name] = {k: z[k] for k in z.files}
    return found


def _same(a: dict, b: dict) -> bool:
    import numpy as np

    return a.keys() == b.keys() and all(
        a[f].keys() == b[f].keys() and all(np.array_equal(a[f][k], b[f][k]) for k in a[f]) for f in a
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="plume,dissolve", help="comma-separated built-in scenes or files")
    ap.add_argument("--frames", type=int, default=3, help="frames each run simulates")
    args = ap.parse_args(argv)
    info = machine()
    for scene in args.scenes.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            cache = os.path.join(tmp, "cache")
            row = {
                "case": "compile_cache",
                "scene": scene,
                "frames": args.frames,
                "load_avg_1min_before": load_avg(),
            }
            log(f"{scene}: cache off ...")
            row["off_s"] = round(_run(scene, args.frames, os.path.join(tmp, "off"), "off"), 2)
            log(f"{scene}: empty cache ...")
            row["first_s"] = round(_run(scene, args.frames, os.path.join(tmp, "first"), cache), 2)
            files = [os.path.join(d, f) for d, _, fs in os.walk(cache) for f in fs]
            row["cache_entries"] = len(files)
            row["cache_mib"] = round(sum(os.path.getsize(f) for f in files) / 2**20, 2)
            log(f"{scene}: cached ...")
            row["cached_s"] = round(_run(scene, args.frames, os.path.join(tmp, "cached"), cache), 2)
            row["saved_s"] = round(row["first_s"] - row["cached_s"], 2)
            row["same_output"] = _same(
                _frames(os.path.join(tmp, "off")), _frames(os.path.join(tmp, "cached"))
            )
            emit(row, info)
    return 0


if __name__ == "__main__":
    sys.exit(main())
