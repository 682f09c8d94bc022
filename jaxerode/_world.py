"""State, Params and Config, and the pure, jitted, differentiable time step.

* :class:`Config` is static and hashable: the grid, boundaries, obstacles, schemes, tolerances.
* :class:`State` is a pytree of arrays that changes every step: velocity, scalar fields, pressure,
  time, the time step, and per-step diagnostics.
* :class:`Params` is a pytree of every constant a user may fit: gravity, buoyancy, viscosity, each
  field's diffusion coefficient and source. Everything in Params can be differentiated.

``step(state, params, config)`` advances one time step; ``rollout`` scans it, checkpointed as far as
memory requires.
Units: SI-like and consistent (length, time, and scalar units of the user's choosing); velocities
are length/time, kappa and nu length^2/time, sources (scalar units)/time.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from . import bodies as solid
from . import _boundary as bc
from . import laws as laws_mod
from . import rigid as rigid_mod
from ._diffusion import diffuse_scalar, diffuse_velocity
from ._fluid.advect import SCHEMES, advect_cells, advect_conservative, advect_faces
from ._fluid.pressure import PressureConfig, fluid_fractions, poisson, project, subtract_gradient
from ._grid import Grid, cells_to_faces, materialise
from ._phenomena import acid as acid_law
from ._phenomena import bubbles as bubble_law
from ._phenomena import erosion as erosion_law
from ._phenomena import sediment as sediment_law
from ._settings import Constant, check, setting
from ._shapes import Obstacle


@dataclasses.dataclass(frozen=True)
class ScalarField:
    """A named scalar carried by the fluid (equation 1).

    Attributes:
        name: field name (``temperature``, ``smoke``, ``acid``, ``sediment``, ...).
        diffuse: whether the kappa term is solved (kappa itself lives in Params).
        advect: whether the field moves with the fluid.
        conservative: advect in flux form (first-order upwind), which keeps the field's total
            exactly (what crosses the sides aside), instead of ``Config.advection``; the
            suspended sediment uses it by default (``SedimentConfig.conservative``).
    """

    name: str
    diffuse: bool = setting(True)
    advect: bool = setting(True)
    conservative: bool = setting(False)

    def __post_init__(self):
        check(self)


@dataclasses.dataclass(frozen=True)
class Config:
    """Static description of a simulation (hashable; nothing here is differentiated).

    Attributes:
        grid: the fluid grid.
        boundaries: per axis, the (lower, upper) :class:`~jaxerode.Side`.
        scalars: the scalar fields, in order.
        obstacles: rigid solid obstacles in the flow.
        advection: ``"maccormack"`` (second order, clamped), ``"maccormack_unclamped"`` (second
            order, smooth: the choice for fitting) or ``"semi_lagrangian"`` (first order, smooth).
        interpolation: 1 (linear) or 3 (clamped Catmull-Rom cubic).
        viscosity: solve the viscous term (implicitly); off for inviscid smoke.
        viscosity_theta, diffusion_theta: 1 = backward Euler, 0.5 = Crank-Nicolson.
        pressure: the pressure-solve settings.
        diffusion_rtol: relative residual of the implicit diffusion and viscosity solves.
        diffusion_max_iterations: iteration cap of those solves (Jacobi-preconditioned CG); the
            residual reached is in ``State.diffusion_residual``.
        cfl: the largest CFL number ``max|u| dt / dx`` that the outer loop may choose, in (0, 1].
        pressure_predictor: apply half of the last step's pressure gradient before advection
            (second order in time for the pressure splitting); off gives the classic first-order
            advect-then-project splitting.
        buoyancy_density, buoyancy_temperature: names of the fields that drive buoyancy, if any.
        bodies: settings of the solid bodies (their level sets live in ``State.bodies``), or None.
        erosion: erosion settings (paper 5.1; needs bodies; constants in ``Params.erosion``), or None.
        sediment: sedimentation settings (paper 5.2; constants in ``Params.sediment``), or None.
        acid: strong-acid reaction settings (paper 5.3; needs bodies; constants in ``Params.acid``).
        bubbles: passive bubbles born from the reaction's gas (paper 7; needs acid), or None.
        laws: registered surface laws beyond the built-in ones (:mod:`jaxerode.laws`; needs
            bodies; constants in ``Params.laws``).
        rigid: rigid dynamics of the dynamic bodies (:mod:`jaxerode.rigid`; needs bodies with
            ``rigid_motion``; contact constants in ``Params.rigid``), or None.
    """

    grid: Grid
    boundaries: bc.Boundaries | None = None
    scalars: tuple[ScalarField, ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    advection: str = setting("maccormack", choices=SCHEMES)
    interpolation: int = setting(1, low=1, high=3)
    viscosity: bool = setting(False)
    viscosity_theta: float = setting(1.0, low=0.5, high=1.0)
    diffusion_theta: float = setting(1.0, low=0.5, high=1.0)
    pressure: PressureConfig = PressureConfig()
    diffusion_rtol: float = setting(1e-6, low=0.0, high=1.0, low_open=True, high_open=True)
    diffusion_max_iterations: int = setting(2000, low=1, high=100_000)
    cfl: float = setting(0.9, low=0.0, high=1.0, low_open=True)
    pressure_predictor: bool = setting(True)
    buoyancy_density: str | None = None
    buoyancy_temperature: str | None = None
    bodies: solid.BodySettings | None = None
    erosion: erosion_law.ErosionConfig | None = None
    sediment: sediment_law.SedimentConfig | None = None
    acid: acid_law.AcidConfig | None = None
    bubbles: bubble_law.BubbleConfig | None = None
    laws: tuple = ()
    rigid: rigid_mod.RigidConfig | None = None

    def __post_init__(self):
        g = self.grid
        if self.boundaries is None:
            sides = bc.periodic_box(g.ndim) if all(g.periodic) else bc.closed_box(g.ndim)
            object.__setattr__(self, "boundaries", sides)
        bc.check_boundaries(g, self.boundaries)
        object.__setattr__(self, "scalars", tuple(self.scalars))
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        names = [s.name for s in self.scalars]
        if len(set(names)) != len(names):
            raise ValueError(f"Config.scalars: field names must be unique, got {names}")
        check(self)
        if self.interpolation not in (1, 3):
            raise ValueError(f"Config.interpolation must be 1 or 3, got {self.interpolation!r}")
        for key in ("buoyancy_density", "buoyancy_temperature"):
            field = getattr(self, key)
            if field is not None and field not in names:
                raise ValueError(f"Config.{key} names field {field!r}, but the fields are {names}")
        for i, ob in enumerate(self.obstacles):
            if ob.ndim != g.ndim:
                raise ValueError(f"Config.obstacles[{i}] is {ob.ndim}D but the grid is {g.ndim}D")
        sed = self.sediment
        if sed is not None:
            if sed.field not in names:
                raise ValueError(f"Config.sediment.field names {sed.field!r}, but the fields are {names}")
            cap = 0 if self.bodies is None else self.bodies.capacity
            for i in sed.ground:
                if not 0 <= i < cap:
                    raise ValueError(
                        f"Config.sediment.ground holds body slot {i}, but there are {cap} slots (Config.bodies)"
                    )
        if self.acid is not None:
            if self.bodies is None:
                raise ValueError(
                    "Config.acid needs Config.bodies (the reaction acts on the bodies' surfaces)"
                )
            for field in self.acid.reaction.fields:
                if field not in names:
                    raise ValueError(
                        f"Config.acid.reaction names field {field!r}, but the fields are {names}"
                    )
        if self.bubbles is not None:
            if self.acid is None:
                raise ValueError(
                    "Config.bubbles needs Config.acid (bubbles are born from the reaction's gas)"
                )
            products = [f for f, _ in self.acid.reaction.products]
            if self.bubbles.gas not in products:
                raise ValueError(
                    f"Config.bubbles.gas is {self.bubbles.gas!r}, but the reaction's products are {products}"
                )
        object.__setattr__(self, "laws", tuple(self.laws))
        if self.laws and self.bodies is None:
            raise ValueError("Config.laws needs Config.bodies (surface laws act on the bodies' surfaces)")
        names = [law.name for law in self.laws]
        if len(set(names)) != len(names):
            raise ValueError(f"Config.laws: each law once, got {names}")
        if self.rigid is not None and (self.bodies is None or not self.bodies.rigid_motion):
            raise ValueError("Config.rigid needs Config.bodies with rigid_motion = True")
        if self.erosion is not None and self.bodies is None:
            raise ValueError("Config.erosion needs Config.bodies (erosion acts on the bodies' surfaces)")
        if self.bodies is not None and len(self.bodies.shape) != g.ndim:
            raise ValueError(
                f"Config.bodies.shape {self.bodies.shape} is {len(self.bodies.shape)}D but the grid is {g.ndim}D"
            )

    @property
    def scalar_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.scalars)

    @property
    def moves_surfaces_by_flow(self) -> bool:
        """Whether a body speed, erosion, deposition or a registered law moves the bodies' level
        sets in the step's summed motion (:func:`jaxerode.laws.flow_moves`)."""
        return laws_mod.flow_moves(self)

    @property
    def moves_surfaces(self) -> bool:
        """Whether the step moves the bodies' level sets (any surface law acts)."""
        split = self.acid is not None or any(law.split for law in self.laws)
        return self.moves_surfaces_by_flow or (self.bodies is not None and split)

    @property
    def solids_change(self) -> bool:
        """Whether an obstacle moves or the bodies move rigidly or change shape: the solids'
        fields and the pressure solver's set-up are then per-step work, not loop invariants."""
        bodies_change = self.bodies is not None and (self.bodies.rigid_motion or self.moves_surfaces)
        return bodies_change or any(ob.moving for ob in self.obstacles)


