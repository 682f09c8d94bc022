"""A fitting problem: a scene, its free parameters, targets at times, and the differentiable
rollout and residuals between them.

The rollout is ``jaxerode.rollout`` from the scene's initial state, one segment per target time,
taking the steps that ``jaxerode run`` takes: the :class:`jaxerode.timestep.Plan` of the scene at
the current constants (the substeps of each frame, from the same stability bounds), laid out as a
:class:`jaxerode.timestep.Schedule` that the rollout reads as data. At the constants a run used,
the fit's rollout is that run's, so a frame the run wrote is matched to round-off. Constants that
move a bound (the settling radius, an erosion or acid rate) change the plan: :meth:`Problem.replan`
finds it again between solver iterations, outside differentiation, and a plan of more steps than
the compiled rollout holds recompiles it with room to spare. By default no step is recomputed where all the steps' intermediates fit
``jaxerode._world.AUTO_BYTES``; past that each segment is checkpointed every ``chunk`` steps, so
reverse-mode memory grows with ``steps / chunk + chunk`` states rather than ``steps``. It runs
under ``jax.jvp`` (forward mode, what Gauss-Newton and Levenberg-Marquardt linearise with by
default) and ``jax.grad`` (reverse mode, for maps with many entries). Everything here is the
differentiated inner loop; topology changes are not part of it.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxerode as je
from jaxerode import bodies as solid
from jaxerode import scene as sc
from jaxerode import timestep, _world as world
from jaxerode._world import CHECKPOINTS, choices

from . import losses
from .free import Parameters, parameters
from .targets import Target

RESIDUALS = ("sdf", "occupancy", "surface", "silhouette")


def fixed_dt(scene: sc.Scene) -> float:
    """The first step (s) ``jaxerode run`` takes on ``scene``: ``time.dt`` when the scene fixes it,
    else the first frame's CFL choice on the initial state."""
    if scene.dt is not None:
        return float(scene.dt)
    return scene.frame_dt / timestep.frame_substeps(scene, scene.state)


# A plan that outgrows the compiled rollout gets this much room (recompiling once, not each time).
_ROOM = 1.25


@dataclasses.dataclass(frozen=True)
class Regulariser:
    """A penalty on a free map: ``weight * smoothness`` (finite differences per cell) and a range
    ``[lo, hi]`` (physical units) outside which it grows linearly.

    Attributes:
        name: the free parameter (a map, e.g. ``bodies.rock.erosion.tau_c_map``).
        smoothness: weight of the first differences (per cell) of the map over its typical value.
        lo, hi: the range; None for no range penalty.
        range_weight: weight of the range penalty.
    """

    name: str
    smoothness: float = 0.0
    lo: float | None = None
    hi: float | None = None
    range_weight: float = 1.0


def _chunk(steps: int) -> int:
    """Checkpoint chunk for a rollout of ``steps``: a divisor near ``sqrt(steps)`` when there is one
    (a remainder chunk would compile the step a second time), else ``sqrt(steps)``."""
    root = max(1, int(math.sqrt(steps)))
    best = max((d for d in range(1, 2 * root + 1) if steps % d == 0), key=lambda d: -abs(d - root))
    return best if best >= root // 2 else root


class _Objective:
    """``loss = 0.5 |residuals|^2`` and its jitted form, shared by Problem and Joint."""

    def loss(self, theta, args=None):
        """``0.5 |residuals|^2`` (a scalar, for minimisers)."""
        r = self.residuals(theta, args)
        return 0.5 * jnp.sum(r * r)

    def jitted_residuals(self, theta):
        """``residuals`` for reports (a fit's start loss), from ``jitted_simulate`` (the compiled
        rollout that ``iou`` and the pictures use) and a small jitted residual function of its
        bodies: no second rollout to compile."""
        if not hasattr(self, "_jres"):
            self._jres = jax.jit(self.residuals_of)
        theta = jnp.asarray(theta)
        return self._jres(self.jitted_simulate(theta), theta, self.data)

    def jitted_loss(self, theta):
        """``loss`` from ``jitted_residuals`` (a fit's start)."""
        r = self.jitted_residuals(theta)
        return 0.5 * jnp.sum(r * r)


