#!/usr/bin/env python
"""Where a smoke step's time goes: the pressure problem of a spun-up smoke step, timed in parts.

Runs the set-up of ``benchmarks/fluid.py`` (buoyant smoke past an obstacle in a closed box, float32)
for ``--warmup`` steps, captures the projection's inputs of the next step, and times (jitted, each
the median of ``--repeats`` calls of ``--inner`` repetitions inside one ``fori_loop``): the Poisson
operator, one V-cycle, the whole projection (with its PCG iteration count) and the whole step.
Prints one JSON object per grid on stdout.

    python benchmarks/pressure_profile.py --cases 128,256,64x3
    python benchmarks/pressure_profile.py --cases 64x3 --variants "smoother='jacobi';smoother='rbgs'"
    python benchmarks/pressure_profile.py --cases 64x3,256 --against /path/to/other/checkout

``--against`` times this checkout's projection and another checkout's on the same captured
problem, interleaved in one process (``--rounds`` rounds, the order alternating; each timing is a
``fori_loop`` of ``--inner`` projections, the captured problem and then each result scaled by
0.999 and projected again, so a still obstacle's set-up is hoisted as in a rollout), and reports
whether the two agree and the other checkout's commit. Only ``project`` and what it imports come
from the other checkout (its package is copied and imported as ``jaxerode_against``).

(Run it from the repository root with the checkout on ``PYTHONPATH`` when jaxerode is installed
from another checkout.)
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import interleaved  # noqa: E402


class _Captured(Exception):
    pass


def capture_problem(n, ndim, warmup, advection="semi_lagrangian"):
    """Spin up the benchmark's smoke and return (cfg, params, state, project_args)."""
    import fluid as bench
    import jax

    import jaxerode as je
    from jaxerode import _world as world

    spec = {"n": n, "ndim": ndim, "advection": advection}
    cfg, params, state = bench.jaxerode_setup(spec)
    if warmup:
        state = jax.block_until_ready(jax.jit(lambda s, p: je.rollout(s, p, cfg, warmup))(state, params))
    saved = {}
    original = world.project

    def grab(*args, **kwargs):
        saved["args"] = args
        raise _Captured

    world.project = grab
    try:
        world.step(state, params, cfg)
    except _Captured:
        pass
    finally:
        world.project = original
    return cfg, params, state, saved["args"]


def timeit(fn, *args, repeats=7):
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def repeated(f, inner):
    """``x -> f`` applied ``inner`` times in a fori_loop (a scaled sum keeps the values bounded)."""
    import jax
    from jax import lax

    def run(x):
        return lax.fori_loop(0, inner, lambda i, y: f(y) * 1e-3 + x, x)

    return jax.jit(run)


def profile(n, ndim, args):
    import jax
    import jax.numpy as jnp

    import jaxerode as je
    from jaxerode._boundary import is_closed
    from jaxerode._fluid import multigrid, pressure

    cfg, params, state, pargs = capture_problem(n, ndim, args.warmup)
    u, g, bcs, fractions, u_solid, q0, pcfg = pargs
    weights = pressure.face_weights(g, bcs, fractions)
    apply, _, fluid = pressure.poisson(g, bcs, weights)
    precond = multigrid.vcycle_preconditioner(g, weights, fluid, pcfg.smoothing)
    key = jax.random.PRNGKey(0)
    r = jax.random.normal(key, g.shape, jnp.float32) * fluid
    inner = args.inner
    out = {"grid": f"{n}^{ndim}", "closed": is_closed(bcs), "levels": len(multigrid.levels(g))}
    out["operator_ms"] = timeit(repeated(apply, inner), r, repeats=args.repeats) / inner
    out["vcycle_ms"] = timeit(repeated(precond, inner), r, repeats=args.repeats) / inner
    proj = jax.jit(lambda u, q0: pressure.project(u, g, bcs, fractions, u_solid, q0, pcfg))
    out["project_ms"] = timeit(proj, u, q0, repeats=args.repeats)
    _, _, stats = proj(u, q0)
    out["pcg_iterations"] = int(stats["num_steps"])
    out["pcg_residual"] = float(stats["residual"])
    k = 4
    run = jax.jit(lambda s, p: je.rollout(s, p, cfg, k))
    out["step_ms"] = timeit(run, state, params, repeats=args.repeats) / k
    out["per_iteration_ms"] = out["project_ms"] / max(out["pcg_iterations"], 1)
    if args.variants:
        out["variants"] = compare_variants(pargs, args)
    if args.against:
        out["against"] = compare_checkout(pargs, args)
    out = {k: (round(v, 4) if k.endswith("_ms") else v) for k, v in out.items()}
    out["load_avg_1min"] = os.getloadavg()[0]
    return out