# The fluid's constants (``[fluid]``, ``[buoyancy]``; fit-able as ``fluid.<key>``) and each field's.
FLUID_CONSTANTS = {
    "viscosity": Constant(0.0, low=0.0, unit="length^2/time", transform="log", fit_range=(1e-12, 1e6)),
    "density": Constant(1.0, low=0.0, low_open=True, unit="mass/length^3"),
    "buoyancy_density": Constant(0.0, unit="1/[field]", transform="log"),
    "buoyancy_temperature": Constant(0.0, unit="1/[temperature]", transform="log"),
    "ambient_temperature": Constant(0.0, unit="temperature"),
}
FIELD_CONSTANTS = {
    "kappa": Constant(0.0, low=0.0, unit="length^2/time", transform="log", fit_range=(1e-12, 1e6)),
}


class Params(eqx.Module):
    """Every constant a user may fit (all differentiable).

    Attributes:
        gravity: gravity vector (length/time^2), sets the direction of buoyancy.
        buoyancy_density: alpha, force per unit of the density field per unit gravity (1/[field]).
        buoyancy_temperature: beta, thermal expansion (1/[temperature]).
        ambient_temperature: temperature at which the temperature field is neutrally buoyant.
        viscosity: kinematic viscosity nu (length^2/time), used when Config.viscosity.
        density: fluid density rho (mass/length^3), to report pressure in physical units.
        kappa: diffusion coefficient per field (length^2/time).
        sources: source rate per field, a cell field ([field]/time).
        body_speed: ``(capacity,)`` normal speed of each body's surface (length/time; positive
            grows it, equation 2), applied when ``Config.bodies.move_surfaces``.
        erosion: the erosion constants per body (paper 5.1), when ``Config.erosion``.
        sediment: the settling constants (paper 5.2), when ``Config.sediment``.
        acid: the reaction constants (paper 5.3), when ``Config.acid``.
        bubble_rise_speed: rise velocity of bubbles relative to the fluid (length/time).
        laws: the constants of the registered surface laws (``Config.laws``), by law name and
            constant: ``(capacity,)`` arrays in the law's units.
        rigid: the contact constants (:class:`jaxerode.rigid.RigidParams`), when ``Config.rigid``.
    """

    gravity: Float[Array, " d"]
    buoyancy_density: Float[Array, ""]
    buoyancy_temperature: Float[Array, ""]
    ambient_temperature: Float[Array, ""]
    viscosity: Float[Array, ""]
    density: Float[Array, ""]
    kappa: dict[str, Float[Array, ""]]
    sources: dict[str, Float[Array, ...]]
    body_speed: Float[Array, " b"] | None = None
    erosion: erosion_law.ErosionParams | None = None
    sediment: sediment_law.SedimentParams | None = None
    acid: acid_law.AcidParams | None = None
    bubble_rise_speed: Float[Array, ""] | None = None
    laws: dict[str, dict[str, Float[Array, " b"]]] = dataclasses.field(default_factory=dict)
    rigid: rigid_mod.RigidParams | None = None


