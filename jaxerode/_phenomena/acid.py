"""Strong acid, paper 5.3, equations (13)-(17): a first-order surface reaction that dissolves a
metal body, consumes acid, releases heat and gas.

The reaction (the paper's Mg + 2 HCl -> MgCl2 + H2 + q, or any first-order surface reaction given
as a stoichiometry table: baking soda in acid, sodium in water) runs at each reactive body's
surface at the rate, per unit surface area,

    R = A exp(-B / T) [acid]        (moles of metal per area per time; equations 13-15)

with ``[acid]`` (moles per volume) and ``T`` (temperature units, absolute) sampled one fluid cell
outside the surface, ``A`` a surface rate constant (length/time) and ``B`` the activation
temperature ``E_a / R_gas``. Units, which the paper's ``u = -(d[Mg]/dt) n`` leaves mixed:

* the metal mass lost is ``R M`` per area per time, ``M`` the metal's molar mass. A share ``1 - e``
  of it is lost by recession: the surface moves inward at ``(1 - e) R M / rho`` (length/time),
  ``rho`` the body's density field (mass per volume) at the cell, so a less dense part of an
  inhomogeneous body dissolves faster. The share ``e`` (``etch``, per body,
  0 by default) is taken from the density field of the surface layer instead, the paper's "modify
  the density at the surface of the metal": ``d rho / dt = -2 e R M delta(phi)``, ``delta`` a
  sine-smoothed delta of half-width ``etch_width`` body cells. Because ``H - 1/2`` is odd and
  ``delta`` even, ``integral delta H dphi = 1/2``, so the factor 2 makes the layer give up exactly
  ``e R M`` per area. In a steady front the two shares settle to the density ``(1 - e) rho_0`` at
  the surface and the undisturbed speed ``R M / rho_0``; a cell that the front has passed keeps
  ``(1 - 2 e) rho_0``, so ``e`` is at most 1/2;
* per mole of metal the acid field loses ``nu_acid`` moles (16; 2 for HCl), each product field gains
  its coefficient (H2 into the gas field: 1), and the temperature field gains ``q / c`` per mole
  per volume (17), ``q`` the heat of reaction (energy per mole) and ``c`` the fluid's volumetric
  heat capacity (energy per volume per temperature unit).

Exchange is exact: the reaction moves the surface in a step of its own (operator splitting), and
the moles that reacted are the body's mass change ``(rho_old H(phi_old) - rho_new H(phi_new)) dV / M``
per body cell (the smoothed Heaviside of the mass properties), given to the fluid one fluid cell
outside the surface by the transpose of linear interpolation (see ``sediment.exchange_mass``). So
acid consumed and metal removed keep the stoichiometric ratio to roundoff, whatever the level set
does. Thermal diffusion is the temperature field's own kappa.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import bodies as solid
from .._grid import Grid
from .._settings import Constant, check, setting
from . import sampling_length
from .sediment import sample_cells, splat_cells


@dataclasses.dataclass(frozen=True)
class Reaction:
    """A first-order surface reaction as data (the stoichiometry table).

    Attributes:
        acid: the field of the reactant that the rate is first order in (moles/volume).
        acid_per_metal: moles of it consumed per mole of metal (2 for Mg + 2 HCl).
        products: ``((field, moles per mole of metal), ...)``, e.g. ``(("gas", 1.0),)`` for H2.
        temperature: the temperature field (absolute units), or None for a fixed ``T``.
    """

    acid: str = setting("acid")
    acid_per_metal: float = setting(2.0, low=0.0, low_open=True)
    products: tuple[tuple[str, float], ...] = (("gas", 1.0),)
    temperature: str | None = setting("temperature", optional=True)

    def __post_init__(self):
        object.__setattr__(self, "products", tuple((str(f), float(n)) for f, n in self.products))
        check(self)

    @property
    def fields(self) -> tuple[str, ...]:
        extra = () if self.temperature is None else (self.temperature,)
        return (self.acid,) + tuple(f for f, _ in self.products) + extra


@dataclasses.dataclass(frozen=True)
class AcidConfig:
    """Static acid settings.

    Attributes:
        reaction: the stoichiometry table.
        distance: where concentration and temperature are sampled and exchange happens, in fluid
            cells outside the surface.
        distance_m: the same in world length (overrides ``distance``; resolution-independent).
        band: body cells either side of the surface where the speed is computed.
        etch_width: half-width of the surface layer whose density the ``etch`` share lowers, in
            body cells.
    """

    reaction: Reaction = Reaction()
    distance: float = setting(1.0, low=0.0, low_open=True)
    band: float = setting(3.0, low=0.0, low_open=True)
    etch_width: float = setting(1.5, low=0.0, low_open=True)
    distance_m: float | None = setting(None, kind="float", low=0.0, low_open=True)

    def __post_init__(self):
        check(self)


# The per-body constants (``bodies[i].acid``; fit-able as ``bodies.<body>.acid.<key>``).
BODY_CONSTANTS = {
    "A": Constant(None, low=0.0, unit="length/time", transform="log", fit_range=(1e-12, 1e12)),
    "B": Constant(0.0, low=0.0, unit="temperature", transform="log", fit_range=(1.0, 1e6)),
    "molar_mass": Constant(
        1.0, low=0.0, low_open=True, unit="mass/mole", transform="log", fit_range=(1e-4, 1e3), off=1.0
    ),
    "etch": Constant(0.0, low=0.0, high=0.5, transform="bounded", fit_range=(0.0, 0.5)),
}
# The reaction's own constants (``[acid]``; fit-able as ``acid.<key>``).
CONSTANTS = {
    "heat": Constant(0.0, unit="energy/mole"),
    "heat_capacity": Constant(
        1.0,
        low=0.0,
        low_open=True,
        unit="energy/(volume temperature)",
        transform="log",
        fit_range=(1e-3, 1e9),
    ),
    "temperature": Constant(
        300.0, low=0.0, low_open=True, unit="temperature", transform="log", fit_range=(1.0, 1e5)
    ),
}


class AcidParams(eqx.Module):
    """The reaction constants (all differentiable).

    Attributes:
        A: ``(capacity,)`` Arrhenius constant of each body's surface (length/time); 0 = inert.
        B: ``(capacity,)`` activation temperature (temperature units).
        molar_mass: ``(capacity,)`` molar mass of the metal (mass/mole).
        etch: ``(capacity,)`` share of the dissolved metal taken from the surface layer's density
            rather than by recession (dimensionless, 0 to 1/2).
        heat: heat of reaction q per mole of metal (energy/mole).
        heat_capacity: volumetric heat capacity of the fluid (energy/(volume temperature)).
        temperature: the temperature used where ``Reaction.temperature`` is None.
    """

    A: Float[Array, " b"]
    B: Float[Array, " b"]
    molar_mass: Float[Array, " b"]
    etch: Float[Array, " b"]
    heat: Float[Array, ""]
    heat_capacity: Float[Array, ""]
    temperature: Float[Array, ""]


def make_params(
    capacity: int,
    A=BODY_CONSTANTS["A"].off,
    B=BODY_CONSTANTS["B"].default,
    molar_mass=BODY_CONSTANTS["molar_mass"].default,
    etch=BODY_CONSTANTS["etch"].default,
    heat=CONSTANTS["heat"].default,
    heat_capacity=CONSTANTS["heat_capacity"].default,
    temperature=CONSTANTS["temperature"].default,
    dtype=None,
) -> AcidParams:
    """AcidParams with ``A``, ``B``, ``molar_mass`` and ``etch`` broadcast to ``capacity`` bodies
    (the defaults are ``BODY_CONSTANTS``' and ``CONSTANTS``'; ``A`` 0: inert)."""
    dtype = jnp.result_type(float) if dtype is None else dtype

    def per_body(v, name):
        return solid.per_body(v, capacity, f"acid.{name}", dtype)

    def scalar(v, name):
        v = jnp.asarray(v, dtype)
        if v.shape != ():
            raise ValueError(f"acid.{name} must be a number, got shape {v.shape}")
        return v

    return AcidParams(
        per_body(A, "A"),
        per_body(B, "B"),
        per_body(molar_mass, "molar_mass"),
        per_body(etch, "etch"),
        scalar(heat, "heat"),
        scalar(heat_capacity, "heat_capacity"),
        scalar(temperature, "temperature"),
    )


def rate_constant(A, B, T):
    """Arrhenius ``k = A exp(-B / T)`` (equation 14; A's units), ``T`` clipped above zero."""
    return A * jnp.exp(-B / jnp.maximum(T, 1e-12))


def _flux(bodies: solid.Bodies, scalars, grid: Grid, params: AcidParams, config: AcidConfig):
    """``R M`` (mass per world area per time) at every body cell, from the acid and temperature
    one fluid cell outside its nearest surface point, and the band mask where the laws act."""
    d = bodies.ndim
    pad = (1,) * d
    points, _ = solid.surface_points(bodies, sampling_length(config, grid))
    acid = jnp.maximum(sample_cells(scalars[config.reaction.acid], grid, points), 0.0)
    if config.reaction.temperature is None:
        temp = params.temperature
    else:
        temp = sample_cells(scalars[config.reaction.temperature], grid, points)
    k = rate_constant(params.A.reshape((-1,) + pad), params.B.reshape((-1,) + pad), temp)
    h = jnp.min(bodies.spacing, axis=1).reshape((-1,) + pad)
    near = (jnp.abs(bodies.phi) < config.band * h) & bodies.active.reshape((-1,) + pad)
    return k * acid * params.molar_mass.reshape((-1,) + pad), near


def _recession_speed(bodies, flux, near, params):
    d = bodies.ndim
    pad = (1,) * d
    # The density that a recession of the front takes: rho weighted by the derivative of the mass
    # weight H along the normal through the front (9 samples at half-cell steps over its support),
    # so that the mass removed, the sum of rho dH, is the flux even where etching has made rho vary
    # across the layer. One speed along each normal also keeps |grad phi| = 1 between
    # reinitialisations (a cell's own rho would not: the etched outer cells would race ahead).
    h = jnp.min(bodies.spacing, axis=1).reshape((-1,) + pad + (1,))
    front, n = solid.surface_points(bodies, 0.0)
    scale = bodies.frame.scale.reshape((-1,) + pad + (1,))
    total = 0.0
    weights = 0.0
    for k in range(-4, 5):
        offset = 0.5 * k  # body cells along the outward normal
        w = _mass_weight_slope(offset)
        rho_k = solid.sample_own(bodies, front + offset * h * scale * n, "density")
        total = total + w * rho_k
        weights = weights + w
    rho = jnp.maximum(total / weights, 1e-30)
    speed = (1.0 - params.etch.reshape((-1,) + pad)) * flux / rho
    return jnp.where(near, -speed, 0.0)


def _mass_weight_slope(offset: float) -> float:
    """``-dH/dphi`` of ``bodies.inside_fraction`` (width one cell) at ``offset`` cells, in 1/cells."""

    def slope(x, w):
        return 0.0 if abs(x) >= w else (1.0 + math.cos(math.pi * x / w)) / (2.0 * w)

    return (4.0 * slope(offset, 1.0) - slope(offset, 2.0)) / 3.0


def surface_speed(bodies: solid.Bodies, scalars, grid: Grid, params: AcidParams, config: AcidConfig):
    """Normal speed ``-(1 - e) R M / rho`` (world length/time) at the body cells near each surface,
    0 elsewhere; ``R = A exp(-B/T) [acid]`` with acid and temperature sampled one fluid cell
    outside the surface."""
    flux, near = _flux(bodies, scalars, grid, params, config)
    return _recession_speed(bodies, flux, near, params)


def react(bodies: solid.Bodies, scalars, grid: Grid, params: AcidParams, config: AcidConfig, dt):
    """The reaction's effect on the bodies over ``dt`` (time), before the surfaces move: the bodies
    with the surface layer's density lowered by ``2 e R M delta(phi) dt`` (mass/world volume, never
    below zero), and the normal speed ``-(1 - e) R M / rho`` of their surfaces (world
    length/time) computed from that lowered density, ``(capacity, *shape)``.

    The density goes first so that the recession's ``rho dH`` uses what the layer still holds; in
    the other order a cell's etched and receded parts would overlap by ``drho dH`` and the body
    would lose too little (9% of the etched share at 0.07 cells of recession per step).
    """
    pad = (1,) * bodies.ndim
    flux, near = _flux(bodies, scalars, grid, params, config)
    h = jnp.min(bodies.spacing, axis=1).reshape((-1,) + pad)
    scale = bodies.frame.scale.reshape((-1,) + pad)
    w = config.etch_width * h * scale
    x = jnp.clip(bodies.phi * scale / w, -1.0, 1.0)
    delta = (1.0 + jnp.cos(jnp.pi * x)) / (2.0 * w)  # world length^-1; 0 at |phi| >= w
    rate = jnp.where(near, 2.0 * params.etch.reshape((-1,) + pad) * flux * delta, 0.0)
    etched = eqx.tree_at(lambda b: b.density, bodies, jnp.maximum(bodies.density - rate * dt, 0.0))
    return etched, _recession_speed(etched, flux, near, params)


def exchange(
    before: solid.Bodies, after: solid.Bodies, scalars, grid: Grid, params: AcidParams, config: AcidConfig
):
    """Consume acid, add products and heat for the metal that dissolved between ``before`` and
    ``after`` (equations 16-17), exactly in the stoichiometric ratio. Returns the new fields, the
    moles of metal that reacted at each body cell ``(capacity, *shape)`` and the world points
    where they were exchanged ``(capacity, *shape, d)``."""
    d = before.ndim
    pad = (1,) * d
    cell = jnp.prod(before.spacing, axis=1) * before.frame.scale**d
    h_old = jax.vmap(solid.inside_fraction)(before.phi, before.spacing)
    h_new = jax.vmap(solid.inside_fraction)(after.phi, after.spacing)
    mass = (before.density * h_old - after.density * h_new) * cell.reshape((-1,) + pad)
    moles = jnp.where(before.active.reshape((-1,) + pad), mass / params.molar_mass.reshape((-1,) + pad), 0.0)
    points, _ = solid.surface_points(after, sampling_length(config, grid))
    dtype = scalars[config.reaction.acid].dtype
    per_volume = splat_cells(moles, grid, points, dtype) / grid.cell_volume
    out = dict(scalars)
    r = config.reaction
    out[r.acid] = out[r.acid] - r.acid_per_metal * per_volume
    for field, nu in r.products:
        out[field] = out[field] + nu * per_volume
    if r.temperature is not None:
        out[r.temperature] = out[r.temperature] + params.heat / params.heat_capacity * per_volume
    return out, moles, points
