#!/usr/bin/env python
"""Speed benchmark of the jaxerode fluid step: buoyant smoke past an obstacle, in 2D and 3D.

Prints one JSON object per case on stdout, one per line; progress goes to stderr. Each case runs in
its own subprocess (this script re-invoked with ``--case NAME``) so that its peak resident memory
(``peak_rss_mb``, from ``getrusage``, compilation included) and its compilation caches do not leak
into the next case.

Set-up, the same for every case and for the peer: a closed box of unit height (no-slip walls), a
sphere (a disc in 2D) of radius 0.12 at (0.5, 0.55[, 0.5]), a smoke source of radius 0.06 at
(0.5, 0.12[, 0.5]) emitting 5 units per second, Boussinesq buoyancy from the smoke
(acceleration = -gravity * smoke, gravity 9.81 down the y axis), no viscosity, float32, a fixed
time step of 1/256 at every resolution, pressure projection to a relative residual of 1e-5. The
flow is spun up for ``--warmup`` steps (which include compilation), then ``--steps`` steps are
timed in jitted chunks of ``--chunk`` steps (``jaxerode.rollout``, a ``lax.scan``), each chunk
ended by ``jax.block_until_ready``; ``ms_per_step`` is the median over chunks of chunk time / chunk.

Cases (``--list`` prints them):

* ``smoke2d_128_sl``, ``smoke2d_256_sl``, ``smoke3d_64_sl``: semi-Lagrangian advection, side by side
  with PhiFlow when it is importable (``peer_*`` keys).
* ``smoke2d_128_mc``, ``smoke2d_256_mc``, ``smoke3d_64_mc``: jaxerode's default MacCormack advection.
* ``moving2d_256_sl``, ``moving3d_64_sl``: the semi-Lagrangian cases with the sphere moving along x
  at ``MOVING_SPEED``, so that its distance, the face fractions and the pressure solver's
  coefficients and multigrid hierarchy are computed every step, as for any moving obstacle or
  changing body (a still obstacle's are hoisted out of the rollout's loop). No target and no peer;
  their lines carry ``obstacle_speed`` and no ``target_ms_per_step`` or ``meets_target``.
* ``grad_128_sl``: the time of ``jax.grad`` of the total smoke after 10 steps at 128x128 (with
  respect to all Params and the initial smoke field) over the time of the same 10 steps forward
  (``grad_over_forward``), semi-Lagrangian, with the PhiFlow ratio where PhiFlow runs. The rollout
  is checkpointed as ``jaxerode.rollout`` does by default (``checkpoint="auto"``; the mode it
  resolves to is recorded under the ``checkpoint`` key: ``"none"`` here, no step recomputed);
  ``grad_over_forward_chunk`` is the same
  gradient with ``checkpoint="chunk"`` (chunks of 3 + 3 + 3 + 1 steps, recomputed on the way back),
  timed alongside in alternating order (its compilation in ``first_call_chunk_s``), and
  ``chunk_max_rel_diff`` how far the two gradients differ (largest difference over largest entry,
  per leaf). The case's ``peak_rss_mb`` covers both.
* ``grad_128_mc``: the same with MacCormack advection.

The peer is PhiFlow 3 (``pip install phiflow==3.4.0``, the ``bench`` extra) on its JAX backend:
float32, semi-Lagrangian advection with a midpoint (RK2) back-trace like jaxerode's, buoyancy, and
``fluid.make_incompressible`` with ``Solve('CG', rel_tol=1e-5, abs_tol=0, rank_deficiency=0)``,
warm-started from the last pressure, each step one call of a ``jit_compile``-d step function.
Both solvers measure the relative tolerance against the *initial* residual, that of the warm start
(jaxerode solves for the pressure increment from the last step's pressure, PhiML's CG starts from
it), so the stopping tests are the same.

Usage::

    python benchmarks/fluid.py                 # every case
    python benchmarks/fluid.py --quick         # the 128x128 cases, well under three minutes
    python benchmarks/fluid.py --cases smoke2d_128_sl,grad_128_sl --steps 40
    python benchmarks/fluid.py --no-peer       # jaxerode only
    python benchmarks/fluid.py --peer-python /root/venv-bench/bin/python   # PhiFlow in another venv
    python benchmarks/fluid.py --cases smoke3d_64_sl --no-peer --against ../other-checkout

Targets (2-core CPU): 2D 128x128 under 4 ms per step, 256x256 under 12 ms, 3D 64^3 under 40 ms,
the gradient through 10 steps under 3x the forward run. Each line carries its target and a
``meets_target`` boolean (the moving-sphere cases excepted: they have no target).

Main keys: ``ms_per_step`` (median; ``_min``/``_max`` over the chunks), ``pressure_iterations`` and
``pressure_residual`` (PCG of the last timed step; ``pressure_converged`` is residual <= 1e-5),
``cfl`` and ``sim_time`` (how developed the plume is), ``finite`` (no NaN or inf), ``smoke_integral``
(total smoke, a check that both codes simulate the same thing), ``first_call_s`` (the first call,
compilation included), ``peak_rss_mb`` (the case's own process), ``load_avg_1min_before`` (the
machine's load when the case started), ``machine``; PhiFlow's values carry a ``peer_`` prefix, and
``peer_over_jaxerode`` is the ratio of the two times per step.

``--against CHECKOUT``: that checkout's
``jaxerode`` (copied and imported as ``jaxerode_against``) runs the same case in the same process,
the two alternating chunk by chunk from the same start, so that both see the same machine (on a
shared host, runs in separate processes differed by more than the changes measured). The line adds
``against_ms_per_step`` (``_min``/``_max``), ``against_first_call_s``,
``against_pressure_iterations``, ``against_code``, ``against_over_this`` and
``against_u_max_rel_diff`` (how far the two velocities ended apart); ``peak_rss_mb`` then covers both.
In the gradient cases every forward run and gradient of both versions takes its turn, ``--repeats``
rounds (``grad_ms_min``/``grad_ms_max`` are this version's spread), and the line adds
``against_forward_ms``, ``against_grad_ms``,
``against_grad_over_forward``, ``against_first_call_s``, ``against_grad_over_this`` and
``against_grad_max_rel_diff``.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import emit, interleaved, load_against, load_avg, log, machine, peak_rss_mb, spread  # noqa: E402

RESULT_TAG = "@@fluid-bench-result "

# --- The physical set-up (shared by jaxerode and the peer) -------------------------------------
OBSTACLE_CENTRE = (0.5, 0.55, 0.5)
OBSTACLE_RADIUS = 0.12
SOURCE_CENTRE = (0.5, 0.12, 0.5)
SOURCE_RADIUS = 0.06
SOURCE_RATE = 5.0  # smoke units per second
GRAVITY = 9.81  # length / time^2, along -y
BUOYANCY_ALPHA = -1.0  # jaxerode's alpha: acceleration = gravity * alpha * smoke (light smoke rises)
DT = 1.0 / 256.0  # the same fixed time step at every resolution
RTOL = 1e-5
GRAD_STEPS = 10


def _case(kind, n, ndim, advection, target, quick, peer=False, peer_quick=True, moving=False):
    return {
        "moving": moving,
        "kind": kind,
        "n": n,
        "ndim": ndim,
        "advection": advection,
        "target": target,
        "quick": quick,
        "peer": peer,
        "peer_quick": peer_quick,
    }


SL, MC = "semi_lagrangian", "maccormack"
CASES = {
    "smoke2d_128_sl": _case("smoke", 128, 2, SL, 4.0, quick=True, peer=True),
    "smoke2d_128_mc": _case("smoke", 128, 2, MC, 4.0, quick=True),
    # PhiFlow's gradient compiles for about a minute: in --quick, jaxerode only.
    "grad_128_sl": _case("grad", 128, 2, SL, 3.0, quick=True, peer=True, peer_quick=False),
    "grad_128_mc": _case("grad", 128, 2, MC, 3.0, quick=False),
    "smoke2d_256_sl": _case("smoke", 256, 2, SL, 12.0, quick=False, peer=True),
    "smoke2d_256_mc": _case("smoke", 256, 2, MC, 12.0, quick=False),
    "smoke3d_64_sl": _case("smoke", 64, 3, SL, 40.0, quick=False, peer=True),
    "smoke3d_64_mc": _case("smoke", 64, 3, MC, 40.0, quick=False),
    # The sphere moving (no speed target): its fields, the face fractions and the pressure
    # hierarchy are per-step work, as for every moving obstacle and eroding body.
    "moving2d_256_sl": _case("smoke", 256, 2, SL, None, quick=False, moving=True),
    "moving3d_64_sl": _case("smoke", 64, 3, SL, None, quick=False, moving=True),
}
MOVING_SPEED = 0.05  # length / time along +x: 0.0125 cells per step at 64^3, 0.75 cells in 60 steps


def source_mask(n: int, ndim: int):
    """Source rate on the cells whose centre lies in the source sphere (numpy, float32)."""
    import numpy as np

    x = (np.arange(n) + 0.5) / n
    xs = np.stack(np.meshgrid(*[x] * ndim, indexing="ij"), axis=-1)
    inside = np.linalg.norm(xs - np.asarray(SOURCE_CENTRE[:ndim]), axis=-1) < SOURCE_RADIUS
    return (inside * SOURCE_RATE).astype(np.float32)


def chunk_means(per_step_ms: list[float], chunk: int) -> list[float]:
    """Mean ms per step of each consecutive group of ``chunk`` single-step timings."""
    return [statistics.fmean(per_step_ms[i : i + chunk]) for i in range(0, len(per_step_ms), chunk)]


# --- jaxerode -----------------------------------------------------------------------------------
def jaxerode_setup(spec, je=None):
    """Config, Params and State of a case, built with the package ``je`` (default ``jaxerode``)."""
    import jax.numpy as jnp

    if je is None:
        import jaxerode as je

    n, ndim = spec["n"], spec["ndim"]
    grid = je.Grid((n,) * ndim, 1.0 / n)
    cfg = je.Config(
        grid,
        boundaries=je.closed_box(ndim),
        scalars=(je.ScalarField("smoke", diffuse=False),),
        obstacles=(
            je.Obstacle(
                "sphere",
                centre=OBSTACLE_CENTRE[:ndim],
                size=(OBSTACLE_RADIUS,),
                velocity=(MOVING_SPEED,) + (0.0,) * (ndim - 1) if spec.get("moving") else None,
            ),
        ),
        advection=spec["advection"],
        buoyancy_density="smoke",
        pressure=je.PressureConfig(rtol=RTOL),
    )
    gravity = [0.0] * ndim
    gravity[1] = -GRAVITY
    params = je.make_params(
        cfg,
        gravity=gravity,
        buoyancy_density=BUOYANCY_ALPHA,
        sources={"smoke": jnp.asarray(source_mask(n, ndim))},
    )
    state = je.make_state(cfg, dt=DT)
    return cfg, params, state


def state_health(state) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    leaves = [x for x in jax.tree.leaves((state.u, state.scalars, state.pressure))]
    finite = all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    return {
        "pressure_iterations": int(state.pressure_iterations),
        "pressure_residual": float(state.pressure_residual),
        "cfl": round(float(state.cfl), 4),
        "sim_time": round(float(state.t), 6),
        "pressure_converged": bool(float(state.pressure_residual) <= RTOL),
        "finite": finite and bool(np.all(np.asarray(state.nan_step) < 0)),
        "smoke_integral": round(float(jnp.sum(state.scalars["smoke"])) / state.scalars["smoke"].size, 6),
    }


def run_jaxerode_smoke(spec, args) -> dict:
    import jax

    import jaxerode

    versions = {"this": jaxerode}
    if args.against:
        versions["against"], against_code = load_against(os.path.abspath(args.against))
    k = args.chunk
    runs, states, compile_s = {}, {}, {}
    for key, je in versions.items():
        cfg, params, state = jaxerode_setup(spec, je)
        run = jax.jit(lambda s, p, je=je, cfg=cfg: je.rollout(s, p, cfg, k))
        t0 = time.perf_counter()
        state = jax.block_until_ready(run(state, params))
        compile_s[key] = time.perf_counter() - t0
        for _ in range(max(1, -(-args.warmup // k)) - 1):
            state = jax.block_until_ready(run(state, params))
        # positional like the calls above: a keyword argument would be a new signature and compile again
        runs[key], states[key] = (lambda s, run=run, p=params: run(s, p)), state
    warm_chunks = max(1, -(-args.warmup // k))

    def advance(key):
        states[key] = jax.block_until_ready(runs[key](states[key]))

    # with --against the versions alternate chunk by chunk, so both see the same machine
    calls = {key: functools.partial(advance, key) for key in versions}
    times = interleaved(calls, max(1, -(-args.steps // k)), per_call=k)
    state = states["this"]
    out = {
        **spread(times["this"]),
        "timed_steps": len(times["this"]) * k,
        "warmup_steps": warm_chunks * k,
        "chunk_steps": k,
        "first_call_s": round(compile_s["this"], 2),
        "dtype": str(state.pressure.dtype),
    }
    out.update(state_health(state))
    if args.against:
        other = states["against"]
        out.update(
            {
                "against_code": against_code,
                **spread(times["against"], "against_"),
                "against_first_call_s": round(compile_s["against"], 2),
                "against_pressure_iterations": int(other.pressure_iterations),
                "against_over_this": round(statistics.median(times["against"]) / out["ms_per_step"], 3),
                # the same steps from the same start: a check that both simulate the same thing
                "against_u_max_rel_diff": max(
                    float(abs(a - b).max() / max(float(abs(b).max()), 1e-30))
                    for a, b in zip(state.u, other.u)
                ),
            }
        )
    return out


def run_jaxerode_grad(spec, args) -> dict:
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxerode

    versions = {"this": jaxerode}
    if args.against:
        versions["against"], against_code = load_against(os.path.abspath(args.against))
    n = GRAD_STEPS
    calls, compile_s, grads, mode, warm = {}, {}, {}, None, 0
    for key, je in versions.items():
        cfg, params, state = jaxerode_setup(spec, je)

        def forward(p, s, checkpoint="auto", je=je, cfg=cfg):
            return je.rollout(s, p, cfg, n, checkpoint=checkpoint)

        def loss(p, smoke0, s, checkpoint="auto", forward=forward):
            s = eqx.tree_at(lambda st: st.scalars, s, {**s.scalars, "smoke": smoke0})
            return jnp.sum(forward(p, s, checkpoint).scalars["smoke"])

        fns = {"forward": jax.jit(forward), "grad": jax.jit(jax.grad(loss, argnums=(0, 1)))}
        if key == "this":
            mode = je.checkpoint_plan(cfg, state, n)[0]
            # the same gradient with each chunk of steps recomputed (checkpoint="chunk"), timed alongside
            fns["grad_chunk"] = jax.jit(jax.grad(functools.partial(loss, checkpoint="chunk"), argnums=(0, 1)))
        t0 = time.perf_counter()
        s = jax.block_until_ready(fns["forward"](params, state))
        compile_s[(key, "forward")] = time.perf_counter() - t0
        warm = max(1, -(-args.warmup // n))
        for _ in range(warm - 1):
            s = jax.block_until_ready(fns["forward"](params, s))
        s0 = s  # the spun-up state every call is timed from
        args_of = {"forward": (params, s0), "grad": (params, s0.scalars["smoke"], s0)}
        args_of["grad_chunk"] = args_of["grad"]
        for name, fn in fns.items():
            if name != "forward":
                t0 = time.perf_counter()
                grads[(key, name)] = jax.block_until_ready(fn(*args_of[name]))
                compile_s[(key, name)] = time.perf_counter() - t0
            calls[(key, name)] = functools.partial(
                lambda fn, a: jax.block_until_ready(fn(*a)), fn, args_of[name]
            )
        if key == "this":
            s1 = jax.block_until_ready(fns["forward"](params, s0))
    # every call takes its turn, the order reversed every other round (with --against both
    # versions see the same machine)
    times = interleaved(calls, args.repeats)
    med = {k: statistics.median(v) for k, v in times.items()}

    def rel_diff(a, b):
        assert len(jax.tree.leaves(a)) == len(jax.tree.leaves(b)), "the versions' Params differ"
        return max(
            float(jnp.max(jnp.abs(x - y)) / jnp.maximum(jnp.max(jnp.abs(y)), 1e-30))
            for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
        )

    g, g_chunk = grads[("this", "grad")], grads[("this", "grad_chunk")]
    f_ms, g_ms, c_ms = med[("this", "forward")], med[("this", "grad")], med[("this", "grad_chunk")]
    out = {
        "forward_ms": round(f_ms, 2),
        "grad_ms": round(g_ms, 2),
        "grad_ms_min": round(min(times[("this", "grad")]), 2),
        "grad_ms_max": round(max(times[("this", "grad")]), 2),
        "grad_over_forward": round(g_ms / f_ms, 3),
        "checkpoint": mode,
        "grad_ms_chunk": round(c_ms, 2),
        "grad_over_forward_chunk": round(c_ms / f_ms, 3),
        "chunk_max_rel_diff": rel_diff(g_chunk, g),
        "ms_per_step": round(f_ms / n, 3),
        "grad_steps": n,
        "repeats": args.repeats,
        "warmup_steps": warm * n,
        "first_call_s": round(compile_s[("this", "forward")] + compile_s[("this", "grad")], 2),
        "first_call_chunk_s": round(compile_s[("this", "grad_chunk")], 2),
        "dtype": str(s1.pressure.dtype),
        "grad_finite": all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves((g, g_chunk))),
        "d_loss_d_buoyancy": float(g[0].buoyancy_density),
    }
    if args.against:
        af, ag = med[("against", "forward")], med[("against", "grad")]
        out.update(
            {
                "against_code": against_code,
                "against_forward_ms": round(af, 2),
                "against_grad_ms": round(ag, 2),
                "against_grad_over_forward": round(ag / af, 3),
                "against_first_call_s": round(
                    compile_s[("against", "forward")] + compile_s[("against", "grad")], 2
                ),
                "against_grad_over_this": round(ag / g_ms, 3),
                # each version's gradient from its own spun-up start (the same where the two forward
                # runs agree): a check that both compute the same thing
                "against_grad_max_rel_diff": rel_diff(grads[("against", "grad")], g),
            }
        )
    out.update(state_health(s1))
    return out


# --- PhiFlow (the peer) -------------------------------------------------------------------------
def peer_setup(spec):
    """PhiFlow fields, obstacle and a ``step(velocity, smoke, pressure, alpha)`` function."""
    import jax
    import numpy as np
    from phi.field import sample
    from phi.jax import flow as pf

    math = pf.math
    math.set_global_precision(32)
    n, ndim = spec["n"], spec["ndim"]
    names = "xyz"[:ndim]
    dom = dict(bounds=pf.Box(**{a: 1.0 for a in names}), **{a: n for a in names})
    obstacle = pf.Obstacle(
        pf.Sphere(**{a: c for a, c in zip(names, OBSTACLE_CENTRE)}, radius=OBSTACLE_RADIUS)
    )
    up = pf.vec(**{a: (1.0 if a == "y" else 0.0) for a in names})
    velocity = pf.StaggeredGrid(0, pf.extrapolation.ZERO, **dom)
    smoke = pf.CenteredGrid(0, pf.extrapolation.ZERO_GRADIENT, **dom)
    pressure = pf.CenteredGrid(0, pf.extrapolation.ZERO_GRADIENT, **dom)
    source = pf.CenteredGrid(
        math.tensor(source_mask(n, ndim), pf.spatial(",".join(names))), pf.extrapolation.ZERO_GRADIENT, **dom
    )
    # Evaluate the cached sample points outside any trace: PhiFlow caches them on the (static)
    # geometry, and a cache filled during jit tracing leaks a tracer into the next call.
    for f in (velocity, smoke, pressure, source):
        _ = f.points
        _ = f.geometry.center

    iterations = []

    class CallbackTape(math.SolveTape):
        """Records CG iterations of jitted solves through a host callback (SolveTape keeps tracers)."""

        def _add(self, solve, trj, result):
            its = result.iterations.native(result.iterations.shape)
            conv = result.converged.native(result.converged.shape)
            jax.debug.callback(
                lambda i, c: iterations.append((int(np.max(np.asarray(i))), bool(np.all(np.asarray(c))))),
                its,
                conv,
            )

    def rk2(data, vel, dt, v0=None):
        """Midpoint back-trace, as jaxerode's (PhiFlow ships euler and rk4)."""
        if v0 is None:
            v0 = sample(vel, data.geometry, at=data.sampled_at, boundary=data.boundary)
        vm = sample(vel, data.points + 0.5 * dt * v0, at=data.sampled_at, boundary=data.boundary)
        return data.points + dt * vm

    def step(velocity, smoke, pressure, alpha, record=True):
        smoke = pf.advect.semi_lagrangian(smoke, velocity, DT, integrator=rk2) + DT * source
        buoyancy = (smoke * (-GRAVITY * alpha) * up).at(velocity)
        velocity = pf.advect.semi_lagrangian(velocity, velocity, DT, integrator=rk2) + DT * buoyancy
        solve = pf.Solve("CG", RTOL, 0, x0=pressure, max_iterations=10000, rank_deficiency=0)
        if record:
            with CallbackTape():
                velocity, pressure = pf.fluid.make_incompressible(velocity, (obstacle,), solve)
        else:
            velocity, pressure = pf.fluid.make_incompressible(velocity, (obstacle,), solve)
        return velocity, smoke, pressure

    return pf, (velocity, smoke, pressure), step, iterations


