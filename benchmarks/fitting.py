#!/usr/bin/env python
"""Benchmark of the ``fitting`` package: parameter recovery, the cost of a gradient, and the memory
of a long reverse-mode rollout.

Prints one JSON object per case on stdout; progress goes to stderr. float64 throughout. Every line
carries ``load_avg_1min_before`` (other work on the machine slows every case) and ``machine``.

Cases:

* ``erosion``, ``arrhenius``, ``settling``: recovery of known constants from synthetic targets (the
  scenes of ``fitting.scenes``, targets simulated at the truth, the same set-up as the examples in
  ``examples/fitting``): erosion k and tau_c of the flume (start 2x k, 0.5x tau_c), Arrhenius A and B
  from baths at 300 K and 360 K (a ``Joint``; start 2x A, 0.5x B), the settling radius of the tank
  (start 0.5x). Levenberg-Marquardt, forward-mode Jacobian. ``rel_err`` is the largest relative error
  over the case's parameters, ``iterations`` the solver steps, ``wall_s`` the solve with its
  compilation (``FitResult.wall_s``), ``total_wall_s`` the whole case: the scenes, the synthetic
  targets, the solve, the standard errors and the IoU report.
  These and ``gradient_cost`` also report ``trace_s``, ``lower_s`` and ``xla_compile_s``: the
  seconds JAX spent tracing, lowering and XLA compiling in the case (``jax.monitoring``'s events).
* ``gradient_cost``: on the flume rolled out for ``--grad-steps`` steps (default 200 of 0.002 s;
  both k and tau_c free, the SDF loss), the compiled time of one gradient over one compiled forward
  rollout (the loss), medians of ``--repeats`` rounds in which the three take turns, compile
  excluded: ``grad_over_forward_rev`` (``jax.grad``; reported, the earlier target of 3 is no
  gate) and ``grad_over_forward_fwd`` (``jax.jacfwd`` with n = 2 parameters; about 1 + n).
  ``--grad-sizes``: ``small`` (that 2D flume, float64) and ``3d`` (``fit_3d``'s size: a 48^3
  fluid, a 64^3 body grid, 200 steps of 0.005 s, float32, at most 2 rounds), one row each
  (key ``size``); ``--quick`` runs the small one only.
* ``far_start``: one row per law (``law``: erosion k and tau_c of the flume, Arrhenius A and B of
  the two baths, the tank's settling radius) at three truths spread over a decade around the
  example's constants: from every sign combination of a factor-3 start and a factor-10 start of
  each constant alone, ``share_recovered`` is the share of fits that end converged within the
  law's tolerance (1%, 2%, 2%); target 1.0. ``iterations`` and ``wall_s`` are per fit (medians,
  and the largest), ``failures`` lists the fits that did not recover. ``--laws`` picks laws,
  ``--far-truths`` and ``--far-first`` the truths. The tank's bed is seen at 1.5 s, or for
  coarse sand earlier, while it still grows (``fitting.scenes.tank_target_time``: 0.3 s at
  2.5e-4 m).
* ``coverage``: erosion k and tau_c of the flume at k = 0.03, tau_c = 1.0 from ``--seeds`` (20)
  targets with 0.2 body cells of Gaussian noise, each fit started at 2x k and 0.5x tau_c with
  the default screening of starts (``converged_share``: the share that says converged): ``coverage`` is the share of seeds whose 95%
  intervals (1.96 standard errors) hold the truth, per constant and for both at once
  (``coverage_each``, ``coverage_both``); target 0.85 to 1. ``coverage_profile``: the same of
  the profile-likelihood intervals (``fitting.profile_intervals``), with their median width over
  the standard errors' (``profile_over_wald_width``).
* ``mesh_target``: one row per ``ndim``: a run of ``jaxerode run`` (2D: the flume eroding at
  k = 0.012, tau_c = 0.8 with CFL substeps; 3D: the tablet of ``fitting.scenes.bath3d`` corroding
  at A = 25), then fits from a start 3x away against its mesh (2D: the outline SVG, 3D: the
  OBJ) as surface points: ``rel_err`` the largest relative error (target at most 0.02),
  ``truth_in_se`` how many standard errors the truth lies away; the same two-sided (the points
  and the simulated surface against the mesh's distance, ``mesh_as="surface"``:
  ``*_two_sided``), from the run's frame file (``*_levelset``) and, in 3D, from the mesh's
  distance on the body grid alone (``*_mesh_sdf``, the earlier way). float32, as a user's run
  and fit.
* ``fit_3d``: erosion k and tau_c (truth 0.005 and 1.0 Pa) of the 3D flume (``--fit3d-n``, 48^3
  fluid cells; an eroding box on a ``--fit3d-cells``, 64^3, body grid; ``--fit3d-steps``, 200
  steps of 0.005 s) from the OBJ that ``jaxerode run`` wrote, started at 2x k and 0.5x tau_c
  (one start: screening would add a forward run per start): ``rel_err``, ``iterations``,
  ``wall_s`` (the fit), ``run_s`` (the run that made the target), ``peak_rss_mb``. float32.
  Target: the fit under 20 minutes on a 2-core CPU.
* ``long_rollout_memory``: the peak resident memory of a reverse-mode gradient through ``--mem-steps``
  steps (default 1000) of a 3D flume at 64^3 fluid cells with an eroding block, in a subprocess of
  its own. ``peak_rss_mb`` is that process's peak, compilation included (``rss_before_grad_mb``:
  its peak when compilation ended); ``grad_peak_rss_mb`` is the peak while the gradient runs, after
  the heap has handed back what the compiler freed (``resident_after_trim_mb``) and the
  high-water mark has been reset, as in a process that loads the executable from the persistent
  compilation cache. Target: under 4 GiB at 1000 steps. Not part of ``--quick`` (about an hour
  per 1000 steps on 2 cores); ``--mem-steps 50,100`` measures the scaling with fewer steps.

Usage::

    python benchmarks/fitting.py --quick           # recovery cases + gradient cost (under 5 minutes)
    python benchmarks/fitting.py                   # also long_rollout_memory at 1000 steps
    python benchmarks/fitting.py --cases long_rollout_memory --mem-steps 50,100 --mem-timeout 1200
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))  # the repository root holds the fitting package

from common import emit, interleaved, load_avg, log, machine, peak_rss_mb

CASES = (
    "erosion",
    "arrhenius",
    "settling",
    "gradient_cost",
    "far_start",
    "coverage",
    "mesh_target",
    "fit_3d",
    "long_rollout_memory",
)
QUICK = ("erosion", "arrhenius", "settling", "gradient_cost")
TAG = "@@fitting-bench "
MEMORY_TARGET_MB = 4096.0


# seconds spent tracing to jaxprs, lowering and compiling with XLA in the current case
_COMPILE_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "xla_compile_s",
}
_compile_times = dict.fromkeys(_COMPILE_EVENTS.values(), 0.0)
_watching = False


def _watch_compiles():
    """Add JAX's tracing, lowering and XLA compilation times (s) to ``_compile_times``, from the
    events ``jax.monitoring`` reports (once per process)."""
    import jax.monitoring

    global _watching
    if _watching:
        return
    _watching = True

    def listen(event, seconds, **_):
        if event in _COMPILE_EVENTS:
            _compile_times[_COMPILE_EVENTS[event]] += seconds

    jax.monitoring.register_event_duration_secs_listener(listen)


def _x64():
    import jax

    jax.config.update("jax_enable_x64", True)
    return jax


def _synthetic(scene, truth, time_s):
    import numpy as np

    from fitting.problem import simulate_at
    from fitting.targets import Target

    _x64()
    return Target(time_s, 0, "sdf", np.asarray(simulate_at(scene, truth, time_s).phi[0]))


def recovery(case: str, max_steps: int) -> dict:
    """Fit one recovery case; ``rel_err``, ``iterations``, ``wall_s`` and more."""
    _x64()
    from fitting import scenes, solve
    from fitting.problem import Joint, Problem

    t0 = time.perf_counter()
    if case == "erosion":
        truth = {"erosion.k": 0.02, "erosion.tau_c": 1.5}
        start = {"erosion.k": 0.04, "erosion.tau_c": 0.75}
        scene = scenes.parse(scenes.flume(steps=20))
        problem = Problem(scene, start, [_synthetic(scene, truth, 0.2)])
    elif case == "arrhenius":
        truth = {"acid.A": 60.0, "acid.B": 2000.0}
        start = {"acid.A": 120.0, "acid.B": 1000.0}
        parts = []
        for temperature in (300.0, 360.0):
            scene = scenes.parse(scenes.bath(temperature))
            parts.append(Problem(scene, start, [_synthetic(scene, truth, 0.4)]))
        problem = Joint(parts)
    elif case == "settling":
        truth = {"sediment.radius": 1.0e-4}  # the fit's values use the canonical name
        start = {"settling.radius": 0.5e-4}  # the alias
        scene = scenes.parse(scenes.tank(steps=30))
        problem = Problem(scene, start, [_synthetic(scene, truth, 1.5)])
    else:
        raise ValueError(case)
    result = solve.fit(problem, "levenberg_marquardt", max_steps=max_steps)
    rel = {k: abs(float(result.values[k]) / v - 1) for k, v in truth.items()}
    return {
        "rel_err": max(rel.values()),
        "rel_err_each": rel,
        "iterations": result.iterations,
        "converged": result.converged,
        "reason": result.reason,
        "wall_s": round(result.wall_s, 3),
        "s_per_iteration": round(result.wall_s / max(result.iterations, 1), 4),
        "total_wall_s": round(time.perf_counter() - t0, 2),
        "values": {k: float(v) for k, v in result.values.items()},
        "truth": truth,
        "start": start,
        "solver": result.solver,
        "mode": result.mode,
    }


# law -> (truths, tolerance)
FAR_LAWS = {
    "erosion": ([(0.008, 3.0), (0.02, 1.5), (0.06, 0.4)], 0.01),
    "arrhenius": ([(20.0, 1500.0), (60.0, 2000.0), (200.0, 3000.0)], 0.02),
    "settling": ([(4e-5,), (1e-4,), (2.5e-4,)], 0.02),
}


def _far_problem(law: str, truth: dict, start: dict):
    from fitting import scenes
    from fitting.problem import Joint, Problem

    if law == "erosion":
        scene = _cached_scene("flume")
        return Problem(scene, start, [_synthetic(scene, truth, 0.2)])
    if law == "arrhenius":
        parts = []
        for temperature in (300.0, 360.0):
            scene = _cached_scene(f"bath{temperature:.0f}", lambda t=temperature: scenes.bath(t))
            parts.append(Problem(scene, start, [_synthetic(scene, truth, 0.4)]))
        return Joint(parts)
    scene = _cached_scene("tank")
    when = scenes.tank_target_time(truth["sediment.radius"])  # while the bed still grows
    return Problem(scene, start, [_synthetic(scene, truth, when)])


@functools.cache
def _cached_scene(name: str, make=None):
    from fitting import scenes

    raw = (
        make()
        if make is not None
        else {"flume": lambda: scenes.flume(steps=20), "tank": lambda: scenes.tank(steps=30)}[name]()
    )
    return scenes.parse(raw)


def _far_starts(truth: dict) -> list[dict]:
    import itertools

    names = list(truth)
    out = [
        dict(zip(names, (truth[n] * f for n, f in zip(names, fs))))
        for fs in itertools.product((3.0, 1 / 3), repeat=len(names))
    ]
    for n, f in itertools.product(names, (10.0, 0.1)):
        out.append({**truth, n: truth[n] * f})
    return out


def far_start(law: str, max_steps: int, max_truths: int = 3, first: int = 0) -> dict:
    """Recovery from far starts at three truths (see the module docstring)."""
    _x64()
    from fitting import solve

    truths, tol = FAR_LAWS[law]
    truths = truths[first:max_truths]
    names = {
        "erosion": ("erosion.k", "erosion.tau_c"),
        "arrhenius": ("acid.A", "acid.B"),
        "settling": ("sediment.radius",),
    }[law]
    fits, failures = [], []
    for values in truths:
        truth = dict(zip(names, values))
        starts = _far_starts(truth)
        # one problem per truth: its transforms do not depend on the start, so the fits from
        # every start share one compilation (as a user's fits of one experiment do)
        problem = _far_problem(law, truth, starts[0])
        for start in starts:
            t0 = time.perf_counter()
            theta0 = problem.parameters.theta(start)
            result = solve.fit(problem, "levenberg_marquardt", max_steps=max_steps, theta0=theta0)
            rel = max(abs(float(result.values[k]) / v - 1) for k, v in truth.items())
            ok = result.converged and rel < tol
            fits.append((ok, result.iterations, time.perf_counter() - t0))
            if not ok:
                failures.append(
                    {"truth": truth, "start": start, "rel_err": rel, "reason": result.reason[:200]}
                )
            log(
                f"  {law} truth {truth} start {start}: rel_err {rel:.2e} {'ok' if ok else 'FAILED'} ({fits[-1][2]:.0f} s)"
            )
    its = [f[1] for f in fits]
    walls = [f[2] for f in fits]
    return {
        "law": law,
        "truths": [dict(zip(names, v)) for v in truths],
        "share_recovered": sum(f[0] for f in fits) / len(fits),
        "fits": len(fits),
        "tolerance": tol,
        "iterations_median": statistics.median(its),
        "iterations_max": max(its),
        "wall_s_median": round(statistics.median(walls), 2),
        "wall_s_max": round(max(walls), 2),
        "failures": failures,
    }


def coverage(seeds: int, max_steps: int) -> dict:
    """Interval coverage on noisy targets (see the module docstring)."""
    _x64()
    import numpy as np

    from fitting import solve
    from fitting.problem import Problem
    from fitting.targets import Target

    scene = _cached_scene("flume")
    truth = {"erosion.k": 0.03, "erosion.tau_c": 1.0}
    clean = _synthetic(scene, truth, 0.2)
    h = float(np.min(np.asarray(scene.state.bodies.spacing[0])))
    hits = {k: 0 for k in truth}
    both, ratios = 0, {k: [] for k in truth}
    # started away from the truth (twice k, half tau_c), with the default screening of starts
    start = {"erosion.k": 0.06, "erosion.tau_c": 0.5}
    problem = Problem(scene, start, [clean])
    profile_hits = {k: 0 for k in truth}
    converged = 0
    widths = {k: [] for k in truth}
    for seed in range(seeds):
        noisy = clean.data + 0.2 * h * np.random.default_rng(seed).normal(size=clean.data.shape)
        seeded = problem.retarget([Target(0.2, 0, "sdf", noisy)])
        result = solve.fit(seeded, max_steps=max_steps)
        converged += result.converged
        inside = {k: abs(result.values[k] - v) <= 1.96 * result.standard_errors[k] for k, v in truth.items()}
        for k in truth:
            hits[k] += inside[k]
            ratios[k].append((result.values[k] - truth[k]) / result.standard_errors[k])
        both += all(inside.values())
        intervals, _ = solve.profile_intervals(seeded, result)
        for k, (lo, hi) in intervals.items():
            profile_hits[k] += lo <= truth[k] <= hi
            widths[k].append((hi - lo) / (2 * 1.96 * result.standard_errors[k]))
        log(f"  seed {seed}: {result.values} standard errors {result.standard_errors} profile {intervals}")
    return {
        "coverage": min(hits.values()) / seeds,
        "coverage_each": {k: v / seeds for k, v in hits.items()},
        "coverage_both": both / seeds,
        "converged_share": converged / seeds,
        "coverage_profile": min(profile_hits.values()) / seeds,
        "coverage_profile_each": {k: v / seeds for k, v in profile_hits.items()},
        "profile_over_wald_width": {k: float(np.median(v)) for k, v in widths.items()},
        "seeds": seeds,
        "noise_cells": 0.2,
        "z_std": {k: float(np.std(v)) for k, v in ratios.items()},
        "z_mean": {k: float(np.mean(v)) for k, v in ratios.items()},
    }


def _run_scene(folder: str, raw: dict):
    """``jaxerode run`` of the scene dict ``raw`` in ``folder``: the parsed scene and the run's folder."""
    from fitting import report
    from jaxerode import _cli as cli
    from jaxerode import scene as sc

    path = os.path.join(folder, "scene.toml")
    with open(path, "w") as f:
        f.write(report.dumps_toml(raw))
    if cli.main(["run", path, "--out", os.path.join(folder, "run")]) != 0:
        raise RuntimeError(f"jaxerode run {path} failed")
    return sc.load_scene(path), os.path.join(folder, "run")