class State(eqx.Module):
    """Everything that changes from step to step.

    Attributes:
        u: MAC velocity, one face array per axis (length/time).
        scalars: the fields of Config.scalars by name.
        pressure: pressure (force/area when Params.density is in mass/length^3).
        pressure_mask: 1 at the cells that the last projection solved for (fluid), else 0.
        t: time (time). dt: the step (time). step: the steps taken.
        pressure_iterations, pressure_residual: PCG iterations and relative residual of the last step.
        diffusion_iterations, diffusion_residual: the largest iteration count and relative residual
            of the last step's implicit viscosity and diffusion solves (0 when there are none).
        cfl: ``max|u| dt / dx`` of the last step's velocity.
        unconverged: how many steps so far had a pressure solve (entry 0) or a viscosity or
            diffusion solve (entry 1) that stopped at its iteration cap short of its tolerance.
        nan_step: per field (``"velocity"``, ``"pressure"``, then each scalar, then ``"bodies"``
            when there are bodies) the first step at which it held a NaN or infinity, or -1.
        bodies: the solid bodies (level sets, densities, frames), or None.
        bubbles: the bubble particles, or None.
        levelset_cfl: the level-set CFL number of the last step's surface motion.
    """

    u: tuple[Float[Array, ...], ...]
    scalars: dict[str, Float[Array, ...]]
    pressure: Float[Array, ...]
    pressure_mask: Float[Array, ...]
    t: Float[Array, ""]
    dt: Float[Array, ""]
    step: Int[Array, ""]
    pressure_iterations: Int[Array, ""]
    pressure_residual: Float[Array, ""]
    diffusion_iterations: Int[Array, ""]
    diffusion_residual: Float[Array, ""]
    cfl: Float[Array, ""]
    nan_step: Int[Array, " f"]
    unconverged: Int[Array, " 2"]
    bodies: solid.Bodies | None = None
    levelset_cfl: Float[Array, ""] | None = None
    bubbles: bubble_law.Bubbles | None = None


def field_names(config: Config) -> tuple[str, ...]:
    """Names in the order of ``State.nan_step``."""
    return ("velocity", "pressure") + config.scalar_names + (("bodies",) if config.bodies else ())


