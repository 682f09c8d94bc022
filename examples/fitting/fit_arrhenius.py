#!/usr/bin/env python
"""Fit the Arrhenius constants A and B of an acid reaction from corroded shapes at two temperatures.

One bath cannot separate A from B (only the rate ``A exp(-B / T)`` at its temperature is seen), two
can: the 2D acid bath of ``fitting.scenes.bath`` at 300 K and at 360 K, each simulated for 20 steps
of 0.02 s at the true A = 60, B = 2000 K; the slab's signed distance at t = 0.4 s is each target. A
``Joint`` problem shares A and B between the two experiments; Levenberg-Marquardt starts from twice
A and half B.

    python examples/fitting/fit_arrhenius.py [--out out/fitting/fit_arrhenius]

Writes ``overlay_300K.png`` and ``overlay_360K.png`` (target red, fit green, start outline blue),
``loss.png`` and ``report.json``.
"""

import os

import _common as C

import numpy as np

from fitting import scenes, solve
from fitting.problem import Joint, Problem

TRUTH = {"acid.A": 60.0, "acid.B": 2000.0}
TEMPERATURES = (300.0, 360.0)


def main():
    args = C.arguments("fit_arrhenius", __doc__, max_steps=(30, "most Levenberg-Marquardt steps"))
    clock = C.Clock()
    start = {"acid.A": 2 * TRUTH["acid.A"], "acid.B": 0.5 * TRUTH["acid.B"]}
    problems, targets = [], []
    for temperature in TEMPERATURES:
        scene = scenes.parse(scenes.bath(temperature))
        target = C.synthetic_sdf(scene, TRUTH, 0.4)
        targets.append(target)
        problems.append(Problem(scene, start, [target]))
    joint = Joint(problems)
    print(f"targets made ({clock():.1f} s); fitting from {start}")
    result = solve.fit(joint, "levenberg_marquardt", max_steps=args.max_steps, callback=C.progress)
    worst = C.print_recovery(result, TRUTH)
    fitted = joint.jitted_simulate(result.theta)  # the rollout the fit compiled, both baths
    for temperature, p, target, bodies in zip(TEMPERATURES, problems, targets, fitted):
        fit_phi = np.asarray(bodies[-1].phi[0])
        phi0 = np.asarray(p.scene.state.bodies.phi[0])
        depth = np.sum(phi0 < 0) - np.sum(np.asarray(target.data) < 0)
        print(f"  {temperature:.0f} K: the target lost {depth} of {np.sum(phi0 < 0)} body cells")
        C.body_overlay(os.path.join(args.out, f"overlay_{temperature:.0f}K.png"), target.data, fit_phi, phi0)
    C.loss_curve(os.path.join(args.out, "loss.png"), result.history)
    total = clock()
    C.write_report(
        args.out,
        result,
        TRUTH,
        {"temperatures_K": list(TEMPERATURES), "max_rel_err": worst, "total_wall_s": total},
    )
    print(
        f"largest relative error {worst:.2e}; total wall time {total:.1f} s (compile included); wrote {args.out}"
    )


if __name__ == "__main__":
    main()
