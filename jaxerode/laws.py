"""Surface laws: what moves the bodies' surfaces and trades mass with the fluid, as one list.

A surface law is a small static object (a frozen dataclass, hashable, so it can sit in the
static :class:`~jaxerode.Config`) with up to four parts, each a pure JAX function of a
:class:`Surface` context:

* ``normal_speed``: a normal speed ``(capacity, *body_shape)`` (world length/time, positive grows
  the body, equation 2);
* ``velocity``: a surface velocity ``(capacity, d, *body_shape)`` (local axes, world length/time);
* ``exchange``: what the fields gain or lose for the material that moved (mass conservation);
* ``record``: its per-frame entries in ``summary.json`` (host side).

The step (:func:`jaxerode.step`), the stability bound (:func:`jaxerode.timestep.levelset_rates`,
which sums the same speeds, so a law cannot escape it), the summary and ``fitting`` all iterate
:func:`surface_laws`. Laws whose ``split`` is true take a split step of their own, in order (the
acid's reaction: its exchange must match the metal it dissolved exactly); the others' speeds and
velocities are summed and move the surfaces together, then their exchanges run in order.

The built-in laws are :class:`SetSpeed` (``bodies[i].speed``), :class:`Erosion` (paper 5.1),
:class:`Deposition` (5.2) and :class:`Acid` (5.3). A new law subclasses :class:`SurfaceLaw`, gives
its per-body constants (``constants``: the scene keys of its ``[bodies.<name>]`` table, their
defaults, ranges and units; they arrive in ``Params.laws[name][key]`` as ``(capacity,)`` arrays and
are fit-able as ``bodies.<body>.<name>.<key>``) and is registered with :func:`register`; see
``docs/surface-laws.md`` for a worked example.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar

import jax.numpy as jnp
import numpy as np

from . import bodies as solid
from ._phenomena import acid as acid_law
from ._phenomena import bubbles as bubble_law
from ._phenomena import erosion as erosion_law
from ._phenomena import sediment as sediment_law
from ._settings import Constant


@dataclasses.dataclass(frozen=True)
class Surface:
    """What a law may read, inside the jitted step (arrays are traced).

    Attributes:
        bodies: the bodies (after their rigid motion).
        u: the MAC velocity at the end of the step's fluid stages (length/time).
        scalars: the fields by name.
        params: the step's :class:`~jaxerode.Params`.
        config: the step's :class:`~jaxerode.Config`.
        dt: the step (time).
        bubbles: the bubbles (or None).
    """

    bodies: Any
    u: tuple
    scalars: dict
    params: Any
    config: Any
    dt: Any
    bubbles: Any = None

    def replace(self, **changes) -> Surface:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class SurfaceLaw(abc.ABC):
    """A law that moves body surfaces (see the module docstring). Subclasses are frozen
    dataclasses; ``name`` is the scene table (``[bodies.<name>]``) and the key of
    ``Params.laws``."""

    name: ClassVar[str]
    split: ClassVar[bool] = False
    constants: ClassVar[dict[str, Constant]] = {}

    def moves(self) -> bool:
        """Whether the law moves surfaces at all (deposition without ground bodies only exchanges)."""
        return True

    def normal_speed(self, s: Surface):
        """``(capacity, *body_shape)`` normal speed (world length/time), or None."""
        return None

    def velocity(self, s: Surface):
        """``(capacity, d, *body_shape)`` surface velocity (local axes, world length/time), or None."""
        return None

    def exchange(self, before, s: Surface) -> Surface:
        """``s`` with what the fields gain or lose for the change from ``before`` to ``s.bodies``."""
        return s

    def split_step(self, s: Surface) -> tuple[Surface, Any]:
        """A split law's own step: ``(s, levelset_cfl)`` with the bodies moved (and the exchange
        done). The default moves the surfaces by :meth:`normal_speed` and :meth:`velocity` and
        calls :meth:`exchange`."""
        before = s.bodies
        bodies, cfl = solid.advance_surfaces(
            s.bodies, self.normal_speed(s), s.dt, s.config.bodies, self.velocity(s)
        )
        return self.exchange(before, s.replace(bodies=bodies)), cfl

    def bound_speed(self, s: Surface):
        """The normal speed the stability bound counts (default :meth:`normal_speed`)."""
        return self.normal_speed(s)

    def record(self, host, scene, bodies: dict) -> dict:
        """Per-frame entries of ``summary.json`` (default none): ``host`` is the frame's State on
        the host, ``bodies`` the frame's body records (name -> volume, mass, centre)."""
        return {}


# ---------------------------------------------------------------------------------------------
# The built-in laws.


@dataclasses.dataclass(frozen=True)
class SetSpeed(SurfaceLaw):
    """Each body's own constant normal speed (``bodies[i].speed``, ``Params.body_speed``)."""

    name: ClassVar[str] = "speed"

    def normal_speed(self, s: Surface):
        d = s.bodies.ndim
        return jnp.broadcast_to(s.params.body_speed.reshape((-1,) + (1,) * d), s.bodies.phi.shape)