class Problem(_Objective):
    """A fit: ``scene``, free parameters, ``targets`` (``fitting.targets.Target``), residual kinds.

    Args:
        scene: a parsed scene (its initial state is the start of every rollout).
        free: free-parameter names, or a dict (see ``fitting.free.parameters``).
        targets: one or more targets, each at its own time (s).
        residual: how a shape target is compared: ``"sdf"`` (narrow-band signed-distance
            difference), ``"occupancy"`` (smoothed occupancy), ``"surface"`` (two-sided surface
            residual). Silhouette targets always use the silhouette residual,
            and "points" targets (a mesh's vertices) the body's distance at the points (and,
            where the target carries the mesh's ``distance``, the two-sided surface residual).
        band: narrow band of the SDF residual, in body cells.
        width: smoothing width of occupancies and silhouettes, in body cells.
        chunk: checkpoint every ``chunk`` steps (default ``sqrt(steps)``; unused with ``"none"``).
        checkpoint: ``"chunk"``, ``"step"``, ``"none"`` (no step recomputed, reverse-mode memory
            growing with the steps; see ``jaxerode.rollout``) or ``"auto"``: ``"none"`` where
            all the steps' intermediates fit in ``jaxerode._world.AUTO_BYTES``, else ``"chunk"``
            where a chunk's do, else ``"step"`` (by ``jaxerode._world.step_bytes``' estimate).
        dt: the step (s); default ``fixed_dt(scene)``.
        regularisers: penalties on free maps.
        samples: points per pixel ray of a 3D silhouette.
        robust: the scale (the residual's units: body cells for distances) of a pseudo-Huber
            loss for noisy or scanned targets: residual entries much larger than it count
            linearly, not squared, so that a few outliers do not pull the fit; 0 (the default)
            is plain least squares.
    """

    def __init__(
        self,
        scene: sc.Scene,
        free,
        targets,
        residual: str = "sdf",
        band: float = 3.0,
        width: float = 1.0,
        chunk: int | None = None,
        dt: float | None = None,
        regularisers=(),
        samples: int = 48,
        checkpoint: str = "auto",
        robust: float = 0.0,
    ):
        if residual not in RESIDUALS:
            raise ValueError(f"residual must be one of {', '.join(RESIDUALS)}, got {residual!r}")
        if scene.state.bodies is None:
            raise ValueError(f"scene {scene.name!r} has no [[bodies]]: there is no shape to fit")
        self.scene = scene
        self.parameters: Parameters = parameters(scene, free)
        # the solver's compiled steps (fitting.solve), shared with retarget's copies
        self._compiled_solver_steps = {}
        targets = tuple(sorted(targets, key=lambda t: t.time))
        if not targets:
            raise ValueError("a fit needs at least one target")
        if dt is not None:
            if not float(dt) > 0:
                raise ValueError(f"dt must be positive, got {dt!r}")
            scene = dataclasses.replace(scene, dt=float(dt))
            self.scene = scene
        # The plan's unit is the scene's frame; with a fixed step, targets between frames make
        # every step a frame of its own (the same steps, each started at its exact time).
        unit = scene.frame_dt
        if scene.dt is not None and not all(_multiple(t.time, unit) for t in targets):
            unit = float(scene.dt)
        self._unit = dataclasses.replace(scene, frame_dt=unit)
        frames = []
        for t in targets:
            if t.time <= 0 or not _multiple(t.time, unit):
                what = "time.frame_dt" if unit == scene.frame_dt else "the step time.dt"
                raise ValueError(
                    f"target at time {t.time:g} s: must be a positive multiple of {what} = {unit:g} s "
                    "(the times jaxerode run writes frames at)"
                )
            frames.append(round(t.time / unit))
        self.targets = targets
        self.frames = tuple(frames)
        self._state0 = scene.state
        self._capacity = None
        self.plan = None
        # the start's plan: its constants may need more steps than the scene's own
        self._set_plan(timestep.plan(self._unit, self.params(self.theta0()), max(frames)))
        self.residual = residual
        self.band, self.width, self.samples = float(band), float(width), int(samples)
        if not (math.isfinite(float(robust)) and float(robust) >= 0):
            raise ValueError(f"robust must be a scale >= 0 (0: plain least squares), got {robust!r}")
        self.robust = float(robust)
        self.chunk = chunk
        if checkpoint not in ("auto", *CHECKPOINTS):
            raise ValueError(f"checkpoint must be {choices(('auto', *CHECKPOINTS))}, got {checkpoint!r}")
        self.checkpoint = checkpoint
        names = self.parameters.names
        for r in regularisers:
            if r.name not in names:
                raise ValueError(f"regulariser for {r.name!r}: not a free parameter ({', '.join(names)})")
        self.regularisers = tuple(regularisers)
        # per slot: the smallest cell (local length) and the frame's scale (world per local)
        self._h = np.min(np.asarray(scene.state.bodies.spacing), axis=1)
        self._scale = np.asarray(scene.state.bodies.frame.scale, float).reshape(-1)
        # per slot: the world size of the body grid's longest side
        b = scene.state.bodies
        self._extent = np.max(np.asarray(b.spacing) * np.asarray(b.shape), axis=1) * self._scale
        self._surface_points = {}
        for t in targets:
            if t.distance is not None and t.distance.shape != tuple(scene.state.bodies.shape):
                raise ValueError(
                    f"target at {t.time:g} s: its distance grid has shape {t.distance.shape}, "
                    f"the body grid {tuple(scene.state.bodies.shape)}"
                )
        for i, t in enumerate(targets):
            if residual == "surface" and t.kind == "sdf":
                self._surface_points[i] = losses.target_surface_points(
                    t.data, scene.state.bodies, t.slot, with_areas=True
                )

    def retarget(self, targets) -> "Problem":
        """This problem with other ``targets`` at the same times, slots and kinds (another noise
        seed, another scan of the same experiment): a copy that shares the compiled rollout and,
        where the targets' arrays have the same shapes, the solver's compiled steps, since the
        targets' data are an argument of the residuals, not constants in them."""
        targets = tuple(sorted(targets, key=lambda t: t.time))
        same = lambda a, b: (
            (a.time, a.slot, a.kind, a.weight, a.camera) == (b.time, b.slot, b.kind, b.weight, b.camera)
        )
        if len(targets) != len(self.targets) or not all(same(a, b) for a, b in zip(targets, self.targets)):
            raise ValueError(
                "Problem.retarget: the targets must have the same times, slots, kinds and weights"
            )
        new = copy.copy(self)
        new.targets = targets
        new._surface_points = {
            i: losses.target_surface_points(t.data, self._state0.bodies, t.slot, with_areas=True)
            for i, t in enumerate(targets)
            if i in self._surface_points
        }
        shapes = lambda p: [tuple(np.shape(x)) for x in jax.tree.leaves(p.data)]
        if shapes(new) != shapes(self):
            new._compiled_solver_steps = {}
        return new

    # -----------------------------------------------------------------------------------------

    @property
    def size(self) -> int:
        """Entries of ``theta``."""
        return self.parameters.size

    def theta0(self) -> np.ndarray:
        """The start (the free parameters' start values)."""
        return self.parameters.theta()

    def params(self, theta) -> je.Params:
        """The scene's Params with the free parameters set from ``theta``."""
        return self.parameters.apply(self.scene.params, theta)

    @property
    def dt(self) -> float:
        """The first step of the current plan (s)."""
        return self.plan.frame_dt / self.plan.substeps[0]

    @property
    def steps(self) -> tuple[int, ...]:
        """Steps from the start to each target (the current plan's)."""
        return tuple(self.plan.steps(k) for k in self.frames)

    def _set_plan(self, plan: timestep.Plan) -> None:
        bounds = (0,) + self.frames
        need = tuple(plan.steps(b) - plan.steps(a) for a, b in zip(bounds, bounds[1:]))
        room = self._capacity
        if room is None:
            room = need
        elif any(n > c for n, c in zip(need, room)):
            room = tuple(max(c, math.ceil(_ROOM * n)) for n, c in zip(need, room))
        self.plan = plan
        self._reserve(room)

    def _reserve(self, capacity) -> None:
        """Lay the plan out in ``capacity`` steps per segment (a Joint makes its problems' equal,
        so that one batched rollout runs them)."""
        self._capacity = tuple(int(c) for c in capacity)
        bounds = (0,) + self.frames
        dtype = self.scene.state.pressure.dtype
        self.schedules = tuple(
            self.plan.schedule(a, b, c, dtype) for a, b, c in zip(bounds, bounds[1:], self._capacity)
        )

    def replan(self, theta) -> bool:
        """Find the plan again at ``theta`` (one forward run, not differentiated): the substeps
        ``jaxerode run`` would take at these constants. Returns whether it changed."""
        plan = timestep.plan(self._unit, self.params(np.asarray(theta)), max(self.frames))
        if plan == self.plan:
            return False
        self._set_plan(plan)
        return True

    def simulate(self, theta, schedules=None):
        """The bodies at every target time (a tuple, in the targets' order), taking the steps of
        ``schedules`` (default the current plan's). The rollout is a jit at module level with the
        free parameters applied outside it and the schedule an argument, so that every problem
        with the same Config, segment lengths and checkpoints, and State and Params of the same
        shapes and dtypes shares one compilation: a fit and the synthetic target made at its
        truth, one experiment at two temperatures, or one plan and the next."""
        schedules = self.schedules if schedules is None else schedules
        return self._simulate_from(self._state0, self.params(theta), schedules)

    def _simulate_from(self, state, params, schedules):
        return _jit_segments(state, params, self.scene.config, self._plan, schedules)

    @property
    def _plan(self):
        """Per target time: (steps since the last target, checkpoint chunk, checkpoint mode)."""
        plan = []
        for seg in self._capacity:
            chunk = min(self.chunk or _chunk(seg), seg) if seg else 0
            mode = self._mode(chunk) if seg else "chunk"
            # The chunk means nothing without checkpoints; 0 lets such problems share a rollout.
            plan.append((seg, 0 if mode == "none" else chunk, mode))
        return tuple(plan)

    def _mode(self, chunk: int) -> str:
        if self.checkpoint != "auto":
            return self.checkpoint
        # All segments go into one gradient: "none" only where every step's intermediates fit.
        per_step = world.step_bytes(self.scene.config, self._state0)
        return world.auto_checkpoint(per_step, sum(self._capacity), chunk)

    @property
    def data(self):
        """Per target, its data as arrays (the shape, and a surface residual's points and areas):
        an argument of the residuals, not constants in them, so that fits of other targets with
        the same shapes share the compiled rollout and its derivative."""
        out = []
        for i, t in enumerate(self.targets):
            entry = (jnp.asarray(t.data),)
            if t.kind == "points":
                entry += (jnp.asarray(t.areas),)
                if t.distance is not None:
                    entry += (jnp.asarray(t.distance),)
            if i in self._surface_points:
                points, areas = self._surface_points[i]
                entry += (jnp.asarray(points), jnp.asarray(areas))
            out.append(entry)
        return tuple(out)

    @property
    def args(self):
        """What the solver passes its residuals besides ``theta``: ``(schedules, data)``."""
        return (self.schedules, self.data)

    def _target_residual(self, i, bodies: solid.Bodies, data):
        t = self.targets[i]
        h = float(self._h[t.slot])
        phi = bodies.phi[t.slot]
        target = data[0].astype(phi.dtype)
        scale = math.sqrt(t.weight)
        width = self.width * h * float(self._scale[t.slot])  # the smoothing width in world units
        if t.kind == "silhouette":
            mask = losses.silhouette(bodies, t.slot, t.camera, width, self.samples)
            return scale * losses.silhouette_residual(mask, target)
        if t.kind == "pose":
            # in body cells: the frame's offset, and its rotation's error at the grid's edge
            hw = h * float(self._scale[t.slot])
            reach = 0.5 * float(self._extent[t.slot])
            dt = bodies.frame.translation[t.slot] - target[0]
            dr = (bodies.frame.rotation[t.slot] - target[1:]) * reach
            return scale * jnp.concatenate([dt, dr.reshape(-1)]) / hw
        if t.kind == "points" and t.distance is None:  # in body cells, RMS over the target's surface
            r = losses.points_residual(phi, bodies, t.slot, target, data[1].astype(phi.dtype))
            return scale * r / (h * float(self._scale[t.slot]))
        if t.kind == "points":  # two-sided: the points, and the simulated surface in the distance
            areas = data[1].astype(phi.dtype)
            # The mesh's distance between grid cells is off by a fraction of a cell at its
            # corners; the points are exact, so the surface half only counts what lies farther
            # off than half a cell (a piece the target lacks), not sub-cell differences.
            zone = 0.5 * h * float(self._scale[t.slot])
            distance = data[2].astype(phi.dtype)
            r = losses.surface_residual(phi, bodies, t.slot, target, distance, width, areas, zone)
            return scale * r / (h * float(self._scale[t.slot]) * jnp.sqrt(jnp.sum(areas)))
        if self.residual == "sdf":
            return scale * losses.sdf_residual(phi, target, self.band * h) / h
        if self.residual == "occupancy":
            return scale * losses.occupancy_residual(phi, target, self.width * h)
        points, areas = data[1].astype(phi.dtype), data[2].astype(phi.dtype)
        r = losses.surface_residual(phi, bodies, t.slot, points, target, width, areas)
        # in body cells, root-mean-square over the target's surface
        return scale * r / (h * float(self._scale[t.slot]) * jnp.sqrt(jnp.sum(areas)))

    def _regularisation(self, theta):
        out = []
        values = {}
        for f, t in zip(self.parameters.items, self.parameters._split(theta)):
            values[f.name] = (f, f.to_physical(t))
        for r in self.regularisers:
            f, v = values[r.name]
            typical = float(np.mean(np.abs(f.start))) or 1.0
            if r.smoothness:
                h = np.ones(len(f.shape)) if f.shape else np.ones(1)
                out.append(math.sqrt(r.smoothness) * losses.smoothness_residual(v / typical, h))
            if r.lo is not None or r.hi is not None:
                lo = -jnp.inf if r.lo is None else r.lo
                hi = jnp.inf if r.hi is None else r.hi
                out.append(math.sqrt(r.range_weight) * losses.range_residual(v, lo, hi).reshape(-1) / typical)
        return out

    def residuals(self, theta, args=None):
        """One flat residual vector over all targets (dimensionless: body cells for distances) and
        the regularisers, with ``args = (schedules, data)`` (default ``self.args``: the current
        plan's steps and the targets); the least-squares objective is ``0.5 |r|^2``."""
        schedules, data = self.args if args is None else args
        return self.residuals_of(self.simulate(theta, schedules), theta, data)

    def residuals_of(self, bodies, theta, data=None):
        """``residuals`` for bodies already simulated (``simulate(theta)``): several problems with
        the same scene and target times can share one rollout."""
        data = self.data if data is None else data
        parts = [self._target_residual(i, b, d).reshape(-1) for i, (b, d) in enumerate(zip(bodies, data))]
        if self.robust:
            parts = [losses.pseudo_huber(r, self.robust) for r in parts]
        parts += [p.reshape(-1) for p in self._regularisation(theta)]
        return jnp.concatenate(parts)

    def jitted_simulate(self, theta):
        """``simulate``, which is compiled already (the name ``Joint`` shares)."""
        return self.simulate(jnp.asarray(theta))

    def iou(self, theta, soft: bool = False) -> list[float]:
        """IoU of each target with the simulation at ``theta``, a report, not a loss: of the
        binary silhouettes (mask > 1/2) or insides (``phi < 0``), or with ``soft`` of the soft
        masks and smoothed occupancies the losses use."""
        return self._iou_of(self.jitted_simulate(jnp.asarray(theta)), soft)

    def _iou_of(self, bodies, soft: bool) -> list[float]:
        out = []
        for t, b in zip(self.targets, bodies):
            h = float(self._h[t.slot])
            if (t.kind == "points" and t.distance is None) or t.kind == "pose":  # no inside to compare
                out.append(float("nan"))
                continue
            if t.kind == "silhouette":
                world = self.width * h * float(self._scale[t.slot])
                a = np.asarray(losses.silhouette(b, t.slot, t.camera, world, self.samples))
                target = np.asarray(t.data, float)
            else:
                phi = np.asarray(b.phi[t.slot])
                a = (
                    np.asarray(losses.occupancy(jnp.asarray(phi), self.width * h))
                    if soft
                    else (phi < 0) * 1.0
                )
                target = np.asarray(t.data if t.distance is None else t.distance, float)
                target = (
                    np.asarray(losses.occupancy(jnp.asarray(target), self.width * h))
                    if soft
                    else (target < 0) * 1.0
                )
            if not soft:
                a, target = (a > 0.5) * 1.0, (target > 0.5) * 1.0
            out.append(float(losses.soft_iou(jnp.asarray(a), jnp.asarray(target))))
        return out

    def values(self, theta) -> dict:
        """Name -> physical value of every free parameter at ``theta``."""
        return self.parameters.physical(theta)


