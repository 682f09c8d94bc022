"""The outer loop of a scene: frames of adaptive substeps, with their checks and progress.

Plain Python around one jitted function; nothing here is differentiated (use ``jaxerode.rollout``
for that). Per output frame of ``frame_dt`` seconds the loop picks the number of substeps from the
stability bounds of :mod:`jaxerode.timestep` (the rule ``fitting`` repeats) and takes them in a
single call whose step count is a traced argument (``lax.fori_loop``), so a change of ``n`` never
recompiles. What it writes is :mod:`jaxerode.outputs`'.
"""

from __future__ import annotations

import math
import os
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _topology as topology
from . import _world as world
from .outputs import CHECKPOINT, OutputFolder, frame_record
from .scene import Scene, check_time
from .timestep import (
    _fluid_substeps,
    check_fixed_dt,
    _phenomena,
    advance,
    levelset_limit,
    levelset_rates,
    retry_substeps,
    speed_bound,
    substeps,
    surface_speeds,
)


class SimulationError(RuntimeError):
    """A run that went unstable: a NaN or infinity in a field, or a CFL number past the limit.

    Attributes:
        field: the field that failed (``velocity``, ``pressure``, a scalar name or ``bodies``).
        step: the step at which it failed (counting from 0, like ``State.step`` before the step).
    """

    def __init__(self, message: str, field: str, step: int):
        super().__init__(message)
        self.field = field
        self.step = step


