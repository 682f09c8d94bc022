#!/usr/bin/env python
"""Where reverse mode's time and memory go: the cost of a gradient through a rollout and through
one step, and the size of one step's reverse-mode intermediates (float64).

Prints one JSON object per case on stdout; progress goes to stderr.

Cases:

* ``rollout``: the fitting flume (``fitting.scenes.flume``, a block eroding in a channel flow) at
  ``scale`` times its 32x16 fluid and 24x20 body cells, ``--steps`` steps; the median time of the
  compiled loss (``ms_forward``) and of its compiled ``jax.grad`` (``ms_grad``) with respect to
  erosion k and tau_c, for each rollout ``checkpoint`` mode.
* ``step``: the same for a single step (no scan), the gradient with respect to the state's fields
  and the Params.
* ``residuals``: the number and size of the intermediates that reverse mode keeps for one step
  (``jax.ad_checkpoint``'s saved residuals), of the 2D flume and of a 3D flume at 32^3.
* ``parts``: which part of the flume's gradient costs what, ``--steps`` steps at ``scale`` 1: the
  forward run, ``jax.grad`` and ``jax.jacfwd`` (with respect to factors on erosion k and tau_c)
  of three losses, timed in interleaved rounds. ``flume`` is the whole rollout (checkpoint
  ``"none"``); ``flume_no_fluid_gradient`` the same rollout with the velocity that erosion reads
  held out of differentiation, so that no cotangent or tangent reaches the fluid (its derivative
  is not the true one); ``flume_no_solve_gradient`` the same with the pressure correction held out
  (no tangent or adjoint pressure solve, and nothing upstream that only feeds one);
  ``flume_batched_solves`` the true derivative with ``PressureConfig.vmap = "batched"``, so that
  ``jax.jacfwd``'s two tangent solves run as one batched loop (as before 2026-12-21);
  ``surfaces`` the level set alone (erosion speed, level-set advection and reinitialisation) on
  the developed flow of 20 steps, held fixed. ``hlo_ops_*`` count the compiled gradients'
  instructions.
* ``projection``: the flume's pressure solve alone (``pcg.solve_spd`` with its V-cycle, on the
  fractions after 20 steps) at ``scale`` 1 and 4, for 1, 2, 4 and 8 right-hand sides under
  ``jax.vmap``: run one after another (``vmap="sequential"``, the CPU default) and as one
  batched loop, in interleaved rounds (``ms_{sequential,batched}_{n}``); and the same with an
  operator per member (``ms_ops_*``, the weights scaled by 1 + 0.1 i, as a ``Joint``'s
  experiments batch their operators).
* ``levelset``: the level set's derivatives alone, on the flume body's level set at ``scale`` 1
  and 4 (24x20 and 96x80 cells): ten TVD-RK3 steps of motion by a normal speed that varies over
  the body (``motion``, CFL number 0.5) and a reinitialisation of ten pseudo-time steps
  (``reinit``), for both schemes; the compiled forward run, one ``jax.jvp`` (one tangent) and
  ``jax.grad``, with respect to a factor on the speed (on the field for ``reinit``), in
  interleaved rounds; ``*_over_forward`` their ratios to the forward run.

Usage::

    python benchmarks/gradient_profile.py            # all cases (5 minutes on 2 cores, parts about 6 more, projection 3, levelset 1)
    python benchmarks/gradient_profile.py --cases residuals
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

from common import emit, load_avg, log, machine, medians

CASES = ("rollout", "step", "residuals", "parts", "projection", "levelset")


def _jax():
    import jax

    jax.config.update("jax_enable_x64", True)
    return jax


def _flume(scale: int, steps: int):
    from fitting import scenes

    dt = 0.002 / scale
    raw = scenes.flume(steps=steps, dt=dt)
    raw["grid"]["shape"] = [32 * scale, 16 * scale]
    body = raw["bodies"][0]
    body["cells"] = [24 * scale, 20 * scale]
    body["spacing"] = 1 / (64 * scale)
    return scenes.parse(raw), dt


def _median_ms(fn, *args, repeats=5):
    jax = _jax()
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return round(1e3 * statistics.median(times), 2)


def _has_checkpoint(fn) -> bool:
    import inspect

    return "checkpoint" in inspect.signature(fn).parameters


def rollout(scale: int, steps: int, checkpoint: str) -> dict:
    jax = _jax()
    import equinox as eqx
    import jax.numpy as jnp

    import jaxerode as je

    scene, dt = _flume(scale, steps)
    state = eqx.tree_at(lambda s: s.dt, scene.state, jnp.asarray(dt))
    params, cfg = scene.params, scene.config
    chunk = max(1, int(steps**0.5))

    def loss(x):
        p = eqx.tree_at(
            lambda p: (p.erosion.k, p.erosion.tau_c),
            params,
            (params.erosion.k * x[0], params.erosion.tau_c * x[1]),
        )
        # Every mode is named (the default is "auto" now); only commits whose rollout has no
        # checkpoint argument get none, and there the rollout was chunked.
        kw = {"checkpoint": checkpoint} if _has_checkpoint(je.rollout) else {}
        out = je.rollout(state, p, cfg, steps, chunk=chunk, **kw)
        return jnp.sum(out.bodies.phi**2)

    x = jnp.ones(2)
    fwd = _median_ms(jax.jit(loss), x)
    grad = _median_ms(jax.jit(jax.grad(loss)), x)
    return {
        "scale": scale,
        "grid": list(cfg.grid.shape),
        "steps": steps,
        "chunk": chunk,
        "checkpoint": checkpoint,
        "ms_forward": fwd,
        "ms_grad": grad,
        "grad_over_forward": round(grad / fwd, 2),
    }


def _one_step(scene, dt):
    jax = _jax()
    import equinox as eqx
    import jax.numpy as jnp

    from jaxerode import _world as world

    step = functools.partial(world.step, config=scene.config)
    state = eqx.tree_at(lambda s: s.dt, scene.state, jnp.asarray(dt))
    state = jax.jit(step)(state, scene.params)  # a state with a flow in it
    fields, rest = eqx.partition(state, eqx.is_inexact_array)

    def loss(fields, params):
        out = step(eqx.combine(fields, rest), params)
        return jnp.sum(out.bodies.phi**2) + sum(jnp.sum(c**2) for c in out.u)

    return loss, fields, scene.params


def step_cost(scale: int) -> dict:
    jax = _jax()
    scene, dt = _flume(scale, 1)
    loss, fields, params = _one_step(scene, dt)
    fwd = _median_ms(jax.jit(loss), fields, params, repeats=10)
    grad = _median_ms(jax.jit(jax.grad(loss, argnums=(0, 1))), fields, params, repeats=10)
    return {
        "scale": scale,
        "grid": list(scene.config.grid.shape),
        "ms_forward": fwd,
        "ms_grad": grad,
        "grad_over_forward": round(grad / fwd, 2),
    }


def residuals(ndim: int) -> dict:
    _jax()
    import numpy as np

    # the list behind the public jax.ad_checkpoint.print_saved_residuals
    from jax._src.ad_checkpoint import saved_residuals

    if ndim == 2:
        scene, dt = _flume(1, 1)
    else:
        from fitting import scenes

        dt = 0.005
        scene = scenes.parse(scenes.flume3d(1, n=32, dt=dt))
    loss, fields, params = _one_step(scene, dt)
    res = saved_residuals(loss, fields, params)
    total = sum(int(np.prod(a.shape)) * a.dtype.itemsize for a, _ in res)
    cells = int(np.prod(scene.config.grid.shape)) + int(np.prod(scene.state.bodies.phi.shape))
    return {
        "ndim": ndim,
        "grid": list(scene.config.grid.shape),
        "body_cells": list(scene.state.bodies.phi.shape[1:]),
        "count": len(res),
        "mb": round(total / 2**20, 1),
        "bytes_per_cell": round(total / cells),
    }


def parts(steps: int, rounds: int = 9) -> dict:
    jax = _jax()
    import equinox as eqx
    import jax.numpy as jnp

    import jaxerode as je
    from common import interleaved
    from jaxerode import bodies as solid
    from jaxerode import _world as world
    from jaxerode._fluid import pressure
    from jaxerode._phenomena import erosion as erosion_law

    scene, dt = _flume(1, steps)
    params, cfg = scene.params, scene.config
    state = eqx.tree_at(lambda s: s.dt, scene.state, jnp.asarray(dt))
    flow = jax.block_until_ready(jax.jit(lambda s: je.rollout(s, params, cfg, 20))(state))
    g, bcs, settings = cfg.grid, cfg.boundaries, cfg.bodies

    def scaled(x):
        return eqx.tree_at(
            lambda p: (p.erosion.k, p.erosion.tau_c),
            params,
            (params.erosion.k * x[0], params.erosion.tau_c * x[1]),
        )

    def flume(x, cfg=cfg):
        out = je.rollout(state, scaled(x), cfg, steps, checkpoint="none")
        return jnp.sum(out.bodies.phi**2)

    batched = dataclasses.replace(cfg, pressure=dataclasses.replace(cfg.pressure, vmap="batched"))
    flume_batched = functools.partial(flume, cfg=batched)

    def surfaces(x):
        p = scaled(x)

        def one(b, i):
            speed = erosion_law.erosion_speed(b, flow.u, g, bcs, p.erosion, cfg.erosion)
            b, _ = solid.advance_surfaces(b, speed, dt, settings)
            b = jax.lax.cond(
                (i + 1) % settings.reinit_every == 0,
                lambda b: solid.reinitialise(b, settings.reinit_iterations, settings.scheme),
                lambda b: b,
                b,
            )
            return b, None

        b, _ = jax.lax.scan(one, flow.bodies, jnp.arange(steps))
        return jnp.sum(b.phi**2)

    x = jnp.ones(2)
    compiled = {}
    # The ablations swap what world.step and the projection look up while the losses are traced;
    # jax.clear_caches keeps each loss's traces apart. Each program is compiled ahead of time:
    # a jitted function would trace again after the next clear_caches, with whatever is then in
    # place (an earlier draft timed the flume twice so).
    original_speed, original_solve = world.erosion_law.erosion_speed, pressure.solve_spd

    def no_fluid_speed(bodies, u, *args):
        return original_speed(bodies, jax.lax.stop_gradient(u), *args)

    def no_solve_gradient(*args, **kwargs):
        y, stats = original_solve(*args, **kwargs)
        return jax.lax.stop_gradient(y), stats

    losses = {
        "flume": flume,
        "flume_no_fluid_gradient": flume,
        "flume_no_solve_gradient": flume,
        "flume_batched_solves": flume_batched,
        "surfaces": surfaces,
    }
    for name, loss in losses.items():
        jax.clear_caches()
        if name == "flume_no_fluid_gradient":
            world.erosion_law.erosion_speed = no_fluid_speed
        if name == "flume_no_solve_gradient":
            pressure.solve_spd = no_solve_gradient
        try:
            for mode, fn in (("forward", loss), ("rev", jax.grad(loss)), ("jacfwd", jax.jacfwd(loss))):
                compiled[f"{name}_{mode}"] = jax.jit(fn).lower(x).compile()
                jax.block_until_ready(compiled[f"{name}_{mode}"](x))
        finally:
            world.erosion_law.erosion_speed, pressure.solve_spd = original_speed, original_solve
    calls = {key: functools.partial(lambda f: jax.block_until_ready(f(x)), f) for key, f in compiled.items()}
    times = interleaved(calls, rounds)
    out = {"grid": list(cfg.grid.shape), "steps": steps, "rounds": rounds}
    # from the programs timed: that the ablation took, its gradient differs from the flume's
    for name in losses:
        out[f"grad_{name}"] = [float(v) for v in compiled[f"{name}_rev"](x)]
        out[f"jacfwd_{name}"] = [float(v) for v in compiled[f"{name}_jacfwd"](x)]
        out[f"hlo_ops_{name}_rev"] = compiled[f"{name}_rev"].as_text().count(" = ")
    out.update(medians(times, 2))
    for name in losses:
        for mode in ("rev", "jacfwd"):
            out[f"{name}_{mode}_over_forward"] = round(
                out[f"ms_{name}_{mode}"] / out[f"ms_{name}_forward"], 2
            )
    return out


def projection(scale: int, rounds: int = 15) -> dict:
    jax = _jax()
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    import jaxerode as je
    from common import interleaved
    from jaxerode import _world as world
    from jaxerode._fluid import multigrid, pcg, pressure

    scene, dt = _flume(scale, 20)
    cfg, params = scene.config, scene.params
    state = eqx.tree_at(lambda s: s.dt, scene.state, jnp.asarray(dt))
    state = jax.block_until_ready(jax.jit(lambda s: je.rollout(s, params, cfg, 20))(state))
    g, bcs = cfg.grid, cfg.boundaries
    solid_phi, _ = world.obstacle_fields(cfg, state.t, state.pressure.dtype, state.bodies)
    fractions = pressure.fluid_fractions(g, bcs, solid_phi, state.pressure.dtype)
    weights = pressure.face_weights(g, bcs, fractions)
    rtol, max_steps = cfg.pressure.rtol, cfg.pressure.max_iterations

    def solve(weights, b, vmap):
        # project's operator, preconditioner and solver, the coefficients built in the program;
        # without project's absolute floors (atol, anorm), which a random right-hand side does not reach
        stencil = multigrid.stencil_parts(g, weights, None, True)
        apply, _, fluid, _ = stencil
        precond = pressure.preconditioner(g, weights, stencil, cfg.pressure, keep_buffers=True)
        y, stats = pcg.solve_spd(
            apply, b * fluid, rtol=rtol, max_steps=max_steps, preconditioner=precond, vmap=vmap
        )
        return y, stats["num_steps"]

    rng = np.random.default_rng(0)
    compiled, inputs, steps = {}, {}, {}
    # "": one operator for every right-hand side (jax.jacfwd's tangent solves); "ops_": an operator
    # per member (a Joint's experiments), here the weights scaled by 1 + 0.1 i
    variants = [("", n) for n in (1, 2, 4, 8)] + [("ops_", n) for n in (2, 4, 8)]
    for kind, n in variants:
        b = jnp.asarray(rng.standard_normal((n, *g.shape)))
        if kind:
            w = tuple(jnp.stack([wa * (1.0 + 0.1 * i) for i in range(n)]) for wa in weights)
            axes = (0, 0)
        else:
            w, axes = weights, (None, 0)
        for mode in ("sequential", "batched"):
            key = f"{kind}{mode}_{n}"
            jax.clear_caches()
            fn = jax.jit(jax.vmap(functools.partial(solve, vmap=mode), in_axes=axes)).lower(w, b).compile()
            y, k = fn(w, b)
            compiled[key], inputs[key] = fn, (w, b)
            steps[key] = [int(v) for v in k]
            if mode == "batched":
                same = float(jnp.max(jnp.abs(y - compiled[f"{kind}sequential_{n}"](w, b)[0])))
                steps[f"{kind}max_abs_difference_{n}"] = same
    calls = {
        key: functools.partial(lambda f, args: jax.block_until_ready(f(*args)), f, inputs[key])
        for key, f in compiled.items()
    }
    times = interleaved(calls, rounds)
    out = {"grid": list(g.shape), "rounds": rounds, "rtol": rtol}
    out.update(medians(times))
    out.update({f"iterations_{key}": steps[key] for key in times})
    for kind, n in variants:
        out[f"{kind}batched_over_sequential_{n}"] = round(
            out[f"ms_{kind}batched_{n}"] / out[f"ms_{kind}sequential_{n}"], 2
        )
        out[f"{kind}max_abs_difference_{n}"] = steps[f"{kind}max_abs_difference_{n}"]
    return out


def levelset_cost(scale: int, rounds: int = 21) -> dict:
    jax = _jax()
    import jax.numpy as jnp

    from common import interleaved
    from jaxerode import levelset

    scene, _ = _flume(scale, 1)
    phi = scene.state.bodies.phi[0]
    h = scene.state.bodies.spacing[0]
    # a loss that weighs every cell differently, and a speed that varies over the body
    w = jnp.sin(0.37 * jnp.arange(phi.size, dtype=phi.dtype).reshape(phi.shape))
    speed = -0.05 * (1.0 + 0.1 * w)
    dt = 0.5 / (0.055 * float(jnp.sum(1.0 / h)))  # CFL number 0.5 at the largest speed, 0.055
    compiled = {}
    for scheme in levelset.SCHEMES:

        def motion(a, scheme=scheme):
            # RK3 steps directly, not levelset.advance, whose substep loop and cond would be
            # timed with them
            def one(p, _):
                return levelset.rk3(
                    lambda q: levelset.motion_rate(q, h, speed * a, None, scheme), p, dt
                ), None

            return jnp.sum(w * jax.lax.scan(one, phi, None, length=10)[0])

        def reinit(a, scheme=scheme):
            return jnp.sum(w * levelset.reinitialise(phi * a, h, 10, scheme))

        for name, loss in (("motion", motion), ("reinit", reinit)):
            fns = {
                "forward": loss,
                "jvp": lambda a, loss=loss: jax.jvp(loss, (a,), (jnp.ones_like(a),)),
                "rev": jax.grad(loss),
            }
            for mode, fn in fns.items():
                compiled[f"{scheme}_{name}_{mode}"] = jax.jit(fn).lower(jnp.ones((), phi.dtype)).compile()
    x = jnp.ones((), phi.dtype)
    calls = {key: functools.partial(lambda f: jax.block_until_ready(f(x)), f) for key, f in compiled.items()}
    times = interleaved(calls, rounds)
    out = {"body_cells": list(phi.shape), "rk3_steps": 10, "rounds": rounds}
    out.update(medians(times))
    for scheme in levelset.SCHEMES:
        for name in ("motion", "reinit"):
            base = out[f"ms_{scheme}_{name}_forward"]
            for mode in ("jvp", "rev"):
                out[f"{scheme}_{name}_{mode}_over_forward"] = round(
                    out[f"ms_{scheme}_{name}_{mode}"] / base, 2
                )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {', '.join(CASES)}")
    ap.add_argument("--steps", type=int, default=49, help="rollout steps of the rollout and parts cases")
    ap.add_argument("--scales", default="1,4", help="flume sizes (multiples of 32x16)")
    ap.add_argument("--modes", default="chunk,step", help="rollout checkpoint modes")
    args = ap.parse_args(argv)
    info = machine()
    scales = [int(s) for s in args.scales.split(",")]
    jobs = []
    for case in args.cases.split(","):
        if case == "rollout":
            jobs += [
                (case, functools.partial(rollout, s, args.steps, c))
                for s in scales
                for c in args.modes.split(",")
            ]
        elif case == "step":
            jobs += [(case, functools.partial(step_cost, s)) for s in scales]
        elif case == "residuals":
            jobs += [(case, functools.partial(residuals, d)) for d in (2, 3)]
        elif case == "parts":
            jobs.append((case, functools.partial(parts, args.steps)))
        elif case == "projection":
            jobs += [(case, functools.partial(projection, s)) for s in scales]
        elif case == "levelset":
            jobs += [(case, functools.partial(levelset_cost, s)) for s in scales]
        else:
            ap.error(f"unknown case {case!r}; cases: {', '.join(CASES)}")
    for case, job in jobs:
        log(f"[gradient profile] {case} ...")
        row = {"case": case, "load_avg_1min_before": load_avg()}
        t0 = time.perf_counter()
        row.update(job())
        row["case_wall_s"] = round(time.perf_counter() - t0, 1)
        emit(row, info)
    return 0


if __name__ == "__main__":
    sys.exit(main())
