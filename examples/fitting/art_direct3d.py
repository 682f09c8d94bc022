#!/usr/bin/env python
"""Art direction in 3D: the critical shear-stress map of a block in a 3D channel flow, fitted to
its silhouettes from two cameras at once.

The 3D flume of ``fitting.scenes.flume3d`` (a 1 m cube of ``--n``^3 fluid cells, inflow 1 m/s
along x, a 0.2 x 0.14 x 0.2 m block of 24 x 20 x 24 body cells on the floor) with the stronger
flow of ``art_direct.py`` (k = 0.06, 40 steps of 0.01 s, softplus 0.5 Pa, the shear sampled
1/32 m off the surface). The targets are the block's silhouettes at 0.4 s from the side (looking
along -z: x and y) and from upstream (looking along -x: y and z), made with a map that is soft
(0.5 Pa) along the top edge on the block's -z side (a step that only the upstream camera sees)
and across the upstream top (a notch that only the side camera sees), and hard (30 Pa) elsewhere. The map
(11,520 values, log transform bounded to 0.01..1000 Pa) starts uniform at 6 Pa and is fitted by
L-BFGS in reverse mode to both silhouettes together and, by default (``--hull 1``), to their
visual hull (``fitting.targets.visual_hull``: the body cells that both cameras see as solid, as a
level-set target). A silhouette's gradient reaches first the cells nearest its camera, so a notch
through the block is carved a layer at a time; the hull compares every cell at once.

    python examples/fitting/art_direct3d.py [--out out/fitting/art_direct3d] [--max-steps 60] [--n 32] [--hull 1]

Prints the IoU of each camera's thresholded silhouette at the start and the end; writes
``overlay_side.png`` and ``overlay_front.png`` (target red, fit green, yellow where they agree,
the start's outline blue) and ``report.json``.
"""

import os

import _common as C

import jax.numpy as jnp
import numpy as np

from fitting import losses, scenes, solve
from fitting.problem import Problem, simulate_at
from fitting.targets import Camera, Target, visual_hull

BOUNDS = (0.01, 1000.0)


def cameras(bodies, pixels: int):
    """Orthographic cameras over the body grid's box: from the side (axis 2) and upstream (axis 0)."""
    pts = np.asarray(bodies.world_points()[0]).reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    side = Camera.orthographic(2, (lo[0], lo[1]), (hi[0], hi[1]), (pixels * 20 // 24, pixels))
    front = Camera.orthographic(0, (lo[1], lo[2]), (hi[1], hi[2]), (pixels, pixels * 20 // 24))
    return {"side": side, "front": front}


def build(n: int = 32, pixels: int = 36, hull: bool = True, log=print):
    """The fit: ``(problem, silhouette targets)``. The scene at ``n``^3 fluid cells, the targets
    simulated with the known map and seen by ``cameras``, the map free (uniform 6 Pa start, 0.01..1000
    Pa) and, with ``hull``, the silhouettes' visual hull a level-set target after them."""
    raw = scenes.flume3d(steps=40, n=n, dt=0.01)
    raw["erosion"] = {"distance_m": 1 / 32, "smooth": 0.5}
    raw["bodies"][0]["erosion"].update(k=0.06, tau_c=6.0)
    scene = scenes.parse(raw)
    bodies = scene.state.bodies
    x = np.asarray(bodies.local_points()[0])
    # soft where each camera alone sees it: a step along the whole top edge on the -z side (seen
    # from upstream) and a notch through the whole width at the upstream top (seen from the side)
    soft = ((x[..., 1] > 0.0) & (x[..., 2] < 0.0)) | ((x[..., 0] < -0.03) & (x[..., 1] > -0.03))
    truth = simulate_at(scene, {"erosion.tau_c_map": np.where(soft, 0.5, 30.0)}, 0.4)
    h = float(np.min(np.asarray(bodies.spacing[0])))
    targets = []
    for name, cam in cameras(bodies, pixels).items():
        mask = np.asarray(losses.silhouette(truth, 0, cam, h)) > 0.5
        targets.append(Target(0.4, 0, "silhouette", mask.astype(float), cam))
        log(f"target {name}: {cam.pixels} pixels, {int(mask.sum())} solid")
    shape = tuple(np.asarray(bodies.phi[0]).shape)
    free = {"erosion.tau_c_map": {"start": np.full(shape, 6.0), "bounds": BOUNDS}}
    fitted = list(targets)
    if hull:
        fitted.append(Target(0.4, 0, "sdf", visual_hull(targets, bodies, 0)))
        log(f"visual hull: {int((fitted[-1].data < 0).sum())} solid body cells")
    return Problem(scene, free, fitted, width=0.5), targets


def main():
    args = C.arguments(
        "art_direct3d",
        __doc__,
        max_steps=(60, "most L-BFGS steps"),
        n=(32, "fluid cells per axis of the 1 m cube"),
        pixels=(36, "pixels across the body grid's 0.375 m"),
        hull=(
            1,
            "1: fit the silhouettes' visual hull as well (a level-set target); 0: the silhouettes alone",
        ),
    )
    clock = C.Clock()
    problem, targets = build(
        args.n, args.pixels, bool(args.hull), log=lambda t: print(f"{t} ({clock():.1f} s)", flush=True)
    )
    h = float(np.min(np.asarray(problem.scene.state.bodies.spacing[0])))
    start = problem.iou(problem.theta0())
    print(f"IoU at the start: side {start[0]:.3f}, front {start[1]:.3f} ({clock():.1f} s)", flush=True)
    result = solve.fit(problem, "lbfgs", mode="bwd", max_steps=args.max_steps, callback=C.progress)
    end = result.iou
    print(f"IoU: side {start[0]:.3f} -> {end[0]:.3f}, front {start[1]:.3f} -> {end[1]:.3f}")
    print(f"iterations {result.iterations}, {result.reason}; solve {result.wall_s:.1f} s")
    world = 0.5 * h
    fit_bodies = problem.jitted_simulate(jnp.asarray(result.theta))[-1]
    start_bodies = problem.jitted_simulate(jnp.asarray(problem.theta0()))[-1]
    for t, name in zip(targets, ("side", "front")):  # the silhouettes, not the hull
        fit = np.asarray(losses.silhouette(fit_bodies, 0, t.camera, world)) > 0.5
        st = np.asarray(losses.silhouette(start_bodies, 0, t.camera, world)) > 0.5
        C.overlay(os.path.join(args.out, f"overlay_{name}.png"), t.data, fit, st)
    tau = np.asarray(result.values["erosion.tau_c_map"])
    C.write_report(
        args.out,
        result,
        None,
        {
            "iou_start": start[:2],
            "iou_end": list(end)[:2],
            "hull": bool(args.hull),
            "tau_c_map_range": [float(tau.min()), float(tau.max())],
            "fluid_cells": args.n,
            "total_wall_s": clock(),
        },
    )
    print(f"fitted tau_c from {tau.min():.3g} to {tau.max():.3g} Pa; total {clock():.1f} s; wrote {args.out}")


if __name__ == "__main__":
    main()