def compare_variants(pargs, args):
    """PCG iterations and projection time per V-cycle variant, timed interleaved (``--rounds``
    rounds, medians, ``interleaved``). A variant is keyword arguments of ``vcycle_preconditioner``, e.g.
    ``smoother='rbgs',smoothing=2``; ``""`` is the default."""
    import ast

    import jax

    from jaxerode._fluid import multigrid, pressure

    u, g, bcs, fractions, u_solid, q0, pcfg = pargs
    original = multigrid.vcycle_preconditioner
    fns = {}
    for spec in args.variants.split(";"):
        call = ast.parse(f"f({spec})", mode="eval").body
        kw = {k.arg: ast.literal_eval(k.value) for k in call.keywords}
        smoothing = kw.pop("smoothing", pcfg.smoothing)

        def project(u, q0, kw=kw, smoothing=smoothing):
            def variant(grid, weights, fluid, _smoothing, **given):
                # project's own keywords (keep_buffers, fine) pass through; the variant's win
                return original(grid, weights, fluid, smoothing, **{**given, **kw})

            multigrid.vcycle_preconditioner = variant
            try:
                return pressure.project(u, g, bcs, fractions, u_solid, q0, pcfg)
            finally:
                multigrid.vcycle_preconditioner = original

        fns[spec or "default"] = jax.jit(project)
    out = {k: {"pcg_iterations": int(f(u, q0)[2]["num_steps"])} for k, f in fns.items()}
    calls = {k: (lambda f=f: jax.block_until_ready(f(u, q0))) for k, f in fns.items()}
    for k, v in interleaved(calls, args.rounds).items():
        out[k]["project_ms"] = round(statistics.median(v), 3)
    return out


@functools.cache
def _load_other(path):
    """The projection module of another checkout's ``jaxerode`` (``common.load_against``) and
    that checkout's commit."""
    import importlib

    from common import load_against

    _, version = load_against(path)
    return importlib.import_module("jaxerode_against.fluid.pressure"), version


def compare_checkout(pargs, args):
    """Projection time of this checkout and of ``--against``, interleaved (medians, minima).

    Each timing is a ``fori_loop`` of ``--inner`` projections: the captured problem, then each
    result scaled by 0.999 and projected again. Only ``project`` and what it imports come from
    the other checkout; the grid, boundaries and pressure settings are this checkout's objects.
    """
    import jax
    import numpy as np
    from jax import lax

    from jaxerode._fluid import pressure

    other, other_version = _load_other(os.path.abspath(args.against))
    u, g, bcs, fractions, u_solid, q0, pcfg = pargs
    inner = args.inner

    def looped(module):
        def run(u, q0, fractions):
            def body(i, carry):
                uu, q = carry
                u2, q2, _ = module.project(uu, g, bcs, fractions, u_solid, q, pcfg)
                return tuple(a * 0.999 for a in u2), q2  # a new problem each time

            return lax.fori_loop(0, inner, body, (u, q0))

        return jax.jit(run)

    fns = {"this": looped(pressure), "against": looped(other)}
    results = {k: jax.tree.leaves(jax.block_until_ready(f(u, q0, fractions))) for k, f in fns.items()}
    pairs = [(np.asarray(a), np.asarray(b)) for a, b in zip(results["this"], results["against"])]
    calls = {k: (lambda f=f: jax.block_until_ready(f(u, q0, fractions))) for k, f in fns.items()}
    times = interleaved(calls, args.rounds, per_call=inner)
    out = {
        "path": os.path.abspath(args.against),
        "against_code": other_version,
        # Equal values (NaN where NaN); the sign of a zero is not compared.
        "equal": all(np.array_equal(a, b, equal_nan=True) for a, b in pairs),
        "max_abs_difference": max(float(np.nanmax(np.abs(a - b))) for a, b in pairs),
        "finite": all(bool(np.isfinite(a).all() and np.isfinite(b).all()) for a, b in pairs),
        "projections_per_timing": inner,
        "rounds": args.rounds,
    }
    for k, v in times.items():
        out[f"{k}_project_ms"] = round(statistics.median(v), 3)
        out[f"{k}_project_ms_min"] = round(min(v), 3)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default="128,64x3", help="comma-separated N or Nx3 (default 128,64x3)")
    p.add_argument("--warmup", type=int, default=40)
    p.add_argument("--inner", type=int, default=20)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument(
        "--variants", help="';'-separated V-cycle keyword sets to compare, e.g. \"smoother='jacobi';\""
    )
    p.add_argument(
        "--rounds", type=int, default=9, help="interleaved rounds of --variants or --against (default 9)"
    )
    p.add_argument("--against", help="another checkout whose projection is timed interleaved with this one's")
    args = p.parse_args(argv)
    from common import emit, machine

    info = machine()
    for case in args.cases.split(","):
        n, _, d = case.partition("x")
        emit(profile(int(n), int(d or 2), args), info)


if __name__ == "__main__":
    main()