def make_params(config: Config, **values) -> Params:
    """Params with defaults (no gravity, no buoyancy, nu = 0, rho = 1, kappa = 0, no sources, no
    body speed), overridden by ``values`` (``kappa`` and ``sources`` as dicts by field name,
    ``erosion`` as a dict of :func:`jaxerode.make_params` arguments or an
    ``ErosionParams``)."""
    dtype = jnp.result_type(float)
    g = config.grid
    names = config.scalar_names
    kappa = {n: jnp.asarray(FIELD_CONSTANTS["kappa"].default, dtype) for n in names}
    for n, v in (values.pop("kappa", None) or {}).items():
        if n not in names:
            raise ValueError(f"make_params: kappa names field {n!r}, but the fields are {list(names)}")
        kappa[n] = jnp.asarray(v, dtype)
    sources = {n: jnp.zeros(g.shape, dtype) for n in names}
    for n, v in (values.pop("sources", None) or {}).items():
        if n not in names:
            raise ValueError(f"make_params: sources names field {n!r}, but the fields are {list(names)}")
        sources[n] = jnp.broadcast_to(jnp.asarray(v, dtype), g.shape)
    defaults = dict(gravity=jnp.zeros(g.ndim, dtype), **{k: c.default for k, c in FLUID_CONSTANTS.items()})
    erosion = values.pop("erosion", None)
    sediment = values.pop("sediment", None)
    if config.sediment is not None:
        if not isinstance(sediment, sediment_law.SedimentParams):
            sediment = sediment_law.make_params(dtype=dtype, **(sediment or {}))
    elif sediment is not None:
        raise ValueError("make_params: sediment needs Config.sediment")
    laws = _law_params(config, values.pop("laws", None), dtype)
    rigid = values.pop("rigid", None)
    if config.rigid is not None:
        if not isinstance(rigid, rigid_mod.RigidParams):
            rigid = rigid_mod.make_params(dtype=dtype, **(rigid or {}))
    elif rigid is not None:
        raise ValueError("make_params: rigid needs Config.rigid")
    acid = values.pop("acid", None)
    if config.acid is not None:
        if not isinstance(acid, acid_law.AcidParams):
            acid = acid_law.make_params(config.bodies.capacity, dtype=dtype, **(acid or {}))
    elif acid is not None:
        raise ValueError("make_params: acid needs Config.acid")
    if config.bubbles is not None:
        defaults["bubble_rise_speed"] = bubble_law.CONSTANTS["rise_speed"].default
    elif "bubble_rise_speed" in values:
        raise ValueError("make_params: bubble_rise_speed needs Config.bubbles")
    known = sorted(defaults) + ["acid", "body_speed", "erosion", "kappa", "rigid", "sediment", "sources"]
    for k in values:
        if k not in defaults and k != "body_speed":
            raise ValueError(f"make_params: unknown parameter {k!r}; known: {known}")
    if config.erosion is not None:
        if isinstance(erosion, erosion_law.ErosionParams):
            erosion = jax.tree.map(lambda a: jnp.asarray(a, dtype), erosion)
        else:
            erosion = erosion_law.make_params(
                config.bodies.capacity, config.bodies.shape, dtype=dtype, **(erosion or {})
            )
    elif erosion is not None:
        raise ValueError("make_params: erosion needs Config.erosion")
    if config.bodies is not None:
        defaults["body_speed"] = jnp.zeros(config.bodies.capacity, dtype)
    elif "body_speed" in values:
        raise ValueError("make_params: body_speed needs Config.bodies")
    defaults.update(values)
    defaults = {k: jnp.asarray(v, dtype) for k, v in defaults.items()}
    if config.bodies is not None:
        defaults["body_speed"] = jnp.broadcast_to(defaults["body_speed"], (config.bodies.capacity,))
    if defaults["gravity"].shape != (g.ndim,):
        raise ValueError(f"make_params: gravity must have {g.ndim} entries, got {defaults['gravity'].shape}")
    return Params(
        kappa=kappa,
        sources=sources,
        erosion=erosion,
        sediment=sediment,
        acid=acid,
        laws=laws,
        rigid=rigid,
        **defaults,
    )


def _law_params(config: Config, given, dtype) -> dict:
    """``Params.laws``: per registered law of ``config`` its constants as ``(capacity,)`` arrays
    (``given[name][key]``, a number or one value per slot; a law's default where left out)."""
    given = dict(given or {})
    out = {}
    for law in config.laws:
        values = dict(given.pop(law.name, {}))
        consts = {}
        for key, spec in law.constants.items():
            v = values.pop(key, spec.default)
            if v is None:
                raise ValueError(f"make_params: laws.{law.name}.{key} is required")
            consts[key] = jnp.broadcast_to(jnp.asarray(v, dtype), (config.bodies.capacity,))
        if values:
            raise ValueError(
                f"make_params: laws.{law.name} has no constant {sorted(values)[0]!r}; it has {sorted(law.constants)}"
            )
        out[law.name] = consts
    if given:
        raise ValueError(f"make_params: laws names {sorted(given)[0]!r}, which is not in Config.laws")
    return out