@dataclasses.dataclass(frozen=True)
class Erosion(SurfaceLaw):
    """Erosion (paper 5.1, equations 7-9): the flow's shear stress wears the surfaces away."""

    name: ClassVar[str] = "erosion"
    constants: ClassVar[dict[str, Constant]] = erosion_law.CONSTANTS
    config: erosion_law.ErosionConfig = None

    def normal_speed(self, s: Surface):
        cfg = s.config
        return erosion_law.erosion_speed(
            s.bodies, s.u, cfg.grid, cfg.boundaries, s.params.erosion, self.config
        )


@dataclasses.dataclass(frozen=True)
class Deposition(SurfaceLaw):
    """Sedimentation (paper 5.2): ground bodies rise against gravity where the suspension settles
    (equation 11), and what any body loses or gains goes into or out of the suspension."""

    name: ClassVar[str] = "sediment"
    config: sediment_law.SedimentConfig = None

    def moves(self) -> bool:
        return bool(self.config.ground)

    def velocity(self, s: Surface):
        sed = self.config
        if not sed.ground:
            return None
        return sediment_law.deposition_velocity(
            s.bodies, s.scalars[sed.field], s.params.gravity, s.config.grid, s.params.sediment, sed
        )

    def record(self, host, scene, bodies: dict) -> dict:
        """The sediment budget: suspended and ground mass (mass), flows in and out (mass/time)."""
        sed = self.config
        into, out = sediment_law.boundary_fluxes(host, scene.config, scene.params)
        suspended = np.sum(host.scalars[sed.field], dtype=np.float64) * scene.config.grid.cell_volume
        return {
            "sediment": {
                "suspended_mass": float(suspended),
                "ground_mass": sum(
                    (bodies[b.name]["mass"] for b in scene.bodies if b.slot in sed.ground), 0.0
                ),
                "inflow_rate": into,
                "outflow_rate": out,
            }
        }

    def exchange(self, before, s: Surface) -> Surface:
        sed = self.config
        if not sed.exchange:
            return s
        scalars = dict(s.scalars)
        scalars[sed.field] = sediment_law.exchange_mass(
            before, s.bodies, scalars[sed.field], s.config.grid, sed
        )
        return s.replace(scalars=scalars)


@dataclasses.dataclass(frozen=True)
class Acid(SurfaceLaw):
    """Strong acid (paper 5.3, equations 13-17) in a split step of its own: the reaction lowers
    the surface layer's density, recedes the surfaces, and exchanges acid, heat and products in the
    stoichiometric ratio; its gas is born as bubbles (paper 7) with ``bubbles``."""

    name: ClassVar[str] = "acid"
    split: ClassVar[bool] = True
    constants: ClassVar[dict[str, Constant]] = acid_law.BODY_CONSTANTS
    config: acid_law.AcidConfig = None
    bubbles: bubble_law.BubbleConfig | None = None

    def record(self, host, scene, bodies: dict) -> dict:
        """The bubble counts (alive, born and dropped for lack of slots), with bubbles."""
        b = host.bubbles
        if b is None:
            return {}
        return {"bubbles": {"alive": int(np.sum(b.alive)), "born": int(b.born), "dropped": int(b.dropped)}}

    def bound_speed(self, s: Surface):
        # the reaction's own split step, counted with the flow's: a bound on both
        return acid_law.surface_speed(s.bodies, s.scalars, s.config.grid, s.params.acid, self.config)

    def split_step(self, s: Surface):
        cfg, acid = s.config, self.config
        before = s.bodies
        bodies, speed = acid_law.react(s.bodies, s.scalars, cfg.grid, s.params.acid, acid, s.dt)
        bodies, cfl = solid.advance_surfaces(bodies, speed, s.dt, cfg.bodies)
        scalars, moles, sites = acid_law.exchange(before, bodies, s.scalars, cfg.grid, s.params.acid, acid)
        bubbles = s.bubbles
        if self.bubbles is not None:
            gas = sum(nu for f, nu in acid.reaction.products if f == self.bubbles.gas)
            bubbles = bubble_law.update(
                s.bubbles,
                gas * moles,
                sites,
                s.u,
                cfg.grid,
                cfg.boundaries,
                s.params.gravity,
                s.params.bubble_rise_speed,
                s.dt,
                self.bubbles,
            )
        return s.replace(bodies=bodies, scalars=scalars, bubbles=bubbles), cfl


# ---------------------------------------------------------------------------------------------
# The list, and the registry of laws a scene file may name.

REGISTRY: dict[str, type[SurfaceLaw]] = {}
BUILT_IN = ("speed", "erosion", "sediment", "acid")


