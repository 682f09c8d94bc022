"""Stability is physics: the time-step bounds of a scene and the substep plan that ``jaxerode run``
and ``fitting`` share.

Per output frame of ``frame_dt`` seconds, a run takes ``n`` equal steps, ``n`` chosen on the state
at the frame's start: ``n = max(1, ceil(frame_dt * speed / (cfl * min_dx)))`` for the fastest speed
in the scene (flow, inflows, moving walls and solids, Stokes settling), raised so that every
moving body surface keeps its level-set CFL number within ``solids.cfl`` (equation 2 with
``solids.max_substeps`` TVD-RK3 substeps per step), or ``frame_dt / time.dt`` for a fixed step.
:func:`plan` records those counts frame by frame (a :class:`Plan`), and :class:`Schedule` lays them
out step by step for :func:`jaxerode.rollout`, so that a fit's rollout repeats a run's steps
exactly. Everything here runs on the host and is never differentiated; :func:`advance` is the
jitted kernel that takes ``n`` steps with a traced count, so a change of ``n`` never recompiles.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import laws, levelset, rigid, _world as world
from ._errors import SceneError
from ._phenomena import sediment as sediment_law


def _extent(ob) -> float:
    """Distance from an obstacle's centre to its farthest surface point (length)."""
    if ob.shape == "sphere":
        return ob.size[0]
    return math.hypot(*ob.size)


def _body_extents(b) -> np.ndarray:
    """Per slot of a host Bodies: the farthest world distance of its grid's box from its frame origin."""
    ext = np.asarray(b.shape, np.float64) * np.asarray(b.spacing, np.float64)  # (capacity, d)
    lo = np.asarray(b.origin, np.float64)
    far = np.maximum(np.abs(lo), np.abs(lo + ext))  # per axis, the farther face
    return np.sqrt(np.sum(far * far, axis=1)) * np.asarray(b.frame.scale, np.float64)


def settling_bound(config: world.Config, params: world.Params | None) -> float:
    """The Stokes settling speed of the suspended sediment (length/s; equation 10 at c = 0, the
    fastest, since hindering only slows it), or 0 without ``Config.sediment``."""
    if config.sediment is None or params is None or params.sediment is None:
        return 0.0
    g = jnp.asarray(params.gravity)
    return abs(float(sediment_law.settling_speed(jnp.zeros((), g.dtype), g, params.sediment, "paper")))


def speed_bound(
    config: world.Config, state: world.State | None = None, params: world.Params | None = None
) -> float:
    """The fastest speed in the scene (length/s): the inflow speeds, the moving walls, the
    obstacles' and bodies' rigid motion (``|v| + |omega| * (extent + dx)``, the faces near the
    surface that take the solid's velocity), given a state its largest velocity component, and
    given params the sediment's Stokes settling speed (its explicit flux is stable for
    ``u_s dt / dx <= 1``, so it shares the fluid's CFL bound)."""
    s = settling_bound(config, params)
    for pair in config.boundaries:
        for side in pair:
            if side.kind == "inflow":
                s = max(s, abs(side.speed))
            elif side.kind == "wall" and side.velocity is not None:
                s = max(s, math.hypot(*side.velocity))
    h = config.grid.min_spacing
    for ob in config.obstacles:
        w = ob.angular_velocity
        w = abs(w) if isinstance(w, float) else math.hypot(*w)
        s = max(s, math.hypot(*ob.velocity) + w * (_extent(ob) + h))
    if state is not None and state.bodies is not None:
        b = jax.device_get(state.bodies)
        v = np.linalg.norm(np.asarray(b.velocity, np.float64), axis=1)
        w = np.linalg.norm(np.asarray(b.angular_velocity, np.float64), axis=1)
        rigid = np.where(np.asarray(b.active), v + w * (_body_extents(b) + h), 0.0)
        s = max(s, float(rigid.max(initial=0.0)))
    if state is not None:
        s = max(s, float(world.max_speed(state.u)))
    return s


def rigid_dt(config: world.Config, params: world.Params | None) -> float:
    """The longest fluid step (s) at which the rigid substeps resolve the contacts: ``substeps *
    timeconst / 4`` (:data:`jaxerode.rigid.STABLE_PER_TIMECONST`); infinite without
    ``Config.rigid``."""
    if config.rigid is None or params is None or params.rigid is None:
        return math.inf
    tau = float(params.rigid.timeconst)
    return config.rigid.substeps * tau / rigid.STABLE_PER_TIMECONST


