#!/usr/bin/env python
"""Fit the settling particle radius from the bed that suspended sand deposits in still water.

The 2D tank of ``fitting.scenes.tank``: sand suspended above a ground bed settles (Stokes velocity
with hindered settling) and deposits, so the bed grows. The target is the bed's signed distance after
30 steps of 0.05 s (t = 1.5 s) simulated at the true radius 0.1 mm; Levenberg-Marquardt starts from
half of it (through the alias ``settling.radius``).

    python examples/fitting/fit_settling.py [--out out/fitting/fit_settling]

Writes ``overlay.png`` (target bed red, fitted bed green, start bed outline blue), ``loss.png`` and
``report.json``.
"""

import os

import _common as C

import numpy as np

from fitting import scenes, solve
from fitting.problem import Problem

TRUTH = {"sediment.radius": 1.0e-4}  # the fit reports the canonical name of the alias


def main():
    args = C.arguments("fit_settling", __doc__, max_steps=(30, "most Levenberg-Marquardt steps"))
    clock = C.Clock()
    scene = scenes.parse(scenes.tank(steps=30))
    target = C.synthetic_sdf(scene, TRUTH, 1.5)
    phi0 = np.asarray(scene.state.bodies.phi[0])
    h = float(np.min(np.asarray(scene.state.bodies.spacing[0])))
    print(f"target made ({clock():.1f} s): the bed grew by up to {np.max(phi0 - target.data) / h:.2f} cells")
    start = {"settling.radius": 0.5 * TRUTH["sediment.radius"]}
    problem = Problem(scene, start, [target])
    result = solve.fit(problem, "levenberg_marquardt", max_steps=args.max_steps, callback=C.progress)
    worst = C.print_recovery(result, TRUTH)
    fit_phi = np.asarray(problem.jitted_simulate(result.theta)[-1].phi[0])
    C.body_overlay(os.path.join(args.out, "overlay.png"), target.data, fit_phi, phi0)
    C.loss_curve(os.path.join(args.out, "loss.png"), result.history)
    total = clock()
    C.write_report(args.out, result, TRUTH, {"max_rel_err": worst, "total_wall_s": total})
    print(
        f"largest relative error {worst:.2e}; total wall time {total:.1f} s (compile included); wrote {args.out}"
    )


if __name__ == "__main__":
    main()