class Joint(_Objective):
    """Several problems (experiments: the same material under other conditions, e.g. two bath
    temperatures) fitted together: one ``theta`` for the free parameters they share, their
    residuals stacked. Every problem must name the same free parameters with the same transforms;
    the start values are the first problem's."""

    def __init__(self, problems):
        problems = tuple(problems)
        if not problems:
            raise ValueError("Joint needs at least one problem")
        first = problems[0].parameters
        for i, p in enumerate(problems[1:], 1):
            if p.parameters.names != first.names:
                raise ValueError(
                    f"Joint: problem {i} frees {', '.join(p.parameters.names)}, problem 0 frees "
                    f"{', '.join(first.names)}: they must free the same parameters"
                )
            for a, b in zip(first.items, p.parameters.items):
                if (a.transform, a.bounds, a.shape) != (b.transform, b.bounds, b.shape):
                    raise ValueError(f"Joint: {a.name} has another transform or shape in problem {i}")
        # one start for all: the others' thetas are measured from the first's start values
        self.problems = problems
        self.parameters = first
        self.scene = problems[0].scene
        self.targets = tuple(t for p in problems for t in p.targets)
        self.batched = len(problems) > 1 and all(_same_rollout(problems[0], p) for p in problems[1:])
        self._align()
        if self.batched:
            self._states0 = _stack([p._state0 for p in problems])

    @property
    def size(self) -> int:
        return self.parameters.size

    def theta0(self) -> np.ndarray:
        return self.parameters.theta()

    def _local(self, p: Problem, theta):
        # the same physical values in problem p's own transform (its start may differ)
        if p.parameters is self.parameters:
            return theta
        out = []
        for a, b, t in zip(self.parameters.items, p.parameters.items, self.parameters._split(theta)):
            out.append(jnp.reshape(_retheta(b, a.to_physical(t)), (-1,)))
        return jnp.concatenate(out)

    @property
    def schedules(self):
        """Each problem's schedules."""
        return tuple(p.schedules for p in self.problems)

    @property
    def data(self):
        """Each problem's target data."""
        return tuple(p.data for p in self.problems)

    @property
    def args(self):
        """What the solver passes the residuals besides ``theta``: ``(schedules, data)``."""
        return (self.schedules, self.data)

    def replan(self, theta) -> bool:
        """Each problem's ``replan``; a batched Joint keeps their capacities equal."""
        changed = [p.replan(self._local(p, np.asarray(theta))) for p in self.problems]
        self._align()
        return any(changed)

    def _align(self):
        if self.batched:
            room = tuple(max(c) for c in zip(*(p._capacity for p in self.problems)))
            for p in self.problems:
                if p._capacity != room:
                    p._reserve(room)

    def residuals(self, theta, args=None):
        """The problems' residuals, stacked in their order. Where the problems differ only in
        their Params and initial State (the same Config, steps, targets' times and checkpoints),
        one ``vmap``-ed rollout runs them all: one compilation instead of one per problem."""
        schedules, data = self.args if args is None else args
        return self.residuals_of(self._bodies(theta, schedules), theta, data)

    def _bodies(self, theta, schedules=None):
        schedules = self.schedules if schedules is None else schedules
        if not self.batched:
            return tuple(p.simulate(self._local(p, theta), s) for p, s in zip(self.problems, schedules))
        params = _stack([p.params(self._local(p, theta)) for p in self.problems])
        batch = _stack(schedules)
        # The steps no problem takes, marked outside the vmap, are skipped, not computed and
        # discarded: a fit from a far start keeps the room its start's plan needed.
        unbatched = tuple(jnp.any(s.active, axis=0) for s in batch)

        def simulate(state, params, schedules):
            schedules = tuple(dataclasses.replace(s, any_active=a) for s, a in zip(schedules, unbatched))
            return self.problems[0]._simulate_from(state, params, schedules)

        stacked = jax.vmap(simulate)(self._states0, params, batch)
        return tuple(jax.tree.map(lambda x, i=i: x[i], stacked) for i in range(len(self.problems)))

    def jitted_simulate(self, theta):
        """Each problem's bodies at its target times (a tuple, in the problems' order), compiled:
        one batched rollout where the Joint is batched, else each problem's own
        ``jitted_simulate``."""
        theta = jnp.asarray(theta)
        if not self.batched:
            return tuple(p.jitted_simulate(self._local(p, theta)) for p in self.problems)
        if not hasattr(self, "_jbodies"):
            self._jbodies = jax.jit(self._bodies)
        return self._jbodies(theta, self.schedules)

    def residuals_of(self, bodies, theta, data=None):
        """``residuals`` for each problem's bodies already simulated (``jitted_simulate(theta)``)."""
        data = self.data if data is None else data
        parts = [p.residuals_of(b, self._local(p, theta), d) for p, b, d in zip(self.problems, bodies, data)]
        return jnp.concatenate(parts)

    def iou(self, theta, soft: bool = False) -> list[float]:
        """Each problem's ``iou``, from the Joint's one compiled rollout."""
        bodies = self.jitted_simulate(jnp.asarray(theta))
        return [x for p, b in zip(self.problems, bodies) for x in p._iou_of(b, soft)]

    def values(self, theta) -> dict:
        return self.parameters.physical(theta)