def make_state(
    config: Config, u=None, scalars=None, dt: float = 0.0, t: float = 0.0, bodies: solid.Bodies | None = None
) -> State:
    """A State at rest (or with the given MAC velocity and fields), time ``t`` and step ``dt``;
    ``bodies`` (a :class:`~jaxerode.bodies.Bodies` of the configured capacity and shape) when the
    Config has bodies."""
    dtype = jnp.result_type(float)
    g = config.grid
    if u is None:
        u = tuple(jnp.zeros(g.face_shape(a), dtype) for a in range(g.ndim))
    u = tuple(jnp.asarray(c, dtype) for c in u)
    for a, c in enumerate(u):
        if c.shape != g.face_shape(a):
            raise ValueError(f"make_state: u[{a}] must have shape {g.face_shape(a)}, got {c.shape}")
    u = bc.fix_normal_velocity(u, g, config.boundaries)
    fields = {n: jnp.zeros(g.shape, dtype) for n in config.scalar_names}
    for n, v in (scalars or {}).items():
        if n not in fields:
            raise ValueError(f"make_state: field {n!r} is not one of {list(config.scalar_names)}")
        v = jnp.broadcast_to(jnp.asarray(v, dtype), g.shape)
        fields[n] = v
    settings = config.bodies
    if settings is None and bodies is not None:
        raise ValueError("make_state: bodies given but Config.bodies is None")
    if settings is not None:
        bodies = solid.empty(settings.capacity, settings.shape, dtype) if bodies is None else bodies
        if bodies.capacity != settings.capacity or bodies.shape != settings.shape:
            raise ValueError(
                f"make_state: bodies have capacity {bodies.capacity} and shape {bodies.shape}, "
                f"Config.bodies says {settings.capacity} and {settings.shape}"
            )
        bodies = jax.tree.map(
            lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, bodies
        )
    return State(
        u=u,
        scalars=fields,
        pressure=jnp.zeros(g.shape, dtype),
        pressure_mask=jnp.zeros(g.shape, dtype),
        t=jnp.asarray(t, dtype),
        dt=jnp.asarray(dt, dtype),
        step=jnp.asarray(0, jnp.int32),
        pressure_iterations=jnp.asarray(0, jnp.int32),
        pressure_residual=jnp.asarray(0.0, dtype),
        diffusion_iterations=jnp.asarray(0, jnp.int32),
        diffusion_residual=jnp.asarray(0.0, dtype),
        cfl=jnp.asarray(0.0, dtype),
        nan_step=jnp.full((len(field_names(config)),), -1, jnp.int32),
        unconverged=jnp.zeros(2, jnp.int32),
        bodies=bodies,
        levelset_cfl=None if settings is None else jnp.asarray(0.0, dtype),
        bubbles=None if config.bubbles is None else bubble_law.make_bubbles(config.bubbles, g.ndim, dtype),
    )


def obstacle_fields(config: Config, t, dtype, bodies: solid.Bodies | None = None):
    """Signed distance of the union of obstacles and bodies at cell centres (or None) and their
    MAC velocity (each face takes the rigid velocity of the nearest solid, equation 6)."""
    g = config.grid
    if not config.obstacles and bodies is None:
        return None, tuple(jnp.zeros(g.face_shape(a), dtype) for a in range(g.ndim))

    def distances(x):
        parts = [ob.signed_distance(x, t)[None] for ob in config.obstacles]
        if bodies is not None:
            parts.append(solid.sample(bodies, x, "phi"))
        return jnp.concatenate(parts)

    # A still obstacle's fields depend on nothing a rollout carries, so XLA hoists them out of its
    # loop; the barriers keep it from also constant-folding them from the coordinates (at 128^3 that
    # doubled the compile time, 11 to 22 s, and added 0.8 GB).
    phi = jnp.min(distances(jax.lax.optimization_barrier(g.cell_centres(dtype))), axis=0)
    if bodies is None and not any(ob.moving for ob in config.obstacles):
        return phi, tuple(jnp.zeros(g.face_shape(a), dtype) for a in range(g.ndim))
    # With one solid every face takes its velocity: no distances at the faces, which cost a
    # signed-distance evaluation (or a body sample) per face layout and step.
    single = len(config.obstacles) + (0 if bodies is None else bodies.capacity) == 1
    u_solid = []
    for a in range(g.ndim):
        xf = jax.lax.optimization_barrier(g.face_centres(a, dtype))
        vels = [ob.velocity_at(xf, t)[..., a][None] for ob in config.obstacles]
        if bodies is not None:
            vels.append(solid.rigid_velocity(bodies, xf)[..., a])
        if single:
            u_solid.append(vels[0][0])
            continue
        nearest = jnp.argmin(distances(xf), axis=0)
        u_solid.append(jnp.take_along_axis(jnp.concatenate(vels), nearest[None], axis=0)[0])
    return phi, tuple(u_solid)


def max_speed(u) -> jnp.ndarray:
    """Largest |u| component on the MAC grid (length/time)."""
    return functools.reduce(jnp.maximum, [jnp.max(jnp.abs(c)) for c in u])