def _phenomena(config: world.Config) -> bool:
    """Whether a surface law other than the bodies' own constant speeds acts (erosion,
    deposition, acid, a registered law): the surface speeds then come from the state."""
    return any(law.moves() and not isinstance(law, laws.SetSpeed) for law in laws.surface_laws(config))


@functools.partial(jax.jit, static_argnames=("config",))
def _surface_motion(state, params, config):
    """Per slot, the level-set rate ``max over cells of sum_a (|s| + |v_a|) / h_a`` (1/time, local
    units) and the fastest surface speed ``max |s| + |v|`` (world length/time) of the normal speed
    ``s`` and the surface velocity ``v`` that every surface law (:func:`jaxerode.laws.bound_motion`)
    gives on ``state``, as the step evaluates them."""
    bodies = state.bodies
    d, dtype = config.grid.ndim, bodies.phi.dtype
    pad = (1,) * d
    surface = laws.Surface(bodies, state.u, state.scalars, params, config, state.dt, state.bubbles)
    speed, vel = laws.bound_motion(surface)
    speed = jnp.zeros(bodies.phi.shape, dtype) if speed is None else jnp.broadcast_to(speed, bodies.phi.shape)
    live = bodies.active.reshape((-1,) + pad)
    speed = jnp.where(live, speed, 0.0)
    scale = bodies.frame.scale.reshape((-1,) + pad)
    top = jnp.abs(speed)
    if vel is not None:
        vel = jnp.where(live[:, None], vel, 0.0)
        top = top + jnp.sqrt(jnp.sum(vel * vel, axis=1))
        rates = jax.vmap(lambda s, v, h: levelset.cfl_rate(h, s, v, dtype))(
            speed / scale, vel / scale[:, None], bodies.spacing
        )
    else:
        rates = jax.vmap(lambda s, h: levelset.cfl_rate(h, s, None, dtype))(speed / scale, bodies.spacing)
    return rates, jnp.max(top.reshape(top.shape[0], -1), axis=1)


def _moving_bodies(config: world.Config, state: world.State):
    """``(bodies on the host, None)`` where the bodies' surfaces can move, else ``(None, zeros)``
    with one zero per body slot (none without bodies): what the speed and rate bounds return."""
    if config.bodies is None or state.bodies is None:
        return None, np.zeros(0)
    b = jax.device_get(state.bodies)
    if not config.moves_surfaces:
        return None, np.zeros(b.capacity)
    return b, None


def surface_speeds(config: world.Config, params: world.Params, state: world.State) -> np.ndarray:
    """Per body slot, the fastest speed of its surface (world length/time) on ``state``: its
    ``speed`` plus, with erosion or deposition, what the flow and the suspension give it now."""
    b, still = _moving_bodies(config, state)
    if b is None:
        return still
    if _phenomena(config):
        return np.asarray(_surface_motion(state, params, config=config)[1], np.float64)
    return np.where(np.asarray(b.active), np.abs(np.asarray(params.body_speed, np.float64)), 0.0)


def levelset_rates(config: world.Config, params: world.Params, state: world.State) -> np.ndarray:
    """Per body slot, ``|speed| / scale * sum_a 1 / h_a`` (1/time): a fluid step ``dt`` moves the
    body's surface with level-set CFL number ``dt * rate / substeps`` (equation 2 with TVD-RK3
    substeps, see :func:`jaxerode.bodies.advance_surfaces`). With erosion or deposition the speed
    is the one the flow and the suspension of ``state`` give (equations 8 and 11), cell by cell.
    Zeros when the surfaces do not move."""
    b, still = _moving_bodies(config, state)
    if b is None:
        return still
    if _phenomena(config):
        rates = np.asarray(_surface_motion(state, params, config=config)[0], np.float64)
        return np.where(np.asarray(b.active), rates, 0.0)
    speed = np.abs(np.asarray(params.body_speed, np.float64))
    rate = (
        speed
        / np.asarray(b.frame.scale, np.float64)
        * np.sum(1.0 / np.asarray(b.spacing, np.float64), axis=1)
    )
    return np.where(np.asarray(b.active), rate, 0.0)


