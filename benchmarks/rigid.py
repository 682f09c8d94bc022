#!/usr/bin/env python
"""Speed benchmark of the rigid bodies (jaxerode.rigid and the outer loop's splitting).

Prints one JSON object per case on stdout; progress goes to stderr. Each case runs in its own
subprocess (this script re-invoked with ``--case``) so that its peak resident memory
(``getrusage``, compilation included) is its own. float32 throughout.

Cases:

* ``step``: one rigid stage (``jaxerode.rigid.advance``: mass properties, surface samples, 8
  substeps of contacts, friction and integration) of 1, 8 and 64 dynamic balls (key ``bodies``)
  on body grids of ``--body-cells`` (64^3) cells, packed in a box so that each touches the floor
  and its neighbours: ``ms_per_step``, ``peak_rss_mb``.
* ``rigid_share``: a coupled step (``jaxerode.step``) of 8 dynamic balls (32^3 body cells) in a
  64 x 32 x 64 fluid, and its rigid stage alone (``jaxerode.rigid.advance`` on the same bodies):
  ``rigid_share = stage / step``. Target under 0.10 (the paper's solids took 5-10% of its run).
  ``ms_per_step_kinematic`` is the same step with the balls kinematic and at rest, which also
  spares the pressure solve the flow that moving bodies make.
* ``split``: the host's split (``jaxerode._topology.split_bodies``: labels, the pieces' level sets,
  their masses) of a dumbbell cut through on a 160 x 80 x 160 body grid (the paper's sand-castle
  size) into two pieces: ``wall_s``. Target under 0.5 s.

Usage::

    python benchmarks/rigid.py                 # every case
    python benchmarks/rigid.py --quick         # fewer repeats, 32^3 bodies for step (under 5 minutes)
    python benchmarks/rigid.py --cases split
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time

from common import load_avg, log, timed, timing_fields

CASES = ("step", "rigid_share", "split")
TAG = "@@rigid-bench "
TARGETS = {"rigid_share": ("rigid_share", 0.10), "split": ("split_s", 0.5)}


def ball(cells: int, radius_cells: float):
    import numpy as np

    x = np.arange(cells) + 0.5 - cells / 2
    p = np.stack(np.meshgrid(x, x, x, indexing="ij"))
    return (np.sqrt(np.sum(p * p, axis=0)) - radius_cells).astype(np.float32)


def pile(count: int, cells: int, h: float, kind: str = "dynamic"):
    """``count`` balls of ``cells^3`` cells (radius 0.4 of the grid) on a square floor, touching."""
    import numpy as np

    import jaxerode as je
    from jaxerode import bodies as B

    side = math.ceil(math.sqrt(count))
    r = 0.4 * cells * h
    phi = ball(cells, 0.4 * cells) * h
    stack = B.empty(count, (cells,) * 3, np.float32)
    for k in range(count):
        i, j = divmod(k, side)
        centre = (r + 2 * r * i + 1e-3, r - 2e-4, r + 2 * r * j + 1e-3)
        stack, _ = B.add_body(
            stack,
            phi,
            h,
            origin=(-cells * h / 2,) * 3,
            frame=je.Frame.make(3, centre, dtype=np.float32),
            density=2000.0,
            kind=kind,
        )
    return stack, 2 * r * side + 2e-3


def child(case: str, repeats: int, args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", False)
    import jaxerode as je
    from jaxerode import rigid as R

    load = load_avg()
    t_start = time.perf_counter()
    out = {"case": case}
    if case == "step":
        n, cells = args.bodies, args.body_cells
        h = 0.1 / cells
        stack, width = pile(n, cells, h)
        grid = je.Grid((32, 32, 32), width / 32)
        cfg = R.RigidConfig(substeps=8, contact_points=256)
        params = R.make_params(jnp.float32, timeconst=0.01)
        f = jax.jit(
            lambda b: R.advance(
                b, params, cfg, jnp.float32(1e-3), jnp.array([0, -9.81, 0], jnp.float32), grid
            )
        )
        state = {"b": stack}

        def run():
            state["b"] = jax.block_until_ready(f(state["b"]))

        med, lo, hi = timed(run, repeats)
        out.update(bodies=n, body_cells=[cells] * 3, contact_points=256, substeps=8)
    elif case == "rigid_share":
        cells, n = 32, 8
        h = 0.1 / cells
        times = {}
        for kind in ("dynamic", "kinematic"):
            stack, width = pile(n, cells, h, kind)
            grid = je.Grid((64, 32, 64), max(width, 0.4) / 64)
            config = je.Config(
                grid,
                bodies=je.BodySettings(capacity=n, shape=(cells,) * 3),
                rigid=R.RigidConfig() if kind == "dynamic" else None,
            )
            params = je.make_params(config, gravity=jnp.array([0.0, -9.81, 0.0], jnp.float32))
            state = je.make_state(config, dt=1e-3, bodies=stack)
            step = je.make_step(config)
            box = {"s": state}

            def run(box=box, step=step, params=params):
                box["s"] = jax.block_until_ready(step(box["s"], params))

            times[kind] = timed(run, repeats)
            if kind == "dynamic":
                stage = jax.jit(
                    lambda b, params=params, config=config, grid=grid: R.advance(
                        b, params.rigid, config.rigid, jnp.float32(1e-3), params.gravity, grid
                    )
                )
                bodies = {"b": stack}

                def run_stage(bodies=bodies, stage=stage):
                    bodies["b"] = jax.block_until_ready(stage(bodies["b"]))

                times["stage"] = timed(run_stage, repeats)
        med, lo, hi = times["dynamic"]
        out.update(
            bodies=n,
            body_cells=[cells] * 3,
            fluid=[64, 32, 64],
            ms_rigid_stage=round(times["stage"][0], 3),
            ms_per_step_kinematic=round(times["kinematic"][0], 3),
            rigid_share=round(times["stage"][0] / med, 4),
        )
    elif case == "split":
        from jaxerode import _topology
        from jaxerode.scene import parse_scene

        shape = (160, 80, 160)
        h = 1.0 / 160
        x = [(np.arange(c) + 0.5) * h - c * h / 2 for c in shape]
        p = np.stack(np.meshgrid(*x, indexing="ij"))
        a = np.sqrt((p[0] + 0.25) ** 2 + p[1] ** 2 + p[2] ** 2) - 0.2
        b = np.sqrt((p[0] - 0.25) ** 2 + p[1] ** 2 + p[2] ** 2) - 0.2
        phi = np.minimum(a, b).astype(np.float32)  # two balls, just apart: the cut bar
        raw = {
            "grid": {"shape": [16, 8, 16], "size": [1.0, 0.5, 1.0]},
            "time": {"frames": 1, "frame_dt": 0.01},
            "bodies": [
                {
                    "name": "dumbbell",
                    "cells": list(shape),
                    "spacing": h,
                    "position": [0.5, 0.25, 0.5],
                    "kind": "dynamic",
                    "shape": {"type": "sphere", "radius": 0.2},
                }
            ],
            "split": {},
        }
        scene = parse_scene(raw, "split.toml")
        bodies = scene.state.bodies
        state = scene.state
        cut = type(bodies)(**{**vars(bodies), "phi": bodies.phi.at[0].set(phi)})
        state = type(state)(**{**vars(state), "bodies": cut})

        def run():
            run.result = _topology.split_bodies(scene, state, 1)

        med, lo, hi = timed(run, repeats)
        out.update(body_cells=list(shape), pieces=len(run.result[2][0].pieces), split_s=round(med / 1e3, 3))
    else:
        raise SystemExit(f"unknown case {case!r}; cases: {', '.join(CASES)}")
    result = {**out, **timing_fields(med, lo, hi, repeats, load, t_start)}
    if case in TARGETS:
        key, target = TARGETS[case]
        result.update(target=target, meets_target=result[key] < target)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, 32^3 bodies in the step case")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--counts", default="1,8,64", help="bodies of the step case")
    ap.add_argument("--body-cells", type=int, default=None, help="cells per axis of the step case's bodies")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--case", help=argparse.SUPPRESS)
    ap.add_argument("--bodies", type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 10)
    cells = args.body_cells or (32 if args.quick else 64)
    if args.case:
        args.body_cells = cells
        print(TAG + json.dumps(child(args.case, repeats, args)), flush=True)
        return 0
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    for c in cases:
        if c not in CASES:
            ap.error(f"unknown case {c!r}; cases: {', '.join(CASES)}")
    failed = 0
    for case in cases:
        counts = [int(n) for n in args.counts.split(",")] if case == "step" else [0]
        for n in counts:
            log(f"[rigid bench] {case}{f' {n} bodies' if n else ''} ...")
            cmd = [
                sys.executable,
                __file__,
                "--case",
                case,
                "--repeats",
                str(repeats),
                "--body-cells",
                str(cells),
            ]
            cmd += ["--bodies", str(n)] if n else []
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(TAG)]
            if proc.returncode or not lines:
                failed += 1
                log(proc.stderr[-2000:])
                print(json.dumps({"case": case, "bodies": n, "error": proc.stderr[-300:]}), flush=True)
                continue
            print(lines[-1][len(TAG) :], flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