def step(state: State, params: Params, config: Config) -> State:
    """Advance one time step ``state.dt``: the paper's operator splitting, in order.

    1. rigid motion of the bodies' frames (with ``Config.rigid``: the dynamic bodies under gravity,
       buoyancy, the fluid's force and contacts, :func:`jaxerode.rigid.advance`); the solids'
       fluid fractions at the step's end;
    2. advection of the fields and the velocity (MacCormack or semi-Lagrangian, RK2 back-trace,
       after half of the last pressure gradient: the pressure predictor);
    3. sources of the fields;
    4. gravity and buoyancy;
    5. viscosity (implicit);
    6. pressure projection (multigrid-preconditioned CG; the solids' velocity on their faces);
    7. diffusion of each field (implicit);
    8. settling of the suspended sediment, equation (10);
    9. acid (5.3): the reaction's normal speed moves the reacting surfaces, equation (2), and the
       acid, heat and gas products it exchanges; bubbles (7) born at the reaction sites and moved;
    10. the surfaces moved by the flow, equation (2): the set speed plus erosion (5.1, the shear
        stress of step 6's flow) and deposition (11), and the mass they exchange with the
        suspension (9);
    11. reinitialisation of the bodies' level sets every ``solids.reinit_every`` steps;
    12. diagnostics: the first step each field went non-finite, the solves' statistics, the CFL
        numbers.

    Pure, jit-able, and differentiable in forward and reverse mode.
    """
    g, bcs = config.grid, config.boundaries
    dt = state.dt
    dtype = state.pressure.dtype
    t_new = state.t + dt

    # Solids at the end of the step: the projection enforces the new boundary. Bodies move
    # rigidly first (their shapes change after the fluid, below).
    bodies = state.bodies
    if bodies is not None and config.rigid is not None:
        fluid = rigid_mod.Fluid(g, bcs, state.pressure, state.u, params.density, params.viscosity)
        bodies = rigid_mod.advance(
            bodies, params.rigid, config.rigid, dt, params.gravity, g, config.obstacles, state.t, fluid
        )
    elif bodies is not None and config.bodies.rigid_motion:
        bodies = solid.move_frames(bodies, dt)
    solid_phi, u_solid = obstacle_fields(config, t_new, dtype, bodies)
    # Changing solids make the fractions and the projection's set-up per-step work, which XLA
    # would otherwise recompute in every kernel that reads it; still ones it hoists out of the loop.
    changing = config.solids_change
    fractions = fluid_fractions(g, bcs, solid_phi, dtype)
    if changing:
        fractions = materialise(fractions)
    flux_u = tuple(f * u + (1.0 - f) * us for f, u, us in zip(fractions, state.u, u_solid))

    # Advection.
    scalars = dict(state.scalars)
    sed = config.sediment
    for field in config.scalars:
        if not field.advect:
            continue
        if field.conservative or (sed is not None and sed.conservative and field.name == sed.field):
            # flux form: the suspended mass (or any field asked for) is conserved exactly
            scalars[field.name] = advect_conservative(scalars[field.name], g, bcs, flux_u, dt, field.name)
        else:
            scalars[field.name] = advect_cells(
                scalars[field.name], g, bcs, flux_u, dt, config.advection, config.interpolation, field.name
            )
    # Half of the last pressure gradient acts before advection and the projection supplies the
    # other half at the arrival point: the pressure then acts at both ends of each characteristic
    # (the trapezoidal rule), which removes the O(dt) splitting error of advect-then-project.
    u = state.u
    fluid_now = poisson(g, bcs, fractions)[2].astype(dtype)
    if config.pressure_predictor:
        q_half = 0.5 * state.pressure * dt / params.density
        predicted = subtract_gradient(u, q_half, g, bcs, fractions, u_solid)
        # Only across faces between cells that were fluid in the last projection and are now: a
        # cell a receding surface has just uncovered has no pressure yet, and its 0 against a
        # neighbour's pressure would be a spurious jolt.
        valid = bc.pad_cells(state.pressure_mask * fluid_now, g, bc.closed_box(g.ndim))
        u = tuple(
            jnp.where(cells_to_faces(valid, a, g.periodic[a]) > 0.999, up, jnp.where(f > 0, ua, us))
            for a, (up, ua, f, us) in enumerate(zip(predicted, u, fractions, u_solid))
        )
    u = advect_faces(u, g, bcs, flux_u, dt, config.advection, config.interpolation)

    # Sources.
    for name in config.scalar_names:
        scalars[name] = scalars[name] + dt * params.sources[name]

    # Buoyancy (Boussinesq): acceleration g (alpha rho_s - beta (T - T_ambient)).
    if config.buoyancy_density or config.buoyancy_temperature:
        b = jnp.zeros(g.shape, dtype)
        if config.buoyancy_density:
            b = b + params.buoyancy_density * scalars[config.buoyancy_density]
        if config.buoyancy_temperature:
            b = b - params.buoyancy_temperature * (
                scalars[config.buoyancy_temperature] - params.ambient_temperature
            )
        bp = bc.pad_cells(b, g, bcs)
        u = tuple(
            ua + dt * params.gravity[a] * cells_to_faces(bp, a, g.periodic[a]) for a, ua in enumerate(u)
        )
    u = bc.fix_normal_velocity(u, g, bcs)

    # Viscosity.
    solves = []  # statistics of the implicit viscosity and diffusion solves
    if config.viscosity:
        u, vstats = diffuse_velocity(
            u,
            params.viscosity * dt,
            g,
            bcs,
            fractions,
            config.viscosity_theta,
            config.diffusion_rtol,
            config.diffusion_max_iterations,
            config.pressure.vmap,
        )
        solves.append(vstats)

    # Pressure projection; the warm start is last step's pressure in the new step's units.
    share = 0.5 if config.pressure_predictor else 1.0
    q0 = share * state.pressure * dt / params.density
    u, q, pstats = project(u, g, bcs, fractions, u_solid, q0, config.pressure, keep_buffers=changing)
    pressure = q * params.density / (share * jnp.where(dt > 0, dt, 1.0))

    # Diffusion of each field.
    for field in config.scalars:
        if field.diffuse:
            scalars[field.name], dstats = diffuse_scalar(
                scalars[field.name],
                params.kappa[field.name] * dt,
                g,
                bcs,
                fractions,
                field.name,
                config.diffusion_theta,
                config.diffusion_rtol,
                config.diffusion_max_iterations,
                config.pressure.vmap,
            )
            solves.append(dstats)

    # Settling of the suspended mass (10): a conservative flux through the open faces.
    if sed is not None:
        scalars[sed.field] = sediment_law.settle(
            scalars[sed.field], dt, params.gravity, g, bcs, fractions, params.sediment, sed.hindered
        )

    # Surfaces of the bodies: every surface law of jaxerode.laws (acid's split step, then the
    # body speed, erosion, deposition and registered laws together: equation (2)), then
    # reinitialisation.
    levelset_cfl = state.levelset_cfl
    settings = config.bodies
    bubbles = state.bubbles
    if bodies is not None and config.moves_surfaces:
        surface = laws_mod.Surface(bodies, u, scalars, params, config, dt, bubbles)
        surface, moved_cfl = laws_mod.move_surfaces(surface, None)
        bodies, scalars, bubbles = surface.bodies, surface.scalars, surface.bubbles
        if moved_cfl is not None:
            levelset_cfl = moved_cfl
    if bodies is not None and config.moves_surfaces and settings.reinit_every:
        bodies = jax.lax.cond(
            (state.step + 1) % settings.reinit_every == 0,
            lambda b: solid.reinitialise(
                b, settings.reinit_iterations, settings.scheme, laws_mod.acting(config, params)
            ),
            lambda b: b,
            bodies,
        )

    k = state.step + 1
    fields = (u, pressure) + tuple(scalars[n] for n in config.scalar_names)
    if bodies is not None:
        fields = fields + (bodies.phi,)
    bad = jnp.stack(
        [
            ~functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(c)) for c in jax.tree.leaves(f)])
            for f in fields
        ]
    )
    nan_step = jnp.where((state.nan_step < 0) & bad, state.step, state.nan_step)
    return State(
        u=u,
        scalars=scalars,
        pressure=pressure,
        pressure_mask=fluid_now,
        t=t_new,
        dt=dt,
        step=k,
        pressure_iterations=pstats["num_steps"].astype(jnp.int32),
        pressure_residual=pstats["residual"].astype(dtype),
        diffusion_iterations=_worst(solves, "num_steps", jnp.int32),
        diffusion_residual=_worst(solves, "residual", dtype),
        cfl=max_speed(state.u) * dt / g.min_spacing,
        nan_step=nan_step,
        unconverged=state.unconverged
        + jnp.stack([~pstats["converged"], ~_all_converged(solves)]).astype(jnp.int32),
        bodies=bodies,
        levelset_cfl=levelset_cfl,
        bubbles=bubbles,
    )