def register(law: type[SurfaceLaw]) -> type[SurfaceLaw]:
    """Make ``law`` (a :class:`SurfaceLaw` subclass with a ``name`` and ``constants``) known to the
    scene loader: a body's ``[bodies.<name>]`` table turns it on. Returns ``law`` (a decorator)."""
    if not (isinstance(law, type) and issubclass(law, SurfaceLaw)):
        raise TypeError(f"register: {law!r} is not a SurfaceLaw subclass")
    name = getattr(law, "name", None)
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"register: {law.__name__}.name must be an identifier, got {name!r}")
    if name in BUILT_IN or (name in REGISTRY and REGISTRY[name] is not law):
        raise ValueError(f"register: a surface law named {name!r} exists already")
    REGISTRY[name] = law
    return law


def law_class(name: str) -> type[SurfaceLaw] | None:
    """The law whose scene table is ``[bodies.<name>]``: a built-in one or a registered one."""
    built_in = {"speed": SetSpeed, "erosion": Erosion, "sediment": Deposition, "acid": Acid}
    return built_in.get(name) or REGISTRY.get(name)


def surface_laws(config) -> tuple[SurfaceLaw, ...]:
    """The laws that act in ``config``'s step, in the step's order: the split laws (acid), then
    the body's own speed, erosion, deposition and the registered laws (``Config.laws``)."""
    if config.bodies is None:
        return ()
    out: list[SurfaceLaw] = []
    if config.acid is not None:
        out.append(Acid(config.acid, config.bubbles))
    out.extend(law for law in config.laws if law.split)
    flow: list[SurfaceLaw] = [SetSpeed()]
    if config.erosion is not None:
        flow.append(Erosion(config.erosion))
    if config.sediment is not None:
        flow.append(Deposition(config.sediment))
    flow.extend(law for law in config.laws if not law.split)
    return tuple(out) + tuple(flow)


def flow_moves(config) -> bool:
    """Whether the summed (non-split) laws move the surfaces: a body speed, erosion, deposition
    on ground bodies or a registered law."""
    if config.bodies is None:
        return False
    others = (law for law in surface_laws(config) if not law.split and not isinstance(law, SetSpeed))
    return config.bodies.move_surfaces or any(law.moves() for law in others)


def acting(config, params):
    """Per body slot (``(capacity,)`` bools), whether a surface law can move its surface: a
    nonzero speed, erosion ``k``, acid ``A``, a ground body of deposition, or any registered law.
    Only those are reinitialised: reinitialising a surface nothing moves can only shift it (a
    pillar's top under a resting block)."""
    cap = config.bodies.capacity
    out = jnp.zeros((cap,), bool)
    if params.body_speed is not None:
        out = out | (params.body_speed != 0)
    if config.erosion is not None and params.erosion is not None:
        out = out | (params.erosion.k > 0)
    if config.acid is not None and params.acid is not None:
        out = out | (params.acid.A > 0)
    if config.sediment is not None:
        out = out | jnp.asarray(np.isin(np.arange(cap), config.sediment.ground))
    if config.laws:
        out = jnp.ones((cap,), bool)
    return out


def _sum(parts):
    parts = [p for p in parts if p is not None]
    if not parts:
        return None
    total = parts[0]
    for p in parts[1:]:
        total = total + p
    return total


def move_surfaces(s: Surface, levelset_cfl):
    """Every law's motion of the surfaces over one step (the step's surface stages): each split
    law's own step, then the summed speeds and velocities of the others in one motion and their
    exchanges. Returns ``(s, levelset_cfl)``, the largest level-set CFL number of the motions."""
    laws = surface_laws(s.config)
    for law in laws:
        if law.split:
            s, cfl = law.split_step(s)
            levelset_cfl = cfl if levelset_cfl is None else jnp.maximum(levelset_cfl, cfl)
    if flow_moves(s.config):
        flow = [law for law in laws if not law.split]
        speed = _sum([law.normal_speed(s) for law in flow])
        velocity = _sum([law.velocity(s) for law in flow])
        before = s.bodies
        bodies, cfl = solid.advance_surfaces(s.bodies, speed, s.dt, s.config.bodies, velocity)
        levelset_cfl = cfl if levelset_cfl is None else jnp.maximum(levelset_cfl, cfl)
        s = s.replace(bodies=bodies)
        for law in flow:
            s = law.exchange(before, s)
    return s, levelset_cfl


def bound_motion(s: Surface):
    """``(speed, velocity)`` that the stability bound counts: the sums over every law's
    :meth:`SurfaceLaw.bound_speed` and :meth:`SurfaceLaw.velocity` (either may be None)."""
    laws = surface_laws(s.config)
    # the summed laws first, then the split ones: the order the speeds have always been added in
    laws = [law for law in laws if not law.split] + [law for law in laws if law.split]
    return _sum([law.bound_speed(s) for law in laws]), _sum([law.velocity(s) for law in laws])