def simulate_at(scene: sc.Scene, values: dict, time_s: float, **problem_options) -> solid.Bodies:
    """The scene's bodies at ``time_s`` (s) with the named free parameters at ``values`` (physical
    units), rolled out as a ``Problem`` of the scene would (its step and checkpoints, so that a fit
    of the same scene and time shares the compilation): how a synthetic target is made.
    ``problem_options`` go to ``Problem`` (``dt``, ``chunk``, ``checkpoint``)."""
    start = Target(time_s, 0, "sdf", np.asarray(scene.state.bodies.phi[0]))  # needs a target; unused
    p = Problem(scene, list(values), [start], **problem_options)
    theta = p.parameters.theta(values)
    p.replan(theta)  # the steps a run at these values takes
    return p.simulate(jnp.asarray(theta))[-1]


def _segments(state, params, config, plan, schedules):
    """The bodies after each of ``plan``'s segments ``(steps, chunk, checkpoint)`` rolled out in
    turn from ``state`` (a tuple), each taking the steps of its ``schedules`` entry."""
    out = []
    for (seg, chunk, mode), schedule in zip(plan, schedules):
        if seg:
            state = je.rollout(state, params, config, seg, chunk=chunk, checkpoint=mode, schedule=schedule)
        out.append(state.bodies)
    return tuple(out)


