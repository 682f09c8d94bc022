#!/usr/bin/env python
"""Art direction: find where a block must be soft so that the channel flow erodes it into a drawn
silhouette.

The 2D flume of ``fitting.scenes.flume`` with a stronger, longer flow (k = 0.06, 40 steps of
0.01 s), seen by a 2D orthographic camera over the body grid's box. The target is the PNG
``target_silhouette.png`` (drawn by ``make_target.py``: the block with a round bite out of its
upstream top corner). The free parameter is the critical shear-stress map ``erosion.tau_c_map`` (one
value per body cell, log transform bounded to 0.01..1000 Pa, ``--bounds``), started uniform at a stress that the flow barely exceeds, and
fitted with L-BFGS in reverse mode on the silhouette residual. The threshold ``max(tau - tau_c, 0)``
is replaced by a softplus of width ``--smooth`` (the scene's ``erosion.smooth``) so that cells the
flow does not yet erode still have a gradient. The silhouette's soft edge is ``--width`` body cells
(default 0.5: with pixels of 0.64 cells a 1-cell ramp alone caps the soft IoU of a perfect shape
near 0.9); the IoU of the thresholded masks is printed too.

    python examples/fitting/art_direct.py [--out out/fitting/art_direct] [--max-steps 60]
        [--target tests/data/art_groove.png] [--scale 2]

``--target`` takes another drawn target (``tests/data/art_bite_downstream.png`` and
``art_groove.png``, also drawn by ``make_target.py``); ``--scale 2`` runs both grids twice as fine
(80 steps of 5 ms, the shear still sampled 1/32 m off the surface).

Writes ``overlay.png`` (target red, fitted silhouette green, yellow where they agree, the start
silhouette's outline blue), ``tau_c_map.png`` (the fitted map, log scale, dark = soft),
``loss.png`` and ``report.json`` (soft IoU at the start and the end).
"""

import os

import _common as C

import jax.numpy as jnp
import numpy as np
import skimage.io

import make_target
from fitting import losses, scenes, solve
from fitting.problem import Problem, Regulariser
from fitting.targets import Camera, Target

HERE = os.path.dirname(os.path.abspath(__file__))


def camera() -> Camera:
    """The orthographic 2D camera over the flume body's box of cell centres."""
    return Camera.orthographic(None, make_target.LO, make_target.HI, make_target.PIXELS)


def free_map(start, bounds: str):
    """The free map's spec: its start, and a range ``"LO:HI"`` (Pa) when one is given."""
    if not bounds:
        return start
    lo, hi = (float(v) for v in bounds.split(":"))
    return {"start": start, "bounds": (lo, hi)}


def main():
    args = C.arguments(
        "art_direct",
        __doc__,
        max_steps=(60, "most L-BFGS steps"),
        start=(6.0, "uniform start value of the tau_c map (Pa)"),
        smooth=(0.5, "softplus width of the erosion threshold (Pa); 0 = exact kink"),
        smoothness=(0.0, "weight of the map's smoothness regulariser"),
        width=(0.5, "half-width of the silhouette's soft edge, in body cells (loss and soft IoU)"),
        target=(os.path.join(HERE, "target_silhouette.png"), "the target PNG (dark = solid)"),
        scale=(1, "both grids' resolution times this (the same box, time step and l in metres)"),
        bounds=("0.01:1000", "the map's range LO:HI (Pa) of its log transform; empty: unbounded log"),
    )
    clock = C.Clock()
    raw = scenes.flume(
        steps=40 * args.scale, k=0.06, tau_c=args.start, dt=0.01 / args.scale, scale=args.scale
    )
    scene = scenes.parse(raw, **{"erosion.smooth": args.smooth})
    bodies = scene.state.bodies
    if args.scale == 1:  # the camera spans the 1x body grid's box of cell centres
        lo = np.asarray(bodies.world_points()[0]).reshape(-1, 2).min(0)
        hi = np.asarray(bodies.world_points()[0]).reshape(-1, 2).max(0)
        assert np.allclose(lo, make_target.LO) and np.allclose(hi, make_target.HI), (lo, hi)
    cam = camera()
    target = Target.from_file(args.target, 0.4, bodies, 0, cam)
    shape = tuple(np.asarray(bodies.phi[0]).shape)
    regs = [Regulariser("erosion.tau_c_map", smoothness=args.smoothness)] if args.smoothness else []
    problem = Problem(
        scene,
        {"erosion.tau_c_map": free_map(np.full(shape, args.start), args.bounds)},
        [target],
        regularisers=regs,
        width=args.width,
    )
    h = args.width * float(np.min(np.asarray(bodies.spacing[0])))
    start_iou = problem.iou(problem.theta0(), soft=True)[0]
    print(
        f"target {args.target}: {int(target.data.sum())} solid pixels; soft IoU at the start {start_iou:.3f} ({clock():.1f} s)"
    )
    result = solve.fit(problem, "lbfgs", mode="bwd", max_steps=args.max_steps, callback=C.progress)
    end_iou = result.soft_iou[0]
    print(f"soft IoU: start {start_iou:.3f} -> fit {end_iou:.3f} (wanted <= 0.8 -> >= 0.95)")
    print(f"iterations {result.iterations}, {result.reason}; solve {result.wall_s:.1f} s")

    def mask(theta):
        b = problem.jitted_simulate(jnp.asarray(theta))[-1]
        return np.asarray(losses.silhouette(b, 0, cam, h))

    start_mask = mask(problem.theta0())
    fit_mask = mask(result.theta)

    def hard_iou(m):
        a, b = m > 0.5, target.data > 0.5
        return float(np.sum(a & b) / np.sum(a | b))

    hard = hard_iou(start_mask), hard_iou(fit_mask)
    print(f"IoU of the thresholded silhouettes (mask > 0.5): start {hard[0]:.3f} -> fit {hard[1]:.3f}")
    C.overlay(os.path.join(args.out, "overlay.png"), target.data, fit_mask > 0.5, start_mask > 0.5)
    C.overlay(os.path.join(args.out, "overlay_soft.png"), target.data, fit_mask, start_mask > 0.5)
    tau = np.asarray(result.values["erosion.tau_c_map"])
    lt = np.log10(tau)
    grey = (lt - lt.min()) / max(lt.max() - lt.min(), 1e-12)
    skimage.io.imsave(
        os.path.join(args.out, "tau_c_map.png"),
        (255 * np.kron(grey.T[::-1], np.ones((8, 8)))).astype(np.uint8),
        check_contrast=False,
    )
    C.loss_curve(os.path.join(args.out, "loss.png"), result.history)
    total = clock()
    C.write_report(
        args.out,
        result,
        None,
        {
            "iou_start": start_iou,
            "iou_end": end_iou,
            "hard_iou_start": hard[0],
            "hard_iou_end": hard[1],
            "width_cells": args.width,
            "tau_c_map_range": [float(tau.min()), float(tau.max())],
            "start_tau_c": args.start,
            "smooth": args.smooth,
            "total_wall_s": total,
        },
    )
    print(
        f"fitted tau_c from {tau.min():.3g} to {tau.max():.3g} Pa; total wall time {total:.1f} s; wrote {args.out}"
    )


if __name__ == "__main__":
    main()