def mesh_target(ndim: int, max_steps: int) -> dict:
    """Recovery from the mesh a run wrote (see the module docstring)."""
    import tempfile

    from fitting import scenes, solve
    from fitting.problem import Problem
    from fitting.targets import Target

    with tempfile.TemporaryDirectory() as folder:
        if ndim == 2:
            truth = {"erosion.k": 0.012, "erosion.tau_c": 0.8}
            raw = scenes.flume(steps=20, k=0.012, tau_c=0.8)
            raw["time"] = {"frames": 2, "frame_dt": 0.1}
            start = {"erosion.k": 0.036, "erosion.tau_c": 0.8 / 3}
        else:
            truth = {"acid.A": 25.0}
            raw = scenes.bath3d(steps=10, A=25.0)
            raw["time"] = {"frames": 2, "frame_dt": 0.1, "dt": 0.02}
            start = {"acid.A": 75.0}
        t0 = time.perf_counter()
        scene, run = _run_scene(folder, raw)
        run_s = time.perf_counter() - t0
        bodies = scene.state.bodies
        g = scene.config.grid
        domain = (tuple(g.origin), tuple(o + n * h for o, n, h in zip(g.origin, g.shape, g.spacing)))
        frame = os.path.join(run, "frames", "frame_00002.npz")
        mesh = (
            os.path.join(run, "contours", "frame_00002.svg")
            if ndim == 2
            else os.path.join(run, "meshes", "metal_00002.obj")
        )
        targets = {
            "mesh": Target.from_file(mesh, 0.2, bodies, 0, bounds=domain),
            "two_sided": Target.from_file(mesh, 0.2, bodies, 0, bounds=domain, mesh_as="surface"),
            "levelset": Target.from_file(frame, None, bodies, 0, body=scene.bodies[0].name),
        }
        if ndim == 3:  # the earlier way: the mesh's distance on the body grid
            targets["mesh_sdf"] = Target.from_file(mesh, 0.2, bodies, 0, mesh_as="sdf")
        row = {"ndim": ndim, "truth": truth, "start": start, "run_s": round(run_s, 1)}
        for name, target in targets.items():
            problem = Problem(scene, start, [target])
            result = solve.fit(problem, max_steps=max_steps)
            rel = max(abs(float(result.values[k]) / v - 1) for k, v in truth.items())
            se = result.standard_errors or {}
            z = max((abs(result.values[k] - v) / se[k] for k, v in truth.items() if se.get(k)), default=None)
            key = "" if name == "mesh" else f"_{name}"
            row.update(
                {
                    f"rel_err{key}": rel,
                    f"converged{key}": result.converged,
                    f"truth_in_se{key}": z,
                    f"iterations{key}": result.iterations,
                    f"wall_s{key}": round(result.wall_s, 1),
                }
            )
            if name == "mesh":
                row["points"] = len(target.data)
                row["reason"] = result.reason[:200]
            log(f"  {ndim}D {name}: rel_err {rel:.2e} converged {result.converged} ({result.wall_s:.0f} s)")
    return row


