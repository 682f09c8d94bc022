#!/usr/bin/env python
"""Fit the erosion constants k and tau_c of a block in a channel flow to a reference eroded shape.

The reference is made on the spot: the 2D flume of ``fitting.scenes.flume`` (20 steps of 0.01 s)
simulated at the true k = 0.02, tau_c = 1.5, its signed distance at t = 0.2 s the target. The fit
starts from twice k and half tau_c and runs Levenberg-Marquardt (forward-mode Jacobian) on the
narrow-band SDF residual.

    python examples/fitting/fit_erosion.py [--out out/fitting/fit_erosion]

Writes ``overlay.png`` (target red, fit green, yellow where they agree; the start shape's outline
blue), ``loss.png`` (log10 loss per iteration) and ``report.json``.
"""

import os

import _common as C

import numpy as np

from fitting import scenes, solve
from fitting.problem import Problem

TRUTH = {"erosion.k": 0.02, "erosion.tau_c": 1.5}


def main():
    args = C.arguments("fit_erosion", __doc__, max_steps=(30, "most Levenberg-Marquardt steps"))
    clock = C.Clock()
    scene = scenes.parse(scenes.flume(steps=20))
    target = C.synthetic_sdf(scene, TRUTH, 0.2)
    start = {k: v * f for (k, v), f in zip(TRUTH.items(), (2.0, 0.5))}
    problem = Problem(scene, start, [target])
    print(f"target made ({clock():.1f} s); fitting from {start}")
    result = solve.fit(problem, "levenberg_marquardt", max_steps=args.max_steps, callback=C.progress)
    worst = C.print_recovery(result, TRUTH)
    fit_phi = np.asarray(problem.jitted_simulate(result.theta)[-1].phi[0])
    phi0 = np.asarray(scene.state.bodies.phi[0])
    C.body_overlay(os.path.join(args.out, "overlay.png"), target.data, fit_phi, phi0)
    C.loss_curve(os.path.join(args.out, "loss.png"), result.history)
    total = clock()
    C.write_report(args.out, result, TRUTH, {"max_rel_err": worst, "total_wall_s": total})
    print(
        f"largest relative error {worst:.2e}; total wall time {total:.1f} s (compile included); wrote {args.out}"
    )


if __name__ == "__main__":
    main()
