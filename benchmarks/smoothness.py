#!/usr/bin/env python
"""How smooth a long erosion fit's loss is: the 2D flume of ``fitting.scenes.flume`` over 600
steps of 2 ms (k = 0.02, tau_c = 1.5 Pa), the sum-of-squares SDF loss against the shape made at
tau_c = 1.6 Pa, as a function of tau_c near 1.5 Pa (k fixed).

For each variant of the law it prints one JSON object on stdout (progress on stderr):

* ``grad``: d(loss)/d(tau_c) by reverse-mode autodiff at 1.5 Pa;
* ``fd``: central differences ``(L(t + e) - L(t - e)) / 2e`` at relative steps ``e / t`` of
  1e-2 to 1e-6, and ``fd_rel_err`` each one's relative distance from ``grad``;
* ``slopes``: the slopes between neighbours of a sweep of ``--points`` values spaced 1e-4
  relative around 1.5 Pa, with their minimum, maximum and ``slope_spread`` (max - min over
  |grad|): a smooth loss has every slope near ``grad``.

Variants: ``exact`` (the paper's ``max(tau - tau_c, 0)``, the scene's default) and ``smooth_*``
(``erosion.smooth``, a softplus of that width in Pa). float64. About ten minutes on a 2-core CPU.

    python benchmarks/smoothness.py [--smooth 0.05,0.2] [--points 11] [--steps 600]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from common import emit, log, machine  # noqa: E402

from fitting import scenes  # noqa: E402
from fitting.problem import Problem, simulate_at  # noqa: E402
from fitting.targets import Target  # noqa: E402

TAU_C, TRUTH, DT = 1.5, 1.6, 0.002


def variant(smooth: float, steps: int, edits: dict) -> dict:
    raw = scenes.flume(steps=steps, dt=DT)
    scene = scenes.parse(raw, **({"erosion.smooth": smooth} if smooth else {}), **edits)
    t_end = steps * DT
    target = Target(t_end, 0, "sdf", np.asarray(simulate_at(scene, {"erosion.tau_c": TRUTH}, t_end).phi[0]))
    free = {"erosion.tau_c": {"start": TAU_C, "transform": "linear"}}
    problem = Problem(scene, free, [target])
    # theta is linear in tau_c: theta = a + b tau_c
    a = float(problem.parameters.theta({"erosion.tau_c": 0.0})[0])
    b = float(problem.parameters.theta({"erosion.tau_c": 1.0})[0]) - a
    loss_theta = lambda th: problem.loss(jnp.reshape(th, (1,)))  # noqa: E731
    jloss = jax.jit(loss_theta)
    loss = lambda t: jloss(a + b * t)  # noqa: E731
    grad = b * float(jax.jit(jax.grad(loss_theta))(a + b * TAU_C))
    fd, err = {}, {}
    for rel in (1e-2, 1e-3, 1e-4, 1e-5, 1e-6):
        e = rel * TAU_C
        fd[f"{rel:g}"] = (float(loss(TAU_C + e)) - float(loss(TAU_C - e))) / (2 * e)
        err[f"{rel:g}"] = round(abs(fd[f"{rel:g}"] - grad) / abs(grad), 5)
    return {"grad": grad, "fd": fd, "fd_rel_err": err, "loss": loss}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--smooth", default="0.05,0.2", help="softplus widths (Pa) besides the exact law")
    ap.add_argument("--points", type=int, default=11, help="sweep points 1e-4 relative apart")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument(
        "--edits",
        default="{}",
        help="scene edits for every variant, JSON of dotted paths: '{\"fluid.pressure.rtol\": 1e-10}'",
    )
    args = ap.parse_args(argv)
    edits = json.loads(args.edits)
    info = machine()
    for smooth in [0.0] + [float(s) for s in args.smooth.split(",") if s]:
        name = "exact" if smooth == 0 else f"smooth_{smooth:g}"
        log(f"{name}: compiling, gradient and central differences ...")
        t0 = time.perf_counter()
        v = variant(smooth, args.steps, edits)
        half = args.points // 2
        ts = TAU_C * (1 + 1e-4 * np.arange(-half, half + 1))
        values = np.array([float(v["loss"](t)) for t in ts])
        slopes = np.diff(values) / np.diff(ts)
        emit(
            {
                "case": "smoothness",
                "variant": name,
                "smooth_pa": smooth,
                "edits": edits,
                "steps": args.steps,
                "grad": v["grad"],
                "fd": v["fd"],
                "fd_rel_err": v["fd_rel_err"],
                "slopes": [round(float(s), 6) for s in slopes],
                "slope_min": float(slopes.min()),
                "slope_max": float(slopes.max()),
                "slope_spread": round(float(np.ptp(slopes) / abs(v["grad"])), 5),
                "wall_s": round(time.perf_counter() - t0, 1),
            },
            info,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
