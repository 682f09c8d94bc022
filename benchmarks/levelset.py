#!/usr/bin/env python
"""Speed benchmark of the solid-body machinery: level-set step, reinitialisation, marching cubes,
mass properties.

Prints one JSON object per case on stdout (``case``, ``shape``, ``ms_per_step``, ``peak_rss_mb`` and
more); progress goes to stderr. Each case runs in its own subprocess (this script re-invoked with
``--case``) so that its peak resident memory (``getrusage``, compilation included) is its own.

The solid is a sphere of radius 0.35 times the smallest extent, bumped by a smooth perturbation
of amplitude 2 cells (so that the grid's symmetries do not help), on a body grid of cell size 1,
float32. Cases, each at 64^3, 128^3 and 160x80x160 (the paper's sand-castle solid grid):

* ``levelset_step``: one full WENO5 TVD-RK3 step of equation (2) with a normal-speed field
  (``jaxerode.levelset.rk3`` of ``motion_rate``), jitted. ``bandwidth_fraction`` is the bytes the step
  must move at least (three stages reading the level set, the stage value and the speed, and writing
  the stage: 11 float32 arrays of the grid's size) over the step's time, divided by this machine's
  copy bandwidth measured in the same run (``numpy.copyto`` of 256 MiB, read plus write bytes).
* ``reinit``: ``jaxerode.levelset.reinitialise`` with 10 pseudo-time steps (the default of
  ``BodySettings``); ``ms_per_step`` is the whole call, ``ms_per_iteration`` one pseudo-time step.
* ``marching_cubes``: ``jaxerode.meshes.marching_cubes`` (scikit-image) to a world-space trimesh.
* ``mass_properties``: ``jaxerode.bodies.mass_properties`` (smoothed variant), jitted.

Usage::

    python benchmarks/levelset.py            # every case
    python benchmarks/levelset.py --quick    # 64^3 and 160x80x160, fewer repeats (under 3 minutes)
    python benchmarks/levelset.py --cases levelset_step --shapes 64x64x64

Targets (2-core CPU): the level-set step at 160x80x160 under 60 ms and at 64^3 under 8 ms; marching
cubes of 160x80x160 under 80 ms. Lines with a target carry ``target_ms`` and ``meets_target``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from common import load_avg, log, timed, timing_fields

CASES = ("levelset_step", "reinit", "marching_cubes", "mass_properties")
SHAPES = ((64, 64, 64), (128, 128, 128), (160, 80, 160))
QUICK_SHAPES = ((64, 64, 64), (160, 80, 160))
TARGETS = {
    ("levelset_step", (160, 80, 160)): 60.0,
    ("levelset_step", (64, 64, 64)): 8.0,
    ("marching_cubes", (160, 80, 160)): 80.0,
}
TAG = "@@levelset-bench "


def copy_bandwidth_gbs() -> float:
    """Read + write bytes per second of a 256 MiB numpy copy (best of 5), GB/s."""
    import numpy as np

    a = np.ones(64 * 1024 * 1024, np.float32)
    b = np.empty_like(a)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t0)
    return 2 * a.nbytes / best / 1e9


def solid(shape):
    import numpy as np

    axes = [np.arange(n) + 0.5 for n in shape]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    c = np.array(shape) / 2.0
    r = np.linalg.norm(x - c, axis=-1)
    bump = 2.0 * np.sin(0.21 * x[..., 0]) * np.cos(0.17 * x[..., 1] + 0.3) * np.sin(0.13 * x[..., 2] + 1.0)
    return (r - 0.35 * min(shape) + bump).astype(np.float32)


def child(case: str, shape: tuple[int, ...], repeats: int) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxerode import bodies, levelset, meshes
    from jaxerode._grid import Grid

    load = load_avg()
    phi_np = solid(shape)
    phi = jnp.asarray(phi_np)
    h = jnp.ones(3, jnp.float32)
    out = {}
    t_start = time.perf_counter()
    if case == "levelset_step":
        speed = -0.2 * (1.0 + 0.5 * jnp.sin(0.1 * jnp.arange(phi.size, dtype=jnp.float32))).reshape(shape)
        dt = jnp.float32(0.5 / (3 * 0.3))  # CFL 0.5 at the largest speed

        @jax.jit
        def f(p):
            return levelset.rk3(lambda q: levelset.motion_rate(q, h, speed, None, "weno5"), p, dt)

        state = {"p": f(phi).block_until_ready()}

        def run():
            state["p"] = f(state["p"]).block_until_ready()

        med, lo, hi = timed(run, repeats)
        bw = copy_bandwidth_gbs()
        moved = 11 * phi.size * 4
        out.update(
            bytes_per_step=moved,
            copy_bandwidth_gbs=round(bw, 2),
            bandwidth_fraction=round(moved / (med / 1e3) / (bw * 1e9), 4),
            finite=bool(jnp.all(jnp.isfinite(state["p"]))),
        )
    elif case == "reinit":
        iterations = 10
        scaled = phi * (0.5 + jnp.linspace(0.0, 1.0, phi.size, dtype=jnp.float32).reshape(shape))
        f = jax.jit(lambda p: levelset.reinitialise(p, h, iterations))

        def run():
            f(scaled).block_until_ready()

        med, lo, hi = timed(run, repeats)
        out.update(iterations=iterations, ms_per_iteration=round(med / iterations, 3))
    elif case == "marching_cubes":
        grid = Grid(shape, 1.0)

        def run():
            run.mesh = meshes.marching_cubes(phi_np, grid)

        med, lo, hi = timed(run, repeats)
        out.update(faces=len(run.mesh.faces), watertight=bool(run.mesh.is_watertight))
    elif case == "mass_properties":
        b, _ = bodies.add_body(bodies.empty(1, shape, jnp.float32), phi_np, 1.0)
        f = jax.jit(bodies.mass_properties)

        def run():
            run.p = jax.block_until_ready(f(b))

        med, lo, hi = timed(run, repeats)
        out.update(volume=float(run.p.volume[0]))
    else:
        raise SystemExit(f"unknown case {case!r}; cases: {', '.join(CASES)}")
    result = {"case": case, "shape": list(shape), **out, **timing_fields(med, lo, hi, repeats, load, t_start)}
    target = TARGETS.get((case, tuple(shape)))
    if target is not None:
        result.update(target_ms=target, meets_target=med < target)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="64^3 and 160x80x160, fewer repeats")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--shapes", default=None, help="e.g. 64x64x64,160x80x160")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--case", help=argparse.SUPPRESS)
    ap.add_argument("--shape", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    repeats = args.repeats or (5 if args.quick else 20)
    if args.case:
        shape = tuple(int(n) for n in args.shape.split("x"))
        print(TAG + json.dumps(child(args.case, shape, repeats)), flush=True)
        return 0
    shapes = (
        [tuple(int(n) for n in s.split("x")) for s in args.shapes.split(",")]
        if args.shapes
        else list(QUICK_SHAPES if args.quick else SHAPES)
    )
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    for c in cases:
        if c not in CASES:
            ap.error(f"unknown case {c!r}; cases: {', '.join(CASES)}")
    failed = 0
    for case in cases:
        for shape in shapes:
            name = "x".join(map(str, shape))
            log(f"[levelset bench] {case} {name} ...")
            cmd = [sys.executable, __file__, "--case", case, "--shape", name, "--repeats", str(repeats)]
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(TAG)]
            if proc.returncode or not lines:
                failed += 1
                log(proc.stderr[-2000:])
                print(
                    json.dumps({"case": case, "shape": list(shape), "error": proc.stderr[-300:]}), flush=True
                )
                continue
            print(lines[-1][len(TAG) :], flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
