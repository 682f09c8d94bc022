#!/usr/bin/env python
"""How much an eroded shape changes with the grid: the 2D flume of ``fitting.scenes.flume``
(inflow 1 m/s over a block, k = 0.02, tau_c = 1.5 Pa, 0.2 s) at 1x, 2x and 4x its resolution
(fluid 32x16 to 128x64 cells, body spacing 1/64 to 1/256 m, time step 0.01 s / scale), with the
erosion's sampling distance ``l`` in fluid cells (the paper's one cell: ``distance = 1``) and in
metres (``distance_m = 1/32``, one cell of the 1x grid).

Prints one JSON object per (distance setting, scale) on stdout: ``eroded_m2`` (the area the block
lost), ``shape_diff`` (the area of the symmetric difference between this shape and the 4x shape
of the same setting, over the 4x eroded area: 0 is the same shape) and ``wall_s``. Progress goes to
stderr. About five minutes on a 2-core CPU.

    python benchmarks/resolution.py [--scales 1,2,4] [--steps 20]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np
import scipy.ndimage

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from common import emit, log, machine  # noqa: E402

from fitting import scenes  # noqa: E402
from fitting.problem import simulate_at  # noqa: E402

K, TAU_C, DT = 0.02, 1.5, 0.01


def scene_at(scale: int, steps: int, metres: bool):
    """The flume at ``scale`` times its resolution (the same box, the same physical time)."""
    raw = scenes.flume(steps=steps * scale, k=K, tau_c=TAU_C, dt=DT / scale, scale=scale)
    raw["erosion"] = {"distance_m": 1 / 32} if metres else {"distance": 1.0}
    return scenes.parse(raw)


def solid_on(points, phi, lo, h):
    """Whether world ``points`` lie inside the level set ``phi`` (cell centres from ``lo``, spacing
    ``h``): linear interpolation, outside the grid counts as fluid."""
    idx = [(points[..., a] - lo[a]) / h - 0.5 for a in range(2)]
    return scipy.ndimage.map_coordinates(phi, idx, order=1, mode="constant", cval=1.0) < 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--scales", default="1,2,4")
    ap.add_argument("--steps", type=int, default=20, help="steps of 0.01 s at scale 1")
    args = ap.parse_args(argv)
    scales = [int(s) for s in args.scales.split(",")]
    info = machine()
    # a common fine sampling of the body's box: 8 points per 1x body cell per axis
    lo = np.array([0.4 - 12 / 64, 0.1 - 10 / 64])
    fine = 1 / 512
    axes = [lo[a] + (np.arange(n) + 0.5) * fine for a, n in enumerate((24 * 8, 20 * 8))]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    for metres in (False, True):
        shapes, rows = {}, []
        for s in scales:
            scene = scene_at(s, args.steps, metres)
            t0 = time.perf_counter()
            log(f"distance in {'metres' if metres else 'cells'}: scale {s} ...")
            start = scene.state.bodies
            end = simulate_at(scene, {"erosion.k": K}, args.steps * DT)
            wall = time.perf_counter() - t0
            h = float(start.spacing[0, 0])
            corner = np.asarray(start.world_points()[0, 0, 0]) - 0.5 * h
            before = solid_on(points, np.asarray(start.phi[0]), corner, h)
            after = solid_on(points, np.asarray(end.phi[0]), corner, h)
            shapes[s] = after
            eroded = float((before & ~after).sum() * fine**2)
            rows.append({"scale": s, "eroded_m2": eroded, "wall_s": round(wall, 1)})
        ref = shapes[max(scales)]
        ref_eroded = next(r["eroded_m2"] for r in rows if r["scale"] == max(scales))
        for r in rows:
            diff = float((shapes[r["scale"]] ^ ref).sum() * fine**2)
            row = {
                "case": "resolution",
                "distance": "metres" if metres else "cells",
                "scale": r["scale"],
                "fluid_shape": [32 * r["scale"], 16 * r["scale"]],
                "eroded_m2": round(r["eroded_m2"], 7),
                "shape_diff": round(diff / ref_eroded, 4),
                "wall_s": r["wall_s"],
            }
            emit(row, info)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