def _worst(solves, key, dtype):
    if not solves:
        return jnp.zeros((), dtype)
    return jnp.max(jnp.stack([jnp.asarray(st[key]).astype(dtype) for st in solves]))


def _all_converged(solves):
    if not solves:
        return jnp.asarray(True)
    return jnp.all(jnp.stack([st["converged"] for st in solves]))


def make_step(config: Config):
    """``step(state, params) -> state`` for this Config, jitted."""
    return jax.jit(functools.partial(step, config=config))


CHECKPOINTS = ("chunk", "step", "none")
# Reverse-mode intermediates of one step per fluid or body cell, in float64, and what each scalar
# field past the first adds: an estimate above what benchmarks/gradient_profile.py measured (1.2 KB
# on the 2D flume, 2.5 KB on the 3D one at 32^3) and what tests/test_grid.py counts on three
# set-ups (the most per field: 8 fields with viscosity and MacCormack advection, 3.6 KB per cell).
# Half of it in float32.
BYTES_PER_CELL_STEP = 3072
BYTES_PER_CELL_FIELD = 512
# What ``checkpoint="auto"`` lets reverse mode keep of the steps' intermediates (bytes).
AUTO_BYTES = 512 * 2**20


def choices(names) -> str:
    """``'a', 'b' or 'c'``: the allowed names, for an error message."""
    quoted = [repr(n) for n in names]
    return ", ".join(quoted[:-1]) + f" or {quoted[-1]}"


def step_bytes(config: Config, state: State) -> int:
    """An estimate (bytes, meant to be high) of the intermediates reverse mode keeps for one step of
    ``state``: ``BYTES_PER_CELL_STEP`` per fluid and body cell plus ``BYTES_PER_CELL_FIELD`` per
    fluid cell and scalar field past the first, scaled to the state's float size. Per example: under
    ``jax.vmap`` the batch multiplies it."""
    cells = math.prod(config.grid.shape)
    per_cell = BYTES_PER_CELL_STEP + BYTES_PER_CELL_FIELD * max(0, len(config.scalars) - 1)
    total = cells * per_cell
    if state.bodies is not None:
        total += math.prod(state.bodies.phi.shape) * BYTES_PER_CELL_STEP
    return total * jnp.dtype(state.pressure.dtype).itemsize // 8


def auto_checkpoint(per_step: int, n_steps: int, chunk: int, budget: int = AUTO_BYTES) -> str:
    """The checkpoint mode ``rollout(checkpoint="auto")`` takes: ``"none"`` where ``n_steps`` steps'
    intermediates (``per_step`` bytes each) fit in ``budget`` bytes, else ``"chunk"`` where a chunk's
    do, else ``"step"`` (one step a chunk is ``"chunk"``: checkpointing the step again would keep
    no less and recompute it twice)."""
    if n_steps * per_step <= budget:
        return "none"
    return "chunk" if chunk == 1 or chunk * per_step <= budget else "step"