class _Progress:
    """One status line on stderr, redrawn with a carriage return."""

    def __init__(self, total: int, enabled: bool, stream=None):
        self.total, self.enabled = total, enabled
        self.stream = stream or sys.stderr
        self.width = 0

    def show(self, text: str) -> None:
        if not self.enabled:
            return
        self.stream.write("\r" + text.ljust(self.width))
        self.stream.flush()
        self.width = max(self.width, len(text))

    def frame(self, k, t, steps, ms_per_step, eta_s) -> None:
        filled = int(20 * k / max(self.total, 1))
        eta = f"{int(eta_s) // 60}:{int(eta_s) % 60:02d}" if math.isfinite(eta_s) else "?"
        self.show(
            f"frame {k:>{len(str(self.total))}}/{self.total} [{'#' * filled}{'.' * (20 - filled)}] "
            f"t={t:.3f} s  steps {steps}  {ms_per_step:.1f} ms/step  ETA {eta}"
        )

    def warn(self, text: str) -> None:
        """A line of its own above the status line (shown even when progress is off)."""
        self.stream.write(("\r" + " " * self.width + "\r" if self.width else "") + f"warning: {text}\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.width:
            self.stream.write("\n")
            self.stream.flush()
            self.width = 0


def _nan_error(host: world.State, scene: Scene, frame: int, t0: float, step0: int, dt: float):
    """The SimulationError for the field that first went non-finite, or None."""
    names = world.field_names(scene.config)
    steps = np.asarray(host.nan_step)
    bad = [(int(s), i) for i, s in enumerate(steps) if s >= 0]
    if not bad:
        return None
    first = min(s for s, _ in bad)
    # On a tie a scalar is the likelier cause: within a step the fields drive the buoyancy, which
    # drives the velocity, which drives the pressure.
    order = list(range(2, len(names))) + [0, 1]
    hits = [names[i] for i in order if steps[i] == first]
    also = f" (also {', '.join(hits[1:])} in that step)" if len(hits) > 1 else ""
    t = t0 + (first - step0 + 1) * dt
    return SimulationError(
        f"field {hits[0]!r} became NaN or infinite at step {first} (frame {frame}, t = {t:.4g} s){also}",
        hits[0],
        first,
    )


def _motion_text(scene: Scene, info, slot: int, state: world.State) -> tuple[str, str]:
    """What moves a body's surface, for messages: ``("bodies[0].speed = -3", "the speed")``, or with
    erosion or deposition the fastest surface speed they give on ``state`` and the constant to lower."""
    path = info.path if info is not None else f"slot {slot}"
    speed = float(np.asarray(scene.params.body_speed)[slot])
    erodes = info is not None and info.erodes
    ground = info is not None and info.ground and _phenomena(scene.config)
    reacts = info is not None and info.reacts and scene.config.acid is not None
    if not (erodes or ground or reacts):
        return f"{path}.speed = {speed:g}", "the speed"
    causes = ([f"{path}.speed = {speed:g}"] if speed else []) + [f"{path}.erosion"] * erodes
    causes += ["deposition on it (ground = true)"] * ground + [f"{path}.acid"] * reacts
    top = float(surface_speeds(scene.config, scene.params, state)[slot])
    if erodes:
        lower = f"{path}.erosion.k"
    elif reacts:
        lower = f"{path}.acid.A"
    else:
        lower = "the sediment's settling speed (sediment.radius)"
    return f"{' and '.join(causes)}: surface speed up to {top:.3g}", lower


def _failing_step(state: world.State, params: world.Params, at: int, limit, config: world.Config):
    """What step ``at`` (counting from ``state.step``) moved the surfaces with: the bodies at its
    start and the flow and suspension at its end (erosion and deposition read those), recomputed
    (``limit`` as the frame loop passes it, so nothing recompiles)."""
    one = jnp.asarray(1, jnp.int32)
    before = advance(state, params, jnp.asarray(at - int(state.step), jnp.int32), limit, config=config)[0]
    after = advance(before, params, one, limit, config=config)[0]
    return eqx.tree_at(lambda s: s.bodies, after, before.bodies)


def _levelset_error(
    scene: Scene, frame: int, step: int, peak, dt, needed=None, state: world.State | None = None
) -> SimulationError:
    """The SimulationError for a body surface past its level-set CFL bound (``peak`` at ``dt``), or
    one whose bound needs ``needed`` steps per frame, more than ``time.max_substeps``. ``state``
    (default the initial one) is where the surface speeds are measured to find the body."""
    settings = scene.config.bodies
    state = scene.state if state is None else state
    rates = levelset_rates(scene.config, scene.params, state)
    slot = int(np.argmax(rates))
    info = next((b for b in scene.bodies if b.slot == slot), None)
    name = info.name if info is not None else f"slot {slot}"
    what, lower = _motion_text(scene, info, slot, state)
    if needed is not None:
        return SimulationError(
            f"body {name!r} moves its surface too fast at step {step} (frame {frame}): {what} "
            f"needs {needed} steps per frame to keep its level-set CFL number within "
            f"solids.cfl = {settings.cfl:g} with solids.max_substeps = {settings.max_substeps}, over "
            f"time.max_substeps = {scene.max_substeps}; lower {lower}, or raise solids.max_substeps",
            "bodies",
            step,
        )
    return SimulationError(
        f"body {name!r} is moving its surface too fast at step {step} (frame {frame}): level-set CFL "
        f"number {peak:.3g} is over solids.cfl = {settings.cfl:g} with solids.max_substeps = "
        f"{settings.max_substeps} ({what} at dt = {dt:.4g}); lower {lower} or "
        "time.dt, or raise solids.max_substeps",
        "bodies",
        step,
    )


def run(
    scene: Scene,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    frames: int | None = None,
) -> dict:
    """Simulate ``scene`` and write its frames, previews, checkpoint and summary under ``out_dir``.

    Args:
        scene: a scene from :func:`jaxerode.scene.load_scene`.
        out_dir: output folder (created). An earlier run's outputs of the same scene are replaced
            (kept, with ``resume``); another scene's are refused unless ``overwrite``.
        resume: continue from ``out_dir/checkpoint.npz`` (the last complete frame) when it exists.
        overwrite: replace another scene's outputs in ``out_dir``.
        progress: draw a progress line on stderr (and warnings, such as an unconverged solve).
        frames: simulate up to this many frames instead of ``scene.frames``.

    Returns the summary (also written to ``out_dir/summary.json``, on failure too, with
    ``status = "failed"`` or ``"interrupted"`` and the error).

    Raises:
        SimulationError: a field went NaN or infinite, or the CFL number passed ``time.max_cfl``,
            or a frame needed more than ``time.max_substeps`` steps, or a body's level-set CFL
            number passed ``solids.cfl``.
        SceneError: ``resume`` found a checkpoint of a different scene.
        OutputError: another run holds ``out_dir``'s lock, or it holds another scene's outputs.
    """
    wall0 = time.perf_counter()
    total = scene.frames if frames is None else int(frames)
    if total < 1:
        raise ValueError(f"run: frames must be >= 1, got {frames!r}")
    if total != scene.frames:  # the scene file checked its own time.frames, not this count
        check_time(scene.source, total, scene.frame_dt, scene.dt, scene.max_substeps)
    resuming = resume and os.path.exists(os.path.join(os.fspath(out_dir), CHECKPOINT))
    if scene.dt is not None and not resuming:  # parse_scene checked it, but a Scene may be assembled by hand
        c = scene.config
        check_fixed_dt(scene.source, scene.dt, scene.frame_dt, c, scene.state, scene.params, scene.bodies)
    folder = OutputFolder(scene, out_dir, resume=resume, overwrite=overwrite)
    with folder:
        return _run(scene, folder, total, progress, wall0)


def _relayout(scene: Scene, splits: list) -> Scene:
    """``scene`` with the bodies of the recorded splits laid out (capacity, constants, names)."""
    for r in splits:
        scene = topology.layout(scene, topology.Split.from_record(r))
    return scene


def _run(scene: Scene, folder: OutputFolder, total: int, progress: bool, wall0: float) -> dict:
    loaded = folder.load_checkpoint(_relayout) if folder.resume else None
    scene = folder.scene
    config, params = scene.config, scene.params
    dtype = scene.state.pressure.dtype

    state, done, records, resumed_from = scene.state, 0, [], None
    if loaded is not None:
        state, done, records = loaded
        resumed_from = done
    else:
        host = jax.device_get(state)
        records.append(frame_record(host, scene, 0, 0, 0.0, 0.0))
        folder.write_frame(host, 0)
        folder.save_checkpoint(state, 0, records)

    summary = {
        "scene": scene.name,
        "description": scene.description,
        "source": scene.source,
        "fingerprint": scene.fingerprint,
        "status": "running",
        "grid": {
            "shape": list(config.grid.shape),
            "spacing": list(config.grid.spacing),
            "origin": list(config.grid.origin),
            "periodic": list(config.grid.periodic),
        },
        "fields": list(config.scalar_names),
        "frames": max(total, done),
        "frame_dt": scene.frame_dt,
        "dt": scene.dt,
        "resumed_from": resumed_from,
        "warnings": [],
    }

    def body_list():
        return [
            {
                "name": b.name,
                "slot": b.slot,
                "cells": list(b.cells),
                "speed": b.speed,
                "kind": b.kind,
                **({"parent": b.parent} if b.parent else {}),
            }
            for b in folder.scene.bodies
        ]

    if scene.bodies:
        summary["bodies"] = body_list()
        summary["mass_properties"] = scene.output.mass_properties
    if scene.split is not None:
        summary["splits"] = list(folder.splits)
    limit = jnp.asarray(scene.max_cfl, dtype)
    bar = _Progress(total, progress)
    steps_run, step_time, compile_time = 0, 0.0, 0.0

    def finish(status, error=None):
        host_step = int(records[-1]["step"]) if records else 0
        summary["files"] = [os.path.relpath(p, folder.path) for p in folder.finish()]
        if folder.scene.bodies:
            summary["bodies"] = body_list()
        summary.update(
            status=status,
            error=error,
            total_steps=host_step,
            steps_this_run=steps_run,
            wall_time_s=time.perf_counter() - wall0,
            compile_time_s=compile_time,
            step_time_s=step_time,
            ms_per_step=1e3 * step_time / steps_run if steps_run else None,
            per_frame=records,
        )
        folder.write_summary(summary)
        return summary

    def warn_unconverged(k, before, after, host):
        """One warning per kind of solve, the first frame it happens in."""
        for i, (what, key) in enumerate(
            (("pressure", "fluid.pressure.max_iterations"), ("viscosity or diffusion", None))
        ):
            if after[i] > before[i] and not any(w["solve"] == what for w in summary["warnings"]):
                cap = (
                    f"{key} = {config.pressure.max_iterations}"
                    if key
                    else f"its iteration cap ({config.diffusion_max_iterations})"
                )
                res = f" (relative residual {float(host.pressure_residual):.3g})" if i == 0 else ""
                text = (
                    f"frame {k}: the {what} solve stopped at {cap} short of its tolerance in "
                    f"{after[i] - before[i]} step(s){res}; raise the cap or loosen the tolerance"
                )
                summary["warnings"].append({"frame": k, "solve": what, "message": text})
                bar.warn(text)

    try:
        if done < total:
            # Compile once up front (zero steps) so the timings below are of stepping alone.
            bar.show("compiling...")
            t0 = time.perf_counter()
            jax.block_until_ready(advance(state, params, jnp.asarray(0, jnp.int32), limit, config=config))
            compile_time = time.perf_counter() - t0
        frame_wall = []
        for k in range(done + 1, total + 1):
            f0 = time.perf_counter()
            speed = speed_bound(config, state, params)
            if not math.isfinite(speed):
                step = int(state.step)
                raise SimulationError(
                    f"field 'velocity' is NaN or infinite at step {step} (frame {k})", "velocity", step
                )
            n = substeps(scene, speed, state)
            if (
                n > scene.max_substeps
                and scene.dt is None
                and _fluid_substeps(scene, speed) <= scene.max_substeps
            ):
                raise _levelset_error(scene, k, int(state.step), None, None, n, state)
            if n > scene.max_substeps:
                raise SimulationError(
                    f"field 'velocity' is blowing up at step {int(state.step)} (frame {k}): max speed "
                    f"{speed:.3g} needs {n} substeps per frame, over time.max_substeps = "
                    f"{scene.max_substeps}",
                    "velocity",
                    int(state.step),
                )
            t0_frame, step0 = (k - 1) * scene.frame_dt, int(state.step)
            while True:
                dt = scene.dt if scene.dt is not None else scene.frame_dt / n
                # Each frame starts at exactly (k - 1) frame_dt: no round-off drift over long runs.
                state = eqx.tree_at(
                    lambda s: (s.dt, s.t), state, (jnp.asarray(dt, dtype), jnp.asarray(t0_frame, dtype))
                )
                s0 = time.perf_counter()
                new, peak, first, ls_peak, ls_first = advance(
                    state, params, jnp.asarray(n, jnp.int32), limit, config=config
                )
                host = jax.device_get(new)
                step_time += time.perf_counter() - s0
                steps_run += n
                ls_over = int(ls_first) >= 0 or (
                    host.levelset_cfl is not None and float(host.levelset_cfl) > levelset_limit(config)
                )
                over = max(float(peak) if int(first) >= 0 else 0.0, math.inf if ls_over else 0.0)
                again = retry_substeps(scene, n, over)
                if again is None or _nan_error(host, scene, k, t0_frame, step0, dt) is not None:
                    break
                n = again  # the flow outgrew the frame's bound: take the frame again, finer
            err = _nan_error(host, scene, k, t0_frame, step0, dt)
            if err is not None:
                raise err
            if int(first) >= 0:
                raise SimulationError(
                    f"field 'velocity' is unstable at step {int(first)} (frame {k}): CFL number "
                    f"{float(peak):.3g} is over time.max_cfl = {scene.max_cfl:g}",
                    "velocity",
                    int(first),
                )
            # The level-set CFL number every substep reached (the step takes up to
            # solids.max_substeps level-set substeps itself; past that bound the surface is wrong).
            ls_bad = host.levelset_cfl is not None and float(host.levelset_cfl) > levelset_limit(config)
            if int(ls_first) >= 0 or ls_bad:
                at = int(ls_first) if int(ls_first) >= 0 else int(host.step) - 1
                peak_ls = max(float(ls_peak), float(host.levelset_cfl))
                raise _levelset_error(
                    scene, k, at, peak_ls, dt, None, _failing_step(state, params, at, limit, config)
                )
            warn_unconverged(k, np.asarray(state.unconverged), np.asarray(host.unconverged), host)
            state = new
            if scene.split is not None and k % scene.split.every == 0:
                split_scene, split_state, events = topology.split_bodies(scene, state, k)
                if events:
                    scene, state = split_scene, split_state
                    config, params = scene.config, scene.params
                    folder.scene = scene
                    host = jax.device_get(state)
                    for e in events:
                        folder.splits.append(e.record())
                        pieces = ", ".join(f"{n} ({m:.4g})" for n, _, m in e.pieces)
                        lost = f"; {e.removed:.3g} removed in small pieces" if e.removed else ""
                        bar.warn(f"frame {k}: body {e.parent!r} split into {pieces}{lost}")
                    summary["splits"] = list(folder.splits)
            records.append(frame_record(host, scene, k, n, dt, float(peak), float(ls_peak)))
            if k % scene.output.every == 0 or k == total:
                folder.write_frame(host, k)
            folder.save_checkpoint(host, k, records)
            frame_wall.append(time.perf_counter() - f0)
            eta = (total - k) * sum(frame_wall) / len(frame_wall)
            bar.frame(k, float(host.t), int(host.step), 1e3 * step_time / steps_run, eta)
        bar.close()
    except BaseException as e:
        bar.close()
        status = "interrupted" if isinstance(e, KeyboardInterrupt) else "failed"
        try:
            finish(status, " ".join(str(e).split()) or type(e).__name__)
        except Exception:  # the disk that failed the run may fail the summary too: keep the first error
            pass
        raise
    return finish("complete")