def _multiple(time_s: float, unit: float) -> bool:
    n = time_s / unit
    return abs(n - round(n)) <= 1e-6 * max(1.0, n)


# Module level, with the Config and plan static, so that problems of one rollout share its
# compilation; and a jit inside the differentiated residuals too, so that the fit's start loss, the
# solver's init and its step trace the rollout's Python once (JAX caches the traced jaxpr and
# its derivatives; XLA inlines the call).
_jit_segments = eqx.filter_jit(_segments)


def _stack(trees):
    """Pytrees of one structure stacked leaf by leaf along a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _same_rollout(a: Problem, b: Problem) -> bool:
    """Whether ``a._simulate_from`` also rolls out ``b`` once their capacities are made equal: the
    same Config, number of segments and checkpoint choices, and State and Params of the same
    structure, shapes and dtypes."""
    if (a.scene.config, len(a.frames), a.checkpoint, a.chunk) != (
        b.scene.config,
        len(b.frames),
        b.checkpoint,
        b.chunk,
    ):
        return False
    for x, y in ((a._state0, b._state0), (a.scene.params, b.scene.params)):
        if jax.tree.structure(x) != jax.tree.structure(y):
            return False
        for u, v in zip(jax.tree.leaves(x), jax.tree.leaves(y)):
            if jnp.shape(u) != jnp.shape(v) or jnp.result_type(u) != jnp.result_type(v):
                return False
    return True


def _retheta(f, x):
    """``f``'s theta for the physical value ``x`` (traceable inverse of ``to_physical``)."""
    return f.to_theta_traced(x)