def peer_arrays(math, *values):
    """The native arrays of PhiFlow fields or tensors."""
    out = []
    for v in values:
        v = v if isinstance(v, math.Tensor) else v.values
        ragged = v.shape.non_uniform_shape  # a staggered grid: one tensor per component
        out.extend(t.native(t.shape) for t in (math.unstack(v, ragged) if ragged else [v]))
    return out


def peer_block(math, *fields):
    import jax

    jax.block_until_ready(peer_arrays(math, *fields))


def peer_finite(math, *fields) -> bool:
    import numpy as np

    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in peer_arrays(math, *fields))


def peer_versions() -> dict:
    import phi
    import phiml

    return {"peer": "phiflow", "peer_version": phi.__version__, "peer_phiml_version": phiml.__version__}


def run_peer_smoke(spec, args) -> dict:
    import jax

    pf, (velocity, smoke, pressure), step, iterations = peer_setup(spec)
    math = pf.math
    alpha = math.tensor(BUOYANCY_ALPHA)
    jstep = math.jit_compile(lambda v, s, p, a: step(v, s, p, a))
    times = []
    compile_s = None
    warm = max(1, -(-args.warmup // args.chunk)) * args.chunk
    timed = max(1, -(-args.steps // args.chunk)) * args.chunk
    for i in range(warm + timed):
        t0 = time.perf_counter()
        velocity, smoke, pressure = jstep(velocity, smoke, pressure, alpha)
        peer_block(math, velocity, smoke, pressure)
        dt_ms = (time.perf_counter() - t0) * 1e3
        if i == 0:
            compile_s = dt_ms / 1e3
        if i >= warm:
            times.append(dt_ms)
    jax.effects_barrier()  # the iteration callbacks have run
    chunks = chunk_means(times, args.chunk)
    its, converged = iterations[-1] if iterations else (None, None)
    import numpy as np

    finite = peer_finite(math, velocity, smoke, pressure)
    cfl = max(float(np.max(np.abs(np.asarray(a)))) for a in peer_arrays(math, velocity)) * DT * spec["n"]
    (smoke_np,) = peer_arrays(math, smoke)
    out = {
        "peer_ms_per_step": round(statistics.median(chunks), 3),
        "peer_ms_per_step_min": round(min(chunks), 3),
        "peer_ms_per_step_max": round(max(chunks), 3),
        "peer_ms_per_call_median": round(statistics.median(times), 3),
        "peer_timing": "one jit_compile call per step, median over chunks",
        "peer_pressure_iterations": its,
        "peer_pressure_converged": converged,
        "peer_cfl": round(cfl, 4),
        "peer_finite": finite,
        "peer_smoke_integral": round(float(np.mean(np.asarray(smoke_np))), 6),
        "peer_first_call_s": round(compile_s, 2),
        "peer_advection": "semi_lagrangian (rk2 back-trace)",
        "peer_solve": f"Solve('CG', rel_tol={RTOL}, abs_tol=0, rank_deficiency=0, x0=last pressure)",
    }
    out.update(peer_versions())
    return out


def run_peer_grad(spec, args) -> dict:
    pf, (velocity, smoke, pressure), step, _ = peer_setup(spec)
    math = pf.math
    alpha = math.tensor(BUOYANCY_ALPHA)
    n = GRAD_STEPS
    jstep = math.jit_compile(lambda v, s, p, a: step(v, s, p, a, record=False))
    warm = max(1, -(-args.warmup // n)) * n
    for _ in range(warm):  # spin up, one call per step
        velocity, smoke, pressure = jstep(velocity, smoke, pressure, alpha)
    peer_block(math, velocity, smoke, pressure)

    def loss(smoke0, alpha, velocity, pressure):
        v, s, p = velocity, smoke0, pressure
        for _ in range(n):
            v, s, p = step(v, s, p, alpha, record=False)
        return math.sum(s.values)

    fwd = math.jit_compile(loss)
    grad = math.jit_compile(math.gradient(loss, wrt="smoke0,alpha", get_output=False))
    t0 = time.perf_counter()
    value = fwd(smoke, alpha, velocity, pressure)
    float(value)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    g = grad(smoke, alpha, velocity, pressure)
    peer_block(math, g[0])
    compile_s += time.perf_counter() - t0
    f_times, g_times = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        float(fwd(smoke, alpha, velocity, pressure))
        f_times.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        g = grad(smoke, alpha, velocity, pressure)
        peer_block(math, g[0])
        float(g[1])
        g_times.append((time.perf_counter() - t0) * 1e3)
    f_ms, g_ms = statistics.median(f_times), statistics.median(g_times)
    out = {
        "peer_forward_ms": round(f_ms, 2),
        "peer_grad_ms": round(g_ms, 2),
        "peer_grad_over_forward": round(g_ms / f_ms, 3),
        "peer_ms_per_step": round(f_ms / n, 3),
        "peer_timing": f"the {n} steps unrolled in one jit_compile call, and its math.gradient",
        "peer_grad_finite": peer_finite(math, g[0], g[1]),
        "peer_first_call_s": round(compile_s, 2),
        "peer_advection": "semi_lagrangian (rk2 back-trace)",
        "peer_solve": f"Solve('CG', rel_tol={RTOL}, abs_tol=0, rank_deficiency=0, x0=last pressure)",
    }
    out.update(peer_versions())
    return out


# --- Driver -------------------------------------------------------------------------------------
def child(args) -> None:
    """Run one case (or its peer half) in this process and print its result."""
    spec = CASES[args.case]
    t0 = time.perf_counter()
    try:
        if args.peer_only:
            result = (run_peer_grad if spec["kind"] == "grad" else run_peer_smoke)(spec, args)
            result["peer_peak_rss_mb"] = peak_rss_mb()
            result["peer_wall_s"] = round(time.perf_counter() - t0, 1)
        else:
            import jax

            result = (run_jaxerode_grad if spec["kind"] == "grad" else run_jaxerode_smoke)(spec, args)
            import jaxerode

            result["peak_rss_mb"] = peak_rss_mb()
            result["wall_s"] = round(time.perf_counter() - t0, 1)
            result["jax_version"] = jax.__version__
            result["jax_backend"] = jax.default_backend()
            result["jaxerode_version"] = jaxerode.__version__
    except Exception as err:
        import traceback

        traceback.print_exc()
        result = {("peer_error" if args.peer_only else "error"): f"{type(err).__name__}: {err}"[:500]}
    sys.stdout.flush()
    print(RESULT_TAG + json.dumps(result), flush=True)


def run_child(case: str, args, peer: bool, python: str) -> dict:
    cmd = [
        python,
        os.path.abspath(__file__),
        "--case",
        case,
        "--steps",
        str(args.steps),
        "--chunk",
        str(args.chunk),
    ]
    cmd += ["--warmup", str(args.warmup), "--repeats", str(args.repeats)]
    if args.against and not peer:
        cmd += ["--against", args.against]
    if peer:
        cmd.append("--peer-only")
    key = "peer_error" if peer else "error"
    try:
        proc = subprocess.run(
            cmd, check=False, stdout=subprocess.PIPE, stderr=None, text=True, timeout=args.timeout
        )
    except subprocess.TimeoutExpired:
        return {key: f"timed out after {args.timeout} s"}
    result = None
    for line in proc.stdout.splitlines():
        if line.startswith(RESULT_TAG):
            result = json.loads(line[len(RESULT_TAG) :])
        elif line.strip():
            log(f"  [{case}{' peer' if peer else ''}] {line}")
    if result is None:
        return {key: f"exited with code {proc.returncode} and no result"}
    return result


def peer_available(python: str) -> bool:
    if python == sys.executable:
        return importlib.util.find_spec("phi") is not None
    probe = subprocess.run([python, "-c", "import phi.jax.flow"], check=False, capture_output=True)
    return probe.returncode == 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--quick", action="store_true", help="the 128x128 cases, no PhiFlow gradient (under three minutes)"
    )
    p.add_argument("--cases", help="comma-separated case names (see --list)")
    p.add_argument("--list", action="store_true", help="list the cases and exit")
    p.add_argument("--steps", type=int, default=20, help="timed steps per case (default 20)")
    p.add_argument("--chunk", type=int, default=4, help="steps per jitted chunk (default 4)")
    p.add_argument(
        "--warmup",
        type=int,
        default=40,
        help="spin-up steps before timing, compilation included (default 40)",
    )
    p.add_argument("--repeats", type=int, default=5, help="timed repeats of the gradient cases (default 5)")
    p.add_argument("--no-peer", action="store_true", help="do not run PhiFlow even when it is importable")
    p.add_argument(
        "--peer-python", default=sys.executable, help="interpreter that runs PhiFlow (default: this one)"
    )
    p.add_argument("--timeout", type=float, default=1800, help="seconds allowed per case subprocess")
    p.add_argument(
        "--against",
        help="another checkout: its jaxerode runs every case in the same process, the two in turn",
    )
    p.add_argument("--case", help=argparse.SUPPRESS)
    p.add_argument("--peer-only", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.steps < 1 or args.chunk < 1 or args.warmup < 0 or args.repeats < 1:
        p.error("--steps, --chunk and --repeats must be >= 1 and --warmup >= 0")

    if args.against and not os.path.isfile(os.path.join(args.against, "jaxerode", "__init__.py")):
        p.error(f"--against: no jaxerode package in {args.against}")  # before any case runs
    if args.list:
        for name, spec in CASES.items():
            print(name, json.dumps(spec))
        return 0
    if args.case:
        if args.case not in CASES:
            p.error(f"unknown case {args.case!r}")
        child(args)
        return 0

    if args.cases:
        names = [c.strip() for c in args.cases.split(",") if c.strip()]
        unknown = [c for c in names if c not in CASES]
        if unknown:
            p.error(f"unknown cases {unknown}; known: {', '.join(CASES)}")
    else:
        names = [c for c, spec in CASES.items() if spec["quick"] or not args.quick]
    want_peer = not args.no_peer and any(
        CASES[c]["peer"] and (CASES[c]["peer_quick"] or not args.quick) for c in names
    )
    has_peer = want_peer and peer_available(args.peer_python)
    if want_peer and not has_peer:
        log(f"PhiFlow is not importable by {args.peer_python}: running jaxerode only")
    machine_info = machine()
    t_start = time.perf_counter()
    for name in names:
        spec = CASES[name]
        log(f"[{time.perf_counter() - t_start:6.1f} s] {name} ...")
        row = {"case": name, "shape": [spec["n"]] * spec["ndim"], "advection": spec["advection"]}
        row["load_avg_1min_before"] = load_avg()  # the machine may be shared: timings are noisy
        row.update(run_child(name, args, peer=False, python=sys.executable))
        if spec["peer"] and has_peer and (spec["peer_quick"] or not args.quick):
            log(f"[{time.perf_counter() - t_start:6.1f} s] {name} (PhiFlow) ...")
            row.update(run_child(name, args, peer=True, python=args.peer_python))
        if spec["kind"] == "grad":
            row["target_grad_over_forward"] = spec["target"]
            value = row.get("grad_over_forward")
        else:
            row["target_ms_per_step"] = spec["target"]
            value = row.get("ms_per_step")
            if "peer_ms_per_step" in row and value:
                row["peer_over_jaxerode"] = round(row["peer_ms_per_step"] / value, 2)
        if spec["target"] is not None:
            row["meets_target"] = value is not None and value < spec["target"]
        else:
            del row["target_ms_per_step"]
        if spec["moving"]:
            row["obstacle_speed"] = MOVING_SPEED
        row["pressure_rtol"] = RTOL
        emit(row, machine_info)
    log(f"[{time.perf_counter() - t_start:6.1f} s] done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