def substeps(
    scene, speed: float, state: world.State | None = None, params: world.Params | None = None
) -> int:
    """Steps for one frame of ``scene`` (a :class:`jaxerode.scene.Scene`) so that ``dt * speed /
    min_dx <= cfl`` and every moving body surface stays within its level-set bound ``dt * rate /
    solids.max_substeps <= solids.cfl`` (see :func:`levelset_rates`, evaluated on ``state`` and
    ``params``, by default the scene's initial state and its constants); ``frame_dt / dt`` for a
    fixed dt."""
    if scene.dt is not None:
        return round(scene.frame_dt / scene.dt)
    return _stable_substeps(scene, speed, state, params, scene.cfl)


def _stable_substeps(scene, speed, state, params, cfl) -> int:
    """The fewest steps per frame that keep the fluid's CFL number within ``cfl`` at ``speed`` and
    the bodies' level-set CFL numbers within ``solids.cfl``."""
    n = _fluid_substeps(scene, speed, cfl)
    bound = rigid_dt(scene.config, scene.params if params is None else params)
    if math.isfinite(bound):
        n = max(n, math.ceil(scene.frame_dt / bound * (1 - 1e-9)))
    settings = scene.config.bodies
    if settings is not None and scene.config.moves_surfaces:
        state = scene.state if state is None else state
        params = scene.params if params is None else params
        rate = float(levelset_rates(scene.config, params, state).max(initial=0.0))
        if not math.isfinite(rate):
            raise FloatingPointError("the bodies' surface speeds are NaN or infinite")
        n = max(n, math.ceil(scene.frame_dt * rate / (settings.cfl * settings.max_substeps)))
    return n


def _fluid_substeps(scene, speed: float, cfl: float | None = None) -> int:
    h = scene.config.grid.min_spacing
    return max(1, math.ceil(scene.frame_dt * speed / ((scene.cfl if cfl is None else cfl) * h)))


# Level-set CFL numbers up to this factor over solids.cfl are round-off (float32 on the device).
LEVELSET_SLACK = 1.0 + 1e-4


def levelset_limit(config: world.Config) -> float:
    """The largest level-set CFL number a step may reach (``solids.cfl`` up to round-off)."""
    return config.bodies.cfl * LEVELSET_SLACK if config.bodies is not None else 0.0


@functools.partial(jax.jit, static_argnames=("config",))
def advance(state, params, n, limit, config):
    """The host loop's kernel: ``n`` (traced) steps; also returns the largest step CFL number, the first step above
    ``limit``, and the same two for the bodies' level-set CFL number against ``solids.cfl``."""
    ls_limit = levelset_limit(config)

    def body(_, carry):
        s, peak, first, lpeak, lfirst = carry
        s = world.step(s, params, config)
        first = jnp.where((first < 0) & (s.cfl > limit), s.step - 1, first)
        if s.levelset_cfl is not None:
            lc = s.levelset_cfl
            lfirst = jnp.where((lfirst < 0) & (lc > ls_limit), s.step - 1, lfirst)
            lpeak = jnp.maximum(lpeak, lc)
        return s, jnp.maximum(peak, s.cfl), first, lpeak, lfirst

    zero, none = jnp.zeros((), state.cfl.dtype), jnp.asarray(-1, jnp.int32)
    return jax.lax.fori_loop(0, n, body, (state, zero, none, zero, none))


