"""Sedimentation, paper 5.2, equations (10)-(11): suspended mass that settles and deposits.

The suspended mass is one of the scalar fields (``SedimentConfig.field``, mass per volume). It is
carried by the fluid like any field, and in addition

* **settles** with the velocity of equation (10), ``u_s = (2/9) r^2 (rho_s - rho_f) / mu g f(c)``,
  ``c = S / rho_s`` the local volume fraction, as a conservative first-order upwind flux
  ``S u_s`` through the open part of each face (the face fluid fractions): no mass enters a solid
  or crosses a closed wall, and settling alone conserves the field's mass exactly;
* **is deposited** on the ground bodies (``SedimentConfig.ground``): each ground surface moves
  against gravity with the velocity of equation (11), ``-u_s S / rho_ground``, with ``S`` and ``u_s``
  taken one fluid cell outside the surface (as erosion samples the flow);
* **receives** the mass that erosion removes.

Mass exchange between bodies and the field is exact by construction: the mass a body gains or
loses in a step is ``rho (H(phi_new) - H(phi_old)) dV`` per body cell (``H`` the smoothed Heaviside
of :func:`jaxerode.bodies.mass_properties`), and that mass is taken from or given to the fluid one
fluid cell outside the surface by the transpose of linear interpolation (a splat whose weights sum
to one). So solid mass (smoothed) + suspended mass is conserved up to the reinitialisation's small
drift and to mass splatted past the domain's edge (clamped onto the edge cells, so kept).

Hindered settling: ``hindered="paper"`` is the paper's ``f(c) = 1 - (c / c_max)^n``;
``"richardson_zaki"`` the classic ``(1 - c / c_max)^n``. Both with ``c`` clipped to ``[0, c_max]``.

Units: ``radius`` length, densities mass/length^3, ``viscosity`` the fluid's *dynamic* viscosity
mu (mass / (length time)), gravity length/time^2.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import bodies as solid
from .._boundary import Boundaries
from .._grid import Grid, divergence, take
from .._settings import Constant, check, defaults, setting
from . import sampling_length

HINDERED = ("paper", "richardson_zaki")


@dataclasses.dataclass(frozen=True)
class SedimentConfig:
    """Static sedimentation settings.

    Attributes:
        field: the scalar field holding the suspended mass (mass/length^3).
        hindered: ``"paper"`` or ``"richardson_zaki"`` hindered-settling function.
        ground: body slots that catch sediment (their surfaces grow against gravity, eq. 11).
        exchange: bodies whose mass changes go to or come from the field (erosion suspends, deposition
            takes); default: every body.
        distance: where the field is sampled and mass is exchanged, in fluid cells outside the surface.
        distance_m: the same in world length (overrides ``distance``; resolution-independent).
        conservative: carry the field with the flow in flux form (first-order upwind, mass
            conserved exactly) rather than with ``Config.advection`` (not conservative).
    """

    field: str = setting("sediment")
    hindered: str = setting("paper", choices=HINDERED)
    ground: tuple[int, ...] = ()
    exchange: bool = setting(True)
    distance: float = setting(1.0, low=0.0, low_open=True)
    conservative: bool = setting(True)
    distance_m: float | None = setting(None, kind="float", low=0.0, low_open=True)

    def __post_init__(self):
        object.__setattr__(self, "ground", tuple(int(i) for i in self.ground))
        check(self)


# The settling constants (``[sediment]``; fit-able as ``sediment.<key>``): fine sand in water, SI
# units, and the paper's c_max and n.
CONSTANTS = {
    "radius": Constant(1e-4, low=0.0, low_open=True, unit="length", transform="log", fit_range=(1e-7, 1e-1)),
    "particle_density": Constant(
        2650.0, low=0.0, low_open=True, unit="mass/length^3", transform="log", fit_range=(1.0, 1e5)
    ),
    "fluid_density": Constant(
        1000.0, low=0.0, low_open=True, unit="mass/length^3", transform="log", fit_range=(1e-2, 1e5)
    ),
    "viscosity": Constant(
        1e-3, low=0.0, low_open=True, unit="mass/(length time)", transform="log", fit_range=(1e-7, 1e3)
    ),
    "c_max": Constant(0.7, low=0.0, high=1.0, low_open=True, transform="bounded", fit_range=(0.0, 1.0)),
    "n": Constant(5.0, low=0.0, low_open=True, transform="log", fit_range=(0.1, 20.0)),
}


class SedimentParams(eqx.Module):
    """Settling constants (all differentiable).

    Attributes:
        radius: particle radius r (length).
        particle_density: rho_s (mass/length^3).
        fluid_density: rho_f (mass/length^3).
        viscosity: dynamic viscosity mu of the fluid (mass/(length time)).
        c_max: maximum volume fraction (0.7 in the paper).
        n: hindered-settling exponent (5 in the paper).
    """

    radius: Float[Array, ""]
    particle_density: Float[Array, ""]
    fluid_density: Float[Array, ""]
    viscosity: Float[Array, ""]
    c_max: Float[Array, ""]
    n: Float[Array, ""]


def make_params(dtype=None, **values) -> SedimentParams:
    """SedimentParams from ``values`` (``radius``, ``particle_density``, ``fluid_density``,
    ``viscosity``, ``c_max``, ``n``; the rest ``CONSTANTS``' defaults: fine sand in water)."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    for k in values:
        if k not in CONSTANTS:
            raise TypeError(f"sediment.make_params: unknown constant {k!r}; known: {', '.join(CONSTANTS)}")
    out = {}
    for k, v in {**defaults(CONSTANTS), **values}.items():
        a = jnp.asarray(v, dtype)
        if a.shape != ():
            raise ValueError(f"sediment.{k} must be a number, got shape {a.shape}")
        out[k] = a
    return SedimentParams(**out)


def hindrance(c, params: SedimentParams, hindered: str):
    """Hindered-settling factor f(c) (dimensionless), c the particle volume fraction."""
    x = jnp.clip(c / params.c_max, 0.0, 1.0)
    if hindered == "paper":
        return 1.0 - x**params.n
    if hindered == "richardson_zaki":
        return (1.0 - x) ** params.n
    raise ValueError(f"hindered-settling function must be one of {HINDERED}, got {hindered!r}")


def settling_speed(S, gravity, params: SedimentParams, hindered: str = "paper"):
    """Magnitude of equation (10) at suspended mass density ``S`` (length/time, along gravity)."""
    g = jnp.sqrt(jnp.sum(gravity * gravity))
    stokes = (
        2.0 / 9.0 * params.radius**2 * (params.particle_density - params.fluid_density) / params.viscosity * g
    )
    return stokes * hindrance(S / params.particle_density, params, hindered)


def _peak_fraction(params: SedimentParams, hindered: str):
    """Volume fraction c* at which the settling flux c f(c) peaks (d/dc [c f(c)] = 0)."""
    if hindered == "paper":
        return params.c_max * (1.0 / (params.n + 1.0)) ** (1.0 / params.n)
    return params.c_max / (params.n + 1.0)


def settle(S, dt, gravity, grid: Grid, bcs: Boundaries, fractions, params: SedimentParams, hindered: str):
    """Move the suspended mass ``S`` by its settling velocity for ``dt`` (time), conservatively.

    The settling flux ``F(S) = S u_s(S)`` rises and then falls with the concentration (hindered
    settling), so plain upwinding by the direction of gravity is wrong where ``F`` decreases.
    Each face takes Godunov's flux for such a flux, ``min(F(min(S_up, S*)), F(max(S_down, S*)))``
    (the upstream cell's demand and the downstream cell's supply, ``S*`` the peak), times its open
    fraction: closed walls and solid faces pass nothing, open sides let the outgoing flux leave.
    First order; stable for ``|u_s| dt / h <= 1``.
    """
    gnorm = jnp.sqrt(jnp.sum(gravity * gravity)) + 1e-30
    peak = params.particle_density * _peak_fraction(params, hindered)

    def flux(x):
        return x * settling_speed(x, gravity, params, hindered)

    demand = flux(jnp.minimum(S, peak))
    supply = flux(jnp.maximum(S, peak))
    fluxes = []
    for a in range(grid.ndim):
        ga = gravity[a] / gnorm
        f = fractions[a]
        n = S.shape[a]
        down = ga > 0  # settling towards +a
        # face i lies between cells i - 1 and i
        if grid.periodic[a]:
            d_lo, s_lo = jnp.roll(demand, 1, axis=a), jnp.roll(supply, 1, axis=a)
            d_hi, s_hi = demand, supply
        else:
            d_lo, s_lo = take(demand, a, 0, n - 1), take(supply, a, 0, n - 1)
            d_hi, s_hi = take(demand, a, 1, n), take(supply, a, 1, n)
        face = jnp.where(down, jnp.minimum(d_lo, s_hi), -jnp.minimum(d_hi, s_lo)) * jnp.abs(ga)
        if not grid.periodic[a]:
            lo_side, hi_side = bcs[a]
            zero = jnp.zeros_like(take(S, a, 0, 1))
            # open sides pass what leaves (the inner cell's demand) and let nothing in
            lo = (
                -take(demand, a, 0, 1) * jnp.abs(ga) * (1.0 - down.astype(S.dtype))
                if lo_side.kind == "open"
                else zero
            )
            hi = (
                take(demand, a, n - 1, n) * jnp.abs(ga) * down.astype(S.dtype)
                if hi_side.kind == "open"
                else zero
            )
            face = jnp.concatenate([lo, face, hi], axis=a)
        fluxes.append(face * f)
    return S - dt * divergence(tuple(fluxes), grid.spacing, grid.periodic)


def _fluid_coords(grid: Grid, points):
    return [(points[..., a] - grid.origin[a]) / grid.spacing[a] - 0.5 for a in range(grid.ndim)]


def sample_cells(values, grid: Grid, points):
    """A fluid cell field at world ``points`` (multilinear, clamped to the grid)."""
    return solid._interp(values, _fluid_coords(grid, points))


def splat_cells(amounts, grid: Grid, points, dtype):
    """Spread ``amounts`` at world ``points`` onto the fluid cells: the transpose of
    :func:`sample_cells` (weights sum to one, so the total is kept). Returns a cell field."""
    zero = jnp.zeros(grid.shape, dtype)
    (out,) = jax.linear_transpose(lambda v: sample_cells(v, grid, points), zero)(amounts.astype(dtype))
    return out


def deposition_velocity(
    bodies: solid.Bodies,
    S,
    gravity,
    grid: Grid,
    params: SedimentParams,
    config: SedimentConfig,
    band: float = 3.0,
):
    """Equation (11) at every body cell near a ground surface: the velocity ``-u_s S / rho_ground``
    (against gravity; world length/time) in each body's local axes, ``(capacity, d, *shape)``; zero
    on bodies that are not ground and away from the surface."""
    d = bodies.ndim
    pad = (1,) * d
    points, n = solid.surface_points(bodies, sampling_length(config, grid))
    s_out = sample_cells(S, grid, points)
    w = settling_speed(s_out, gravity, params, config.hindered)
    rho_g = jnp.maximum(bodies.density, 1e-30)
    up_world = -gravity / (jnp.sqrt(jnp.sum(gravity * gravity)) + 1e-30)
    # sediment lands on surfaces that face up; an overhang's underside catches nothing
    facing = jnp.maximum(jnp.einsum("b...i,i->b...", n, up_world), 0.0)
    rise = w * s_out / rho_g * jnp.where(facing > 0, 1.0, 0.0)  # speed against gravity
    up_local = jnp.einsum("bji,j->bi", bodies.frame.rotation, up_world)  # rotation^T up
    is_ground = jnp.zeros(bodies.capacity, bool)
    for i in config.ground:
        is_ground = is_ground.at[i].set(True)
    h = jnp.min(bodies.spacing, axis=1).reshape((-1,) + pad)
    near = (jnp.abs(bodies.phi) < band * h) & (is_ground & bodies.active).reshape((-1,) + pad)
    rise = jnp.where(near, rise, 0.0)
    return up_local.reshape(up_local.shape + pad) * rise[:, None]


def exchange_mass(
    before: solid.Bodies, after: solid.Bodies, S, grid: Grid, config: SedimentConfig, width=1.0
):
    """Move the mass the bodies lost (gained) between ``before`` and ``after`` into (out of) the
    suspended field ``S``, one fluid cell outside each surface. Exact: the field gains what the
    bodies' smoothed mass lost. Returns the new ``S`` (mass/length^3)."""
    d = before.ndim
    pad = (1,) * d

    def inside(phi, h):
        return solid.inside_fraction(phi, h, width)

    cell = jnp.prod(before.spacing, axis=1) * before.frame.scale**d  # world volume per body cell
    h_old = jax.vmap(inside)(before.phi, before.spacing)
    h_new = jax.vmap(inside)(after.phi, after.spacing)
    lost = before.density * (h_old - h_new) * cell.reshape((-1,) + pad)
    lost = jnp.where(before.active.reshape((-1,) + pad), lost, 0.0)
    points, _ = solid.surface_points(after, sampling_length(config, grid))
    gained = splat_cells(lost, grid, points, S.dtype)
    return S + gained / grid.cell_volume


def boundary_fluxes(host, config, params) -> tuple[float, float]:
    """The suspended sediment's mass flow (mass/s, mass/(length s) in 2D) through the domain's sides
    at this instant: ``(into the domain through the inflows, out through the open sides)``.

    An inflow carries its ``values`` entry for the field at the boundary faces' normal velocity; an
    open side carries the next cell's concentration at the outward velocity (inflow through an open
    side counts as negative outflow), plus the settling flux ``S u_s`` where gravity points out of it.
    Host side (NumPy), for the summary: ``host`` is a State on the host, ``config`` and ``params``
    the run's Config and Params.
    """
    sed, g = config.sediment, config.grid
    S = np.asarray(host.scalars[sed.field], np.float64)
    gravity = np.asarray(params.gravity, np.float64)
    gnorm = float(np.linalg.norm(gravity)) or 1.0
    into = out = 0.0
    for a in range(g.ndim):
        if g.periodic[a]:
            continue
        area = math.prod(h for b, h in enumerate(g.spacing) if b != a)
        u = np.asarray(host.u[a], np.float64)
        for end, side in enumerate(config.boundaries[a]):
            face = np.take(u, -1 if end else 0, axis=a)
            inward = -face if end else face  # normal velocity into the domain
            if side.kind == "inflow":
                value = dict(side.values).get(sed.field, 0.0)
                into += float(np.sum(value * inward)) * area
            elif side.kind == "open":
                cell = np.take(S, -1 if end else 0, axis=a)
                out -= float(np.sum(cell * inward)) * area
                down = gravity[a] / gnorm
                if (down > 0) == bool(end) and down != 0:
                    w = np.asarray(
                        settling_speed(
                            jnp.asarray(cell), jnp.asarray(gravity), params.sediment, sed.hindered
                        ),
                        np.float64,
                    )
                    out += float(np.sum(cell * w)) * abs(down) * area
    return into, out