def fit_3d(steps: int, n: int, cells: int, max_steps: int) -> dict:
    """Erosion k and tau_c from the mesh a 3D run wrote (see the module docstring)."""
    import tempfile

    from fitting import scenes, solve
    from fitting.problem import Problem
    from fitting.targets import Target

    # weaker than the 2D truths: at k = 0.03 the block erodes away within the 200 steps
    truth = {"erosion.k": 0.005, "erosion.tau_c": 1.0}
    raw = scenes.flume3d(steps, n=n)
    raw["bodies"][0]["erosion"].update(k=truth["erosion.k"], tau_c=truth["erosion.tau_c"])
    raw["bodies"][0].update(cells=[cells] * 3, spacing=0.6 / cells)  # a 0.6 m box
    frame_dt = raw["time"]["frame_dt"]
    raw["time"] = {"frames": 1, "frame_dt": frame_dt, "dt": raw["time"]["dt"]}
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        scene, run = _run_scene(folder, raw)
        run_s = time.perf_counter() - t0
        mesh = os.path.join(run, "meshes", "block_00001.obj")
        target = Target.from_file(mesh, frame_dt, scene.state.bodies, 0)
        start = {"erosion.k": 2 * truth["erosion.k"], "erosion.tau_c": 0.5 * truth["erosion.tau_c"]}
        t1 = time.perf_counter()
        problem = Problem(scene, start, [target])
        result = solve.fit(
            problem,
            max_steps=max_steps,
            starts=1,
            log=lambda text: log(f"  {text}"),
            callback=lambda p: log(
                f"  [{p.elapsed_s:.0f} s] iteration {p.iteration} loss {p.loss:.4g} {p.values}"
            ),
        )
        fit_s = time.perf_counter() - t1
    rel = max(abs(float(result.values[k]) / v - 1) for k, v in truth.items())
    return {
        "ndim": 3,
        "fluid_cells": [n] * 3,
        "body_cells": [cells] * 3,
        "steps": steps,
        "substeps": list(problem.plan.substeps),
        "truth": truth,
        "start": start,
        "rel_err": rel,
        "converged": result.converged,
        "reason": result.reason[:200],
        "iterations": result.iterations,
        "run_s": round(run_s, 1),
        "wall_s": round(fit_s, 1),
        "points": len(target.data),
    }