def check_fixed_dt(
    source: str,
    dt: float,
    frame_dt: float,
    config: world.Config,
    state: world.State,
    params: world.Params | None = None,
    bodies: tuple = (),
) -> None:
    """Raise :class:`SceneError` (naming ``time.dt``) unless the fixed step ``dt`` (s) divides
    ``frame_dt`` (s) and meets ``dt * speed / min_spacing <= cfl`` for the speeds known in ``state``
    and the scene (velocity, inflows, moving walls, obstacles, bodies' rigid motion), and, given
    ``params`` with moving body surfaces, the level-set bound ``dt * |speed| * sum(1 / h) /
    solids.max_substeps <= solids.cfl`` of every body (``bodies``, the scene's
    :class:`~jaxerode.scene.BodyInfo`, names them)."""

    def fail(message):
        raise SceneError(f"{source}: time.dt = {float(dt)!r}: {message}")

    n = round(frame_dt / dt)
    if n < 1 or abs(n * dt - frame_dt) > 1e-6 * frame_dt:
        fail(
            f"must divide time.frame_dt = {frame_dt:g} a whole number of times "
            f"(frame_dt / dt = {frame_dt / dt:.6g})",
        )
    speed = speed_bound(config, state, params)
    h = config.grid.min_spacing
    c = dt * speed / h
    if c > config.cfl:
        fail(
            f"CFL number dt * {speed:g} (max speed) / {h:g} (min spacing) = {c:.3g} "
            f"exceeds time.cfl = {config.cfl:g}",
        )
    bound = rigid_dt(config, params)
    if dt > bound * (1 + 1e-9):
        fail(
            f"the contacts need dt <= rigid.substeps * rigid.timeconst / {rigid.STABLE_PER_TIMECONST} "
            f"= {bound:.4g}; lower time.dt, or raise rigid.substeps or rigid.timeconst",
        )
    settings = config.bodies
    if params is None or settings is None or not settings.move_surfaces:
        return
    rates = levelset_rates(config, params, state)
    named = [(b.name, b.slot, b.path) for b in bodies] or [
        (f"slot {i}", i, f"slot {i}") for i in range(len(rates))
    ]
    for name, slot, path in named:
        c = dt * rates[slot] / settings.max_substeps
        if c > settings.cfl:
            fail(
                f"body {name!r} ({path}.speed = {float(params.body_speed[slot]):g}) needs level-set CFL "
                f"number dt * |speed| * sum(1/h) / solids.max_substeps = {c:.3g}, over solids.cfl = "
                f"{settings.cfl:g}; lower time.dt or the speed, or raise solids.max_substeps",
            )


# ---------------------------------------------------------------------------------------------
# The plan: steps per frame, shared by ``jaxerode run`` and ``fitting``.


@dataclasses.dataclass(frozen=True)
class Plan:
    """How many equal steps each frame takes (host data, hashable).

    Attributes:
        frame_dt: simulated time per frame (s).
        substeps: per frame, its number of steps; frame ``k`` (from 1) takes steps of
            ``frame_dt / substeps[k - 1]`` seconds from ``t = (k - 1) frame_dt``.
    """

    frame_dt: float
    substeps: tuple[int, ...]

    @property
    def frames(self) -> int:
        return len(self.substeps)

    def steps(self, frames: int | None = None) -> int:
        """Steps taken by the end of frame ``frames`` (default: all of them)."""
        return sum(self.substeps[: self.frames if frames is None else frames])

    def schedule(self, first: int, last: int, capacity: int | None = None, dtype=None) -> Schedule:
        """The steps of frames ``first + 1 .. last`` as a :class:`Schedule` of ``capacity`` entries
        (default: exactly those steps); entries past them are inactive (no step)."""
        dts, ts, starts = [], [], []
        for k in range(first + 1, last + 1):
            n = self.substeps[k - 1]
            dts += [self.frame_dt / n] * n
            ts += [(k - 1) * self.frame_dt] + [0.0] * (n - 1)
            starts += [True] + [False] * (n - 1)
        used = len(dts)
        capacity = used if capacity is None else int(capacity)
        if capacity < used:
            raise ValueError(f"Plan.schedule: {used} steps do not fit a capacity of {capacity}")
        pad = capacity - used
        dtype = jnp.result_type(float) if dtype is None else dtype
        last_dt = dts[-1] if dts else self.frame_dt
        return Schedule(
            jnp.asarray(dts + [last_dt] * pad, dtype),
            jnp.asarray(ts + [0.0] * pad, dtype),
            jnp.asarray(starts + [False] * pad),
            jnp.asarray([True] * used + [False] * pad),
        )


