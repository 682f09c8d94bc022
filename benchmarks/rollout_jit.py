#!/usr/bin/env python
"""Does the jit around a fitting problem's rollout change the compiled loss's speed?

``fitting.problem`` rolls out through ``_jit_segments``, a jit at module level, also inside the
differentiated residuals (so that a fit traces the rollout's Python once). This times, in one
process and interleaved call by call, the loss of the ``gradient_cost`` flume (200 steps of
0.002 s, erosion k and tau_c free) two ways: the rollout inlined (``_segments`` called directly,
as before commit 1d25c7c) and through the nested jit. Separate processes on this 2-core machine
differ by up to 40% from run to run; interleaving in one process cancels most of that.

Prints one JSON object per function (``forward``: ``jax.jit(loss)``; ``rev``: ``jax.grad``;
``fwd``: ``jax.jacfwd``) with the median and fastest of ``--repeats`` calls of each variant (ms).

Usage::

    python benchmarks/rollout_jit.py [--steps 200] [--repeats 12] [--functions forward,rev,fwd]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

from common import emit, load_avg, log, machine


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=12)
    ap.add_argument("--functions", default="forward,rev,fwd")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from fitting import problem as fp
    from fitting import scenes
    from fitting.targets import Target

    dt = 0.002
    scene = scenes.parse(scenes.flume(steps=args.steps, dt=dt))
    shrunk = np.asarray(scene.state.bodies.phi[0]) + 0.01
    target = [Target(args.steps * dt, 0, "sdf", shrunk)]
    inlined = fp.Problem(scene, ["erosion.k", "erosion.tau_c"], target)
    nested = fp.Problem(scene, ["erosion.k", "erosion.tau_c"], target)
    inlined._simulate_from = lambda state, params, schedules: fp._segments(
        state, params, inlined.scene.config, inlined._plan, schedules
    )
    theta = jnp.asarray(nested.theta0())
    make = {
        "forward": jax.jit,
        "rev": lambda f: jax.jit(jax.grad(f)),
        "fwd": lambda f: jax.jit(jax.jacfwd(f)),
    }
    info = machine()
    for name in args.functions.split(","):
        fns = {"inlined": make[name](inlined.loss), "nested_jit": make[name](nested.loss)}
        row = {
            "function": name,
            "steps": args.steps,
            "repeats": args.repeats,
            "load_avg_1min_before": load_avg(),
        }
        for k, f in fns.items():
            t0 = time.perf_counter()
            value = np.asarray(jax.block_until_ready(f(theta)))
            row[f"compile_s_{k}"] = round(time.perf_counter() - t0, 2)
            row[f"value_{k}"] = value.tolist()
        times = {k: [] for k in fns}
        for i in range(args.repeats):
            order = list(fns) if i % 2 == 0 else list(fns)[::-1]
            for k in order:
                t0 = time.perf_counter()
                jax.block_until_ready(fns[k](theta))
                times[k].append(1e3 * (time.perf_counter() - t0))
        for k, ts in times.items():
            row[f"ms_{k}"] = round(statistics.median(ts), 2)
            row[f"ms_{k}_min"] = round(min(ts), 2)
        row["load_avg_1min_after"] = load_avg()
        emit(row, info)
        log(f"  {name}: inlined {row['ms_inlined']} ms, nested jit {row['ms_nested_jit']} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