def _gradient_problem(steps: int, size: str):
    """The problem of ``gradient_cost`` (see the module docstring) and its row's description."""
    import numpy as np

    from fitting import scenes
    from fitting.problem import Problem
    from fitting.targets import Target

    if size == "small":
        dt = 0.002
        raw = scenes.flume(steps=steps, dt=dt)
    else:  # the size of fit_3d
        raw = scenes.flume3d(steps, n=48)
        dt = raw["time"]["dt"]
        raw["bodies"][0].update(cells=[64] * 3, spacing=0.6 / 64)
    scene = scenes.parse(raw)
    bodies = scene.state.bodies
    # a target about 0.6 (small) or 1 (3D) body cells inside the start
    shrunk = np.asarray(bodies.phi[0]) + 0.01
    problem = Problem(scene, ["erosion.k", "erosion.tau_c"], [Target(steps * dt, 0, "sdf", shrunk)])
    about = {
        "size": size,
        "steps": steps,
        "dt": dt,
        "grid": list(raw["grid"]["shape"]),
        "body_cells": list(np.shape(bodies.phi[0])),
        "dtype": str(bodies.phi.dtype),
        "checkpoint": problem.checkpoint,
    }
    return problem, about


def gradient_cost(steps: int, repeats: int, size: str = "small") -> dict:
    """Compiled gradient time over compiled forward time, reverse and forward mode, at the small
    size (float64) or the size of ``fit_3d`` (float32, as a user's 3D fit)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    if size not in ("small", "3d"):
        raise ValueError(f"gradient_cost: size must be small or 3d, got {size!r}")
    with jax.enable_x64(size == "small"):
        return _gradient_cost(steps, repeats, size, jax, jnp, np)


def _gradient_cost(steps, repeats, size, jax, jnp, np) -> dict:
    problem, about = _gradient_problem(steps, size)
    if size == "3d":  # a round there takes minutes
        repeats = min(repeats, 2)
    theta = jnp.asarray(problem.theta0())
    n = int(theta.shape[0])
    out = {**about, "n_params": n, "repeats": repeats}
    fns = {
        "forward": jax.jit(problem.loss),
        "rev": jax.jit(jax.grad(problem.loss)),
        "fwd": jax.jit(jax.jacfwd(problem.loss)),
    }
    for name, fn in fns.items():
        t0 = time.perf_counter()
        value = jax.block_until_ready(fn(theta))
        out[f"compile_s_{name}"] = round(time.perf_counter() - t0, 2)
        if not np.all(np.isfinite(np.asarray(value))):
            out["finite"] = False
        log(f"  {name}: compile {out[f'compile_s_{name}']} s")
    # The three take turns, round by round, so that each ratio compares runs on the same host
    # state: this host's speed drifted by a factor of two within an hour (benchmarks/README.md).
    calls = {
        name: functools.partial(lambda fn: jax.block_until_ready(fn(theta)), fn) for name, fn in fns.items()
    }
    times = interleaved(calls, repeats)
    med = {}
    for name, ms in times.items():
        med[name] = statistics.median(ms)
        out[f"ms_{name}"] = round(med[name], 2)
        out[f"ms_{name}_min"] = round(min(ms), 2)
        out[f"ms_{name}_max"] = round(max(ms), 2)
        log(f"  {name}: median {out[f'ms_{name}']} ms")
    out.setdefault("finite", True)
    out["grad_over_forward_rev"] = round(med["rev"] / med["forward"], 3)
    out["grad_over_forward_fwd"] = round(med["fwd"] / med["forward"], 3)
    return out


def _vm_mb(key: str) -> float | None:
    """``VmRSS`` (resident now) or ``VmHWM`` (its high-water mark) of this process (MB), from
    ``/proc/self/status``; None where there is no such file."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _trim_heap() -> None:
    """Return the C heap's free memory to the system (glibc ``malloc_trim``; a no-op elsewhere)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _reset_hwm() -> bool:
    """Reset this process's ``VmHWM`` to its resident size (Linux ``clear_refs``); False where
    that is not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def memory_child(steps: int, chunk: int | None) -> dict:
    """In its own process: one reverse-mode gradient of the SDF loss through ``steps`` 3D steps."""
    jax = _x64()
    import jax.numpy as jnp
    import numpy as np

    from fitting import scenes
    from fitting.problem import Problem, _chunk
    from fitting.targets import Target

    dt = 0.005
    t0 = time.perf_counter()
    scene = scenes.parse(scenes.flume3d(steps, dt=dt))
    shrunk = np.asarray(scene.state.bodies.phi[0]) + 0.005
    problem = Problem(
        scene, ["erosion.k", "erosion.tau_c"], [Target(steps * dt, 0, "sdf", shrunk)], chunk=chunk
    )
    theta = jnp.asarray(problem.theta0())
    grad = jax.jit(jax.grad(problem.loss))
    compiled = grad.lower(theta).compile()
    compile_s = time.perf_counter() - t0
    before = peak_rss_mb()
    resident = _vm_mb("VmRSS")
    # XLA's compilation of the 3D gradient holds gigabytes for a while, and the C heap keeps what
    # it freed. Handing that back and resetting the high-water mark separate the gradient's own
    # peak from the compilation's (a process that loads the executable from the persistent
    # compilation cache never pays the latter).
    _trim_heap()
    trimmed = _vm_mb("VmRSS")
    hwm_reset = _reset_hwm()
    t1 = time.perf_counter()
    g = np.asarray(jax.block_until_ready(compiled(theta)))
    run_s = time.perf_counter() - t1
    grad_peak = _vm_mb("VmHWM") if hwm_reset else None
    return {
        "steps": steps,
        "dt": dt,
        "grid": [64, 64, 64],
        "body_cells": [24, 20, 24],
        "chunk": chunk or _chunk(steps),
        "checkpoint": problem._mode(chunk or _chunk(steps)),
        "dtype": str(theta.dtype),
        "rss_before_grad_mb": round(before, 1),
        "resident_before_grad_mb": None if resident is None else round(resident, 1),
        "resident_after_trim_mb": None if trimmed is None else round(trimmed, 1),
        "grad_peak_rss_mb": None if grad_peak is None else round(grad_peak, 1),
        # getrusage may read the reset high-water mark: the larger of the two is the process's
        "peak_rss_mb": round(max(before, peak_rss_mb()), 1),
        "compile_s": round(compile_s, 1),
        "grad_s": round(run_s, 1),
        "s_per_step": round(run_s / steps, 3),
        "grad": [float(x) for x in g],
        "finite": bool(np.all(np.isfinite(g))),
    }