class Schedule(eqx.Module):
    """One entry per step for :func:`jaxerode.rollout`: the step's ``dt`` (s), whether it starts a
    frame (and then the frame's start time ``t``, s, which the state takes as a run sets it, so that
    no round-off accumulates over frames), and whether it is taken at all (a schedule is padded
    with inactive entries so that plans of other step counts share one compiled rollout)."""

    dt: Float[Array, " n"]
    t: Float[Array, " n"]
    start: Bool[Array, " n"]
    active: Bool[Array, " n"]
    # For a batch of schedules under ``jax.vmap``: whether any member takes the step, left
    # unbatched, so that the entries no member takes are skipped (a cond on a batched
    # ``active`` alone becomes a select, which computes every padding step).
    any_active: Bool[Array, " n"] | None = None

    def __len__(self) -> int:
        return int(self.dt.shape[-1])

    def enter(self, state: world.State) -> world.State:
        """``state`` ready for this entry's step (one entry, under ``lax.scan``)."""
        t = jnp.where(self.start, self.t.astype(state.t.dtype), state.t)
        return eqx.tree_at(lambda s: (s.dt, s.t), state, (self.dt.astype(state.dt.dtype), t))


def frame_substeps(scene, state: world.State, params: world.Params | None = None, first: bool = True) -> int:
    """The steps the next frame of ``scene`` takes from ``state`` with constants ``params``
    (default the scene's): what ``jaxerode run`` takes (:func:`substeps`), or, with a fixed
    ``time.dt`` that would break a bound at these constants, the stable count a run would have
    needed instead of failing (``time.cfl`` for the first frame, as the scene's check asks,
    ``time.max_cfl`` after it, as the run's check asks; the level-set bound always)."""
    params = scene.params if params is None else params
    speed = speed_bound(scene.config, state, params)
    if not math.isfinite(speed):
        raise FloatingPointError("the flow's speed is NaN or infinite")
    if scene.dt is None:
        return substeps(scene, speed, state, params)
    fixed = round(scene.frame_dt / scene.dt)
    need = _stable_substeps(scene, speed, state, params, scene.cfl if first else scene.max_cfl)
    return fixed if fixed >= need else max(need, fixed)


def retry_substeps(scene, n: int, peak: float) -> int | None:
    """The steps to take a frame again with, when its ``n`` steps passed ``time.max_cfl`` (CFL
    number ``peak``; infinite for a level-set CFL number past ``solids.cfl``) with an adaptive
    step: ``2 n`` while that stays within ``time.max_substeps``, else None (the run stops as
    unstable). A flow can outgrow the bound chosen at the frame's start: a body that starts to
    fall pushes the fluid out of a gap many times faster than it moves itself, and the acid it
    brings speeds up the reaction."""
    if scene.dt is not None or not peak > scene.max_cfl or 2 * n > scene.max_substeps:
        return None
    return 2 * n


def plan(scene, params: world.Params | None = None, frames: int | None = None, state=None) -> Plan:
    """The :class:`Plan` of ``frames`` frames (default the scene's) of ``scene`` from ``state``
    (default its initial state) at constants ``params`` (default its own): the steps
    :func:`frame_substeps` picks at each frame's start, found by simulating the frames (one
    forward run, not differentiated), each frame taken again with twice the steps where a run
    would (:func:`retry_substeps`). Where the simulation goes NaN, the frames after keep the
    last count (a rollout there is NaN in any case)."""
    params = scene.params if params is None else params
    state = scene.state if state is None else state
    frames = scene.frames if frames is None else int(frames)
    dtype = state.pressure.dtype
    limit = jnp.asarray(jnp.inf, dtype)
    counts: list[int] = []
    for k in range(1, frames + 1):
        try:
            n = frame_substeps(scene, state, params, first=k == 1)
        except FloatingPointError:
            counts += [counts[-1] if counts else 1] * (frames - len(counts))
            break
        start = state
        while True:
            state = eqx.tree_at(
                lambda s: (s.dt, s.t),
                start,
                (jnp.asarray(scene.frame_dt / n, dtype), jnp.asarray((k - 1) * scene.frame_dt, dtype)),
            )
            state, peak, _, ls_peak, _ = advance(
                state, params, jnp.asarray(n, jnp.int32), limit, config=scene.config
            )
            ls_over = (
                float(ls_peak) > levelset_limit(scene.config) if state.levelset_cfl is not None else False
            )
            again = retry_substeps(scene, n, math.inf if ls_over else float(peak))
            if again is None:
                break
            n = again
        counts.append(n)
    return Plan(float(scene.frame_dt), tuple(counts))