def checkpoint_plan(
    config: Config, state: State, n_steps: int, chunk: int | None = None, checkpoint: str = "auto"
) -> tuple[str, int]:
    """The checkpoint mode (``"auto"`` resolved) and the chunk (steps; default ``sqrt(n_steps)``)
    that ``rollout`` uses for these arguments."""
    if n_steps < 0:
        raise ValueError(f"rollout: n_steps must be >= 0, got {n_steps}")
    if checkpoint not in ("auto", *CHECKPOINTS):
        raise ValueError(f"rollout: checkpoint must be {choices(('auto', *CHECKPOINTS))}, got {checkpoint!r}")
    chunk = max(1, min(chunk or max(1, int(math.sqrt(max(n_steps, 1)))), max(n_steps, 1)))
    if checkpoint == "auto":
        checkpoint = auto_checkpoint(step_bytes(config, state), n_steps, chunk)
    return checkpoint, chunk


def rollout(
    state: State,
    params: Params,
    config: Config,
    n_steps: int,
    chunk: int | None = None,
    observe=None,
    checkpoint: str = "auto",
    schedule=None,
):
    """Take ``n_steps`` steps with ``lax.scan``; what reverse mode keeps is ``checkpoint``'s choice.

    With checkpoints the outer scan keeps one state per chunk and the backward pass recomputes each chunk
    (``jax.checkpoint``). With ``checkpoint="chunk"`` the recomputed chunk holds every intermediate
    of its steps at once (fastest where a step's intermediates are small); with ``"step"`` each step
    is checkpointed too, so reverse-mode memory is ``n_steps / chunk + chunk`` states plus the
    intermediates of a single step (for large grids: a 3D step at 32^3 holds 107 MB). With
    ``"none"`` no step is recomputed: reverse mode keeps every step's intermediates (memory grows
    with ``n_steps``; ``chunk`` is ignored). ``"auto"`` (the default) takes the first of ``"none"``,
    ``"chunk"`` and ``"step"`` whose intermediates fit in ``AUTO_BYTES`` by the estimate of
    ``step_bytes`` (``auto_checkpoint``): in ``benchmarks/fluid.py``'s 10-step gradient at 128^2
    that is ``"none"``, which took 0.80 to 0.83 of the time of ``"chunk"`` with semi-Lagrangian
    advection (``benchmarks/README.md``). The budget is per call and per example: a loss that sums
    several rollouts, or a ``jax.vmap`` over a batch, keeps that much for each.
    (A step's own checkpoints, around the interpolation's hat weights and the level set's
    Runge-Kutta stages, recompute in every mode.) The mode changes only what reverse mode keeps
    and recomputes: values and derivatives agree to roundoff.
    Works under ``jax.jvp`` and ``jax.grad``. With ``observe(state) -> pytree`` also returns the
    stacked observations after every step.

    With ``schedule`` (a :class:`jaxerode.timestep.Schedule` of ``n_steps`` entries) each step
    takes its entry's ``dt`` and, where it starts a frame, the frame's start time, and inactive
    entries take no step: the steps of a :class:`jaxerode.timestep.Plan`, as ``jaxerode run``
    takes them. Without it every step takes ``state.dt``.

    Returns ``state`` or ``(state, observations)``.
    """
    checkpoint, chunk = checkpoint_plan(config, state, n_steps, chunk, checkpoint)
    obs_fn = observe if observe is not None else (lambda s: None)
    advance = functools.partial(step, config=config)
    if checkpoint == "step":
        advance = jax.checkpoint(advance)
    if schedule is not None and len(schedule) != n_steps:
        raise ValueError(f"rollout: the schedule has {len(schedule)} entries for {n_steps} steps")

    def one(s, entry):
        if entry is None:
            s = advance(s, params)
        else:
            # a padding entry keeps the state as it is (a cond: no step is computed for it)
            take = lambda s: jax.lax.cond(entry.active, lambda s: advance(s, params), lambda s: s, s)  # noqa: E731
            s = entry.enter(s)
            s = take(s) if entry.any_active is None else jax.lax.cond(entry.any_active, take, lambda s: s, s)
        return s, obs_fn(s)

    # A plain scan: for "none", and for zero steps in every mode (nothing to checkpoint; the scan
    # gives the empty stack of observations).
    if checkpoint == "none" or n_steps == 0:
        state, obs = jax.lax.scan(one, state, schedule, length=n_steps)
        return state if observe is None else (state, obs)

    # Nothing inside a chunk is saved: keeping the linear solves' results does not spare their
    # recomputation (lineax's derivative rule reads the solution it computed itself), and at
    # one field per solve and step it made memory grow with n_steps.
    def scan_steps(length):
        return jax.checkpoint(lambda s, xs: jax.lax.scan(one, s, xs, length=length))

    def blocks(s, count, xs):
        return jax.lax.scan(lambda s, x: scan_steps(chunk)(s, x), s, xs, length=count)

    n_blocks, rest = divmod(n_steps, chunk)
    head = tail = None
    if schedule is not None:
        cut = n_blocks * chunk
        head = jax.tree.map(lambda x: x[:cut].reshape((n_blocks, chunk) + x.shape[1:]), schedule)
        tail = jax.tree.map(lambda x: x[cut:], schedule)
    outs = []
    if n_blocks:
        state, obs = blocks(state, n_blocks, head)
        outs.append(jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), obs))
    if rest:
        state, obs = scan_steps(rest)(state, tail)
        outs.append(obs)
    if observe is None:
        return state
    obs = jax.tree.map(lambda *xs: jnp.concatenate(xs), *outs) if len(outs) > 1 else outs[0]
    return state, obs