def long_rollout_memory(steps: int, timeout: float, chunk: int | None) -> dict:
    cmd = [sys.executable, __file__, "--child-memory", str(steps)] + (
        ["--chunk", str(chunk)] if chunk else []
    )
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired as e:
        return {
            "steps": steps,
            "error": f"timed out after {timeout:.0f} s",
            "stderr_tail": (e.stderr or b"")[-300:].decode()
            if isinstance(e.stderr, bytes)
            else str(e.stderr)[-300:],
            "child_peak_rss_mb_so_far": round(
                resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0, 1
            ),
        }
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(TAG)]
    if proc.returncode or not lines:
        return {"steps": steps, "error": proc.stderr[-600:], "returncode": proc.returncode}
    out = json.loads(lines[-1][len(TAG) :])
    out["child_wall_s"] = round(time.perf_counter() - t0, 1)
    if steps >= 1000:
        out["target_mb"] = MEMORY_TARGET_MB
        out["meets_target_with_compile"] = out["peak_rss_mb"] < MEMORY_TARGET_MB
        if out.get("grad_peak_rss_mb") is not None:
            out["meets_target_gradient"] = out["grad_peak_rss_mb"] < MEMORY_TARGET_MB
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick", action="store_true", help="recovery cases and gradient cost only (under 5 minutes)"
    )
    ap.add_argument("--cases", default=None, help=f"comma-separated subset of {', '.join(CASES)}")
    ap.add_argument("--max-steps", type=int, default=30, help="most solver steps per recovery fit")
    ap.add_argument("--grad-steps", type=int, default=200, help="rollout steps of gradient_cost")
    ap.add_argument(
        "--grad-sizes",
        default=None,
        help="sizes of gradient_cost: small (the 2D flume, float64) and/or 3d (fit_3d's, float32); "
        "default small,3d (--quick: small)",
    )
    ap.add_argument("--repeats", type=int, default=None, help="timed runs per function of gradient_cost")
    ap.add_argument("--mem-steps", default="1000", help="comma-separated step counts of long_rollout_memory")
    ap.add_argument("--mem-timeout", type=float, default=3600.0, help="seconds per long_rollout_memory run")
    ap.add_argument("--chunk", type=int, default=None, help="checkpoint interval of long_rollout_memory")
    ap.add_argument("--laws", default="erosion,arrhenius,settling", help="laws of far_start")
    ap.add_argument("--far-truths", type=int, default=3, help="truths per law of far_start (the first N)")
    ap.add_argument("--far-first", type=int, default=0, help="far_start skips this many of those truths")
    ap.add_argument("--seeds", type=int, default=20, help="noise seeds of coverage")
    ap.add_argument("--fit3d-steps", type=int, default=200, help="steps of fit_3d's rollout")
    ap.add_argument("--fit3d-n", type=int, default=48, help="fluid cells per axis of fit_3d")
    ap.add_argument("--fit3d-cells", type=int, default=64, help="body cells per axis of fit_3d")
    ap.add_argument("--child-memory", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_memory:
        print(TAG + json.dumps(memory_child(args.child_memory, args.chunk)), flush=True)
        return 0
    cases = [c.strip() for c in args.cases.split(",")] if args.cases else list(QUICK if args.quick else CASES)
    for c in cases:
        if c not in CASES:
            ap.error(f"unknown case {c!r}; cases: {', '.join(CASES)}")
    repeats = args.repeats or (3 if args.quick else 7)
    info = machine()
    _watch_compiles()
    failed = 0
    t_all = time.perf_counter()
    for case in cases:
        if case == "long_rollout_memory":
            runs = [int(s) for s in args.mem_steps.split(",")]
        elif case == "far_start":
            runs = [x.strip() for x in args.laws.split(",")]
        elif case == "mesh_target":
            runs = [2, 3]
        elif case == "gradient_cost":
            runs = [
                x.strip() for x in (args.grad_sizes or ("small" if args.quick else "small,3d")).split(",")
            ]
        else:
            runs = [None]
        for steps in runs:
            what = {"far_start": f" {steps}", "mesh_target": f" {steps}D", "gradient_cost": f" {steps}"}
            what = what.get(case, f" {steps} steps")
            log(f"[fitting bench] {case}{'' if steps is None else what} ...")
            row = {"case": case, "load_avg_1min_before": load_avg()}
            t0 = time.perf_counter()
            _compile_times.update(dict.fromkeys(_compile_times, 0.0))
            try:
                if case in ("erosion", "arrhenius", "settling"):
                    row.update(recovery(case, args.max_steps))
                elif case == "gradient_cost":
                    row.update(gradient_cost(args.grad_steps, repeats, steps))
                elif case == "far_start":
                    row.update(far_start(steps, args.max_steps, args.far_truths, args.far_first))
                elif case == "coverage":
                    row.update(coverage(args.seeds, args.max_steps))
                elif case == "mesh_target":
                    row.update(mesh_target(steps, args.max_steps))
                elif case == "fit_3d":
                    row.update(fit_3d(args.fit3d_steps, args.fit3d_n, args.fit3d_cells, args.max_steps))
                else:
                    row.update(long_rollout_memory(steps, args.mem_timeout, args.chunk))
            except Exception as e:  # report and go on with the other cases
                row["error"] = f"{type(e).__name__}: {e}"[:600]
            if "error" in row:
                failed += 1
            row["case_wall_s"] = round(time.perf_counter() - t0, 1)
            if case != "long_rollout_memory":  # its child process compiles; it reports compile_s
                row.update({k: round(v, 1) for k, v in _compile_times.items()})
            row["load_avg_1min_after"] = load_avg()
            if case != "long_rollout_memory":
                row["peak_rss_mb"] = peak_rss_mb()  # this process so far
            emit(row, info)
            log(f"  done in {row['case_wall_s']} s")
    log(f"[fitting bench] all done in {time.perf_counter() - t_all:.0f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
