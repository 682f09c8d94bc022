#!/usr/bin/env python
"""The README's main job, timed as a user runs it: ``jaxerode run [SCENE] --out DIR`` in a fresh
process, with the compile cache off (a first run on a fresh machine) and then on and warm.

Prints one JSON object per run on stdout: ``wall_s`` (the whole command, JAX's import and the
writing of every output included), and from the run's ``summary.json`` ``compile_time_s``,
``step_time_s``, ``ms_per_step``, ``total_steps``, the files written (count and MB) and the
load average before the run.

    python benchmarks/main_job.py                     # stream3d, cold then warm
    python benchmarks/main_job.py --scene rock3d --runs cold
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import emit, load_avg, log, machine


def _size(folder: str) -> tuple[int, float]:
    count, total = 0, 0
    for root, _, files in os.walk(folder):
        for f in files:
            count += 1
            total += os.path.getsize(os.path.join(root, f))
    return count, round(total / 2**20, 2)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default=None, help="a built-in scene or file (default: the command's default)")
    p.add_argument("--runs", default="cold,warm", help="cold (cache off), warm (cache on, filled first)")
    args = p.parse_args(argv)
    info = machine()
    cache = tempfile.mkdtemp(prefix="jaxerode-bench-cache-")
    for kind in args.runs.split(","):
        if kind not in ("cold", "warm"):
            raise SystemExit(f"--runs: cold or warm, got {kind!r}")
        env = {**os.environ, "JAXERODE_CACHE": "off" if kind == "cold" else cache}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        out = tempfile.mkdtemp(prefix="jaxerode-bench-out-")
        cmd = [
            sys.executable,
            "-m",
            "jaxerode",
            "run",
            *([args.scene] if args.scene else []),
            "--out",
            out,
            "--quiet",
        ]
        if kind == "warm":  # fill the cache first
            subprocess.run(cmd + ["--overwrite"], env=env, check=True, capture_output=True)
        load = load_avg()
        log(f"main_job: {kind} run of {args.scene or 'the default scene'} ...")
        t0 = time.perf_counter()
        done = subprocess.run(cmd + ["--overwrite"], env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if done.returncode:
            raise SystemExit(f"main_job: the run failed: {done.stderr.strip()}")
        with open(os.path.join(out, "summary.json")) as f:
            s = json.load(f)
        files, mb = _size(out)
        emit(
            {
                "case": f"main_job_{kind}",
                "scene": s["scene"],
                "grid": s["grid"]["shape"],
                "frames": s["frames"],
                "wall_s": round(wall, 1),
                "compile_time_s": round(s["compile_time_s"], 1),
                "step_time_s": round(s["step_time_s"], 1),
                "ms_per_step": round(s["ms_per_step"], 2),
                "total_steps": s["total_steps"],
                "files": files,
                "output_mb": mb,
                "load_avg_1min_before": load,
            },
            info,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
