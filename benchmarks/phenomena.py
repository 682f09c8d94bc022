#!/usr/bin/env python
"""Speed benchmark of the coupled steps of paper section 5: erosion, sedimentation, strong acid.

Prints one JSON object per case on stdout (``case``, ``shape``, ``body_shape``, ``ms_per_step``,
``fluid_ms_per_step``, ``solid_share``, ``peak_rss_mb``, ...); progress goes to stderr. Each case
runs in its own subprocess (this script re-invoked with ``--case``).

``ms_per_step`` is the median time of a coupled step (jitted chunks of ``--chunk`` steps, a
``lax.scan``), ``fluid_ms_per_step`` the same set-up with the bodies' surfaces frozen and no laws
(the bodies stay as obstacles), and ``solid_share = 1 - fluid / coupled``: the share of the step
spent on the solid level sets and the laws (the paper: 5 to 10% of its run time). float32.

Cases: the example scenes of ``examples/`` at their shipped sizes (``scene_*``; time step as
the outer loop picks it for the first frame), and four self-contained set-ups:

* ``erosion_2d``: a channel flow (inflow, open outflow) over a block resting on the floor; erosion
  with the tangential shear, sediment suspended and carried. Fluid 128x64, body 128x32.
* ``settling_2d``: sediment in a tank settling onto a ground body. Fluid 64x64, body 64x32.
* ``acid_2d``: a bumpy metal surface in acid with heat release and thermal feedback (Figure 6's
  pitting). Fluid 64x64, body 64x48.
* ``acid_3d``: a tablet (box) in acid, 3D. Fluid 32^3, body 32^3.

Usage::

    python benchmarks/phenomena.py            # every case
    python benchmarks/phenomena.py --quick    # the example scenes, fewer steps (about three minutes)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from common import load_avg, log, machine, peak_rss_mb

CASES = ("erosion_2d", "settling_2d", "acid_2d", "acid_3d")
# the example scenes of issue 4 at their shipped (small) sizes
SCENES = {
    "scene_flume": "examples/flume/scene.toml",
    "scene_flume3d": "examples/flume/scene3d.toml",
    "scene_settling_tank": "examples/settling_tank/scene.toml",
    "scene_pitting": "examples/pitting/scene.toml",
    "scene_tablet": "examples/tablet/scene.toml",
    "scene_pillars": "examples/pillars/scene.toml",
}
TAG = "@@phenomena-bench "


def build_scene(case: str, frozen: bool):
    """(config, state, params) of an example scene; ``frozen`` drops its laws and surface motion
    (the bodies stay as obstacles; Params keeps the laws' constants, which nothing then reads)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    import jaxerode as je

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    scene = je.load_scene(os.path.join(root, SCENES[case]))
    cfg, state, params = scene.config, scene.state, scene.params
    if frozen:
        bodies = dataclasses.replace(cfg.bodies, move_surfaces=False)
        cfg = dataclasses.replace(cfg, bodies=bodies, erosion=None, sediment=None, acid=None, bubbles=None)
        state = je.State(**{**vars(state), "bubbles": None})
    if scene.dt is not None:
        dt = scene.dt
    else:
        # the outer loop's choice for the first frame: the CFL bound at the scene's speeds
        speed = je.timestep.speed_bound(scene.config, scene.state, scene.params)
        dt = scene.frame_dt / je.timestep.substeps(scene, speed)
    state = je.State(**{**vars(state), "dt": jnp.asarray(dt, state.pressure.dtype)})
    return cfg, state, jax.tree.map(lambda a: a, params)


def build(case: str, frozen: bool):
    """(config, state, params) of a case; ``frozen`` drops the laws and surface motion."""
    if case in SCENES:
        return build_scene(case, frozen)
    import jax.numpy as jnp
    import numpy as np

    import jaxerode as je
    from jaxerode import bodies as B
    from jaxerode._phenomena import acid as A
    from jaxerode._phenomena import erosion as E
    from jaxerode._phenomena import sediment as S

    def cells(shape, h, origin=None):
        origin = origin or (0.0,) * len(shape)
        c = [o + (np.arange(n) + 0.5) * h for n, o in zip(shape, origin)]
        return np.stack(np.meshgrid(*c, indexing="ij"), -1)

    if case == "erosion_2d":
        g = je.Grid((128, 64), 1.0 / 64)
        sides = ((je.Side("inflow", speed=0.5, profile="uniform"), je.Side("open")), (je.Side(), je.Side()))
        nb = (128, 32)
        x = cells(nb, 1.0 / 64)
        block = np.maximum(np.abs(x[..., 0] - 0.8) - 0.2, x[..., 1] - 0.25)
        bodies, _ = B.add_body(B.empty(1, nb), block, 1.0 / 64, density=2.0)
        settings = B.BodySettings(capacity=1, shape=nb, move_surfaces=not frozen)
        cfg = je.Config(
            g,
            sides,
            scalars=(je.ScalarField("sediment", diffuse=False),),
            bodies=settings,
            erosion=None if frozen else E.ErosionConfig(),
            sediment=None if frozen else S.SedimentConfig(),
            advection="maccormack",
        )
        extra = {} if frozen else dict(erosion=dict(k=0.05, tau_c=0.5, K=0.3), sediment=dict(radius=1e-4))
        params = je.make_params(cfg, gravity=[0.0, -9.81], **extra)
        state = je.make_state(cfg, dt=0.01, bodies=bodies)
    elif case == "settling_2d":
        g = je.Grid((64, 64), 1.0 / 64, periodic=(True, False))
        sides = ((je.Side("periodic"), je.Side("periodic")), (je.Side(), je.Side()))
        nb = (64, 32)
        x = cells(nb, 1.0 / 64)
        bodies, _ = B.add_body(
            B.empty(1, nb), x[..., 1] - 0.2 - 0.03 * np.sin(6 * x[..., 0]), 1.0 / 64, density=2.0
        )
        settings = B.BodySettings(capacity=1, shape=nb, move_surfaces=not frozen)
        cfg = je.Config(
            g,
            sides,
            scalars=(je.ScalarField("sediment", diffuse=False),),
            bodies=settings,
            sediment=None if frozen else S.SedimentConfig(ground=(0,)),
            advection="semi_lagrangian",
        )
        y = np.asarray(g.cell_centres()[..., 1])
        extra = {} if frozen else dict(sediment=dict(radius=1e-4))
        params = je.make_params(cfg, gravity=[0.0, -9.81], **extra)
        state = je.make_state(cfg, scalars={"sediment": 100.0 * (y > 0.6)}, dt=0.01, bodies=bodies)
    elif case in ("acid_2d", "acid_3d"):
        three = case == "acid_3d"
        n = 32 if three else 64
        d = 3 if three else 2
        g = je.Grid((n,) * d, 1.0 / n)
        nb = (32, 32, 32) if three else (64, 48)
        hb = (0.5 / 32) if three else 1.0 / 64
        origin = (0.25, 0.1, 0.25) if three else (0.0, 0.0)
        x = cells(nb, hb, origin)
        if three:
            shape = np.max(np.abs(x - [0.5, 0.3, 0.5]) - [0.15, 0.06, 0.15], axis=-1)
        else:
            shape = x[..., 1] - 0.35 - 0.03 * np.sin(6 * np.pi * x[..., 0])
        bodies, _ = B.add_body(B.empty(1, nb), shape, hb, origin, density=1.0)
        settings = B.BodySettings(capacity=1, shape=nb, move_surfaces=False)
        fields = (je.ScalarField("acid"), je.ScalarField("gas"), je.ScalarField("temperature"))
        cfg = je.Config(
            g,
            scalars=fields,
            bodies=settings,
            acid=None if frozen else A.AcidConfig(),
            buoyancy_temperature="temperature",
            advection="semi_lagrangian",
        )
        extra = {} if frozen else dict(acid=dict(A=0.2 * np.exp(10.0), B=3000.0, molar_mass=0.5, heat=20.0))
        params = je.make_params(
            cfg,
            gravity=[0.0, -9.81] + ([0.0] if three else []),
            buoyancy_temperature=1e-3,
            ambient_temperature=300.0,
            kappa={"acid": 1e-3, "gas": 1e-4, "temperature": 1e-3},
            **extra,
        )
        state = je.make_state(cfg, scalars={"acid": 1.0, "temperature": 300.0}, dt=0.005, bodies=bodies)
    else:
        raise SystemExit(f"unknown case {case!r}; cases: {', '.join(CASES)}")
    f32 = lambda a: (
        a.astype(jnp.float32) if hasattr(a, "dtype") and jnp.issubdtype(a.dtype, jnp.floating) else a
    )
    import jax

    return cfg, jax.tree.map(f32, state), jax.tree.map(f32, params)


def child(case: str, steps: int, chunk: int) -> dict:
    import jax
    import jax.numpy as jnp

    import jaxerode as je

    load = load_avg()
    runs = {}
    for frozen in (False, True):
        cfg, state, params = build(case, frozen)
        fn = jax.jit(lambda s, p=params, c=cfg: je.rollout(s, p, c, chunk))
        t0 = time.perf_counter()
        state = jax.block_until_ready(fn(state))
        runs[frozen] = [fn, state, time.perf_counter() - t0, [], cfg]
    # alternate the two so that a change in the machine's load hits both alike
    for _ in range(max(1, steps // chunk)):
        for frozen in (False, True):
            fn, state, _, times, _ = runs[frozen]
            t0 = time.perf_counter()
            runs[frozen][1] = jax.block_until_ready(fn(state))
            times.append((time.perf_counter() - t0) / chunk)
    coupled = 1e3 * statistics.median(runs[False][3])
    fluid = 1e3 * statistics.median(runs[True][3])
    cfg, state = runs[False][4], runs[False][1]
    return {
        "case": case,
        "shape": list(cfg.grid.shape),
        "body_shape": list(cfg.bodies.shape),
        "ms_per_step": round(coupled, 3),
        "fluid_ms_per_step": round(fluid, 3),
        "solid_share": round(1.0 - fluid / coupled, 3),
        "first_call_s": round(runs[False][2], 2),
        "load_avg_1min_before": load,
        "timed_steps": steps,
        "chunk_steps": chunk,
        "finite": bool(jnp.all(state.nan_step < 0)),
        "levelset_cfl": float(state.levelset_cfl),
        "pressure_iterations": int(state.pressure_iterations),
        "peak_rss_mb": peak_rss_mb(),
        "dtype": "float32",
        "machine": machine(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer timed steps")
    ap.add_argument("--cases", default=None, help="comma-separated; default every case (--quick: the scenes)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=5)
    ap.add_argument("--case", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    steps = args.steps or (10 if args.quick else 60)
    if args.cases is None:
        args.cases = ",".join(tuple(SCENES) if args.quick else CASES + tuple(SCENES))
    if args.case:
        os.environ.setdefault("JAX_ENABLE_X64", "0")
        print(TAG + json.dumps(child(args.case, steps, args.chunk)), flush=True)
        return 0
    failed = 0
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        if case not in CASES and case not in SCENES:
            ap.error(f"unknown case {case!r}; cases: {', '.join(CASES + tuple(SCENES))}")
        log(f"[phenomena bench] {case} ...")
        cmd = [sys.executable, __file__, "--case", case, "--steps", str(steps), "--chunk", str(args.chunk)]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(TAG)]
        if proc.returncode or not lines:
            failed += 1
            log(proc.stderr[-3000:])
            print(json.dumps({"case": case, "error": proc.stderr[-300:]}), flush=True)
            continue
        print(lines[-1][len(TAG) :], flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
