"""Erosion, paper 5.1, equations (7)-(9): shear stress from the flow past each body's surface, and
the Partheniades erosion rate as the inward normal speed of its level set.

At every body cell near the surface (within ``band`` cells):

* the outward normal ``n = grad phi / |grad phi|`` (body grid, central differences) in world axes;
* the surface point ``x_s = x - phi n`` and the fluid velocity sampled a distance ``l`` outside it,
  at ``x_s + l n`` (``l`` one fluid cell by default, as in the paper; ``distance_m`` sets it in world
  length instead, so that a finer grid samples the same point and gives the same shear);
* the relative velocity ``v_rel = u(x_s + l n) - (v0 + omega x (x_s - x0))`` (equation 6 for the
  surface's own motion). By default only its tangential part counts (``shear="tangential"``): shear
  is the rate of sliding parallel to the surface, and the normal part of a flow at ``l`` measures
  flow into or away from the wall, not shear. ``shear="full"`` takes the whole vector, the paper's
  literal reading;
* the shear rate ``theta = |v_rel| / l`` (9), the shear stress ``tau = K theta^m`` (7), and the erosion
  rate ``epsilon = k (tau - tau_c)^a`` for ``tau > tau_c``, else 0 (8).

``epsilon`` (length/time) is the inward normal speed: equation (2) with ``s = -epsilon``. The kink at
``tau = tau_c`` is exact by default; ``smooth > 0`` replaces ``max(tau - tau_c, 0)`` by a softplus of
that width (stress units), which fitting may prefer.

Units: velocities length/time, ``l`` length, ``theta`` 1/time, ``K`` stress time^m, ``tau`` and
``tau_c`` stress, ``k`` (length/time) / stress^a.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import bodies as solid
from .._boundary import Boundaries
from .._fluid.advect import velocity_sampler
from .._grid import Grid
from .._settings import Constant, check, setting
from . import sampling_length

SHEAR = ("tangential", "full")


@dataclasses.dataclass(frozen=True)
class ErosionConfig:
    """Static erosion settings.

    Attributes:
        shear: ``"tangential"`` (default) or ``"full"`` relative velocity in equation (9).
        distance: ``l`` in fluid cells (the paper: one).
        distance_m: ``l`` in world length (overrides ``distance``; resolution-independent).
        band: body cells either side of the surface where the speed is computed (0 elsewhere).
        smooth: width of the softplus that replaces ``max(tau - tau_c, 0)`` (stress); 0 is exact.
    """

    shear: str = setting("tangential", choices=SHEAR)
    distance: float = setting(1.0, low=0.0, low_open=True)
    band: float = setting(3.0, low=0.0, low_open=True)
    smooth: float = setting(0.0, low=0.0)
    distance_m: float | None = setting(None, kind="float", low=0.0, low_open=True)

    def __post_init__(self):
        check(self)


# The per-body constants (``bodies[i].erosion``; fit-able as ``bodies.<body>.erosion.<key>``).
CONSTANTS = {
    "k": Constant(None, low=0.0, unit="(length/time)/stress^a", transform="log", fit_range=(1e-9, 1e2)),
    "K": Constant(
        1.0, low=0.0, low_open=True, unit="stress time^m", transform="log", fit_range=(1e-6, 1e6), off=1.0
    ),
    "m": Constant(0.5, low=0.0, low_open=True, transform="log", fit_range=(0.05, 3.0), off=0.5),
    "a": Constant(1.0, low=0.0, low_open=True, transform="log", fit_range=(0.2, 5.0), off=1.0),
    "tau_c": Constant(0.0, low=0.0, unit="stress", transform="log", fit_range=(1e-4, 1e4)),
}


class ErosionParams(eqx.Module):
    """The erosion constants of each body (all differentiable).

    Attributes:
        k: ``(capacity,)`` erosion constant ((length/time) / stress^a); 0 for a body that does not erode.
        tau_c: ``(capacity, *shape)`` critical shear stress map on each body grid (stress).
        K: ``(capacity,)`` power-law consistency (stress time^m).
        m: ``(capacity,)`` power-law index (1/2 in the paper).
        a: ``(capacity,)`` Partheniades exponent (1 in the paper).
    """

    k: Float[Array, " b"]
    tau_c: Float[Array, "b ..."]
    K: Float[Array, " b"]
    m: Float[Array, " b"]
    a: Float[Array, " b"]


def make_params(
    capacity: int,
    shape,
    k=CONSTANTS["k"].off,
    tau_c=CONSTANTS["tau_c"].default,
    K=CONSTANTS["K"].default,
    m=CONSTANTS["m"].default,
    a=CONSTANTS["a"].default,
    dtype=None,
) -> ErosionParams:
    """ErosionParams broadcast to ``capacity`` bodies of grid ``shape`` (scalars, per body, or
    maps); the defaults are ``CONSTANTS``' (``k`` 0: nothing erodes)."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    shape = tuple(shape)

    def per_body(v, name):
        return solid.per_body(v, capacity, f"erosion.{name}", dtype)

    tc = jnp.asarray(tau_c, dtype)
    if tc.ndim == 1:
        tc = tc.reshape((-1,) + (1,) * len(shape))
    try:
        tc = jnp.broadcast_to(tc, (capacity,) + shape)
    except ValueError:
        raise ValueError(
            f"erosion.tau_c must be a number, {capacity} numbers or maps of shape {shape}, got {tc.shape}"
        ) from None
    return ErosionParams(per_body(k, "k"), tc, per_body(K, "K"), per_body(m, "m"), per_body(a, "a"))


def _power(x, p):
    """``x^p`` for ``x >= 0`` with finite derivatives at 0 (where the result is 0)."""
    pos = x > 0
    return jnp.where(pos, jnp.exp(p * jnp.log(jnp.where(pos, x, 1.0))), 0.0)


def shear_stress(
    bodies: solid.Bodies, u, grid: Grid, bcs: Boundaries, params: ErosionParams, config: ErosionConfig
):
    """Shear stress ``tau = K (|v_rel| / l)^m`` at every body cell (equations 7 and 9; stress units).

    ``u`` is the fluid's MAC velocity (length/time) on ``grid``.
    """
    d = bodies.ndim
    pad = (1,) * d
    surface, n = solid.surface_points(bodies)
    ell = sampling_length(config, grid)
    v_fluid = velocity_sampler(grid, bcs, u)(surface + ell * n)
    x0 = bodies.frame.translation.reshape((-1,) + pad + (d,))
    v0 = bodies.velocity.reshape((-1,) + pad + (d,))
    r = surface - x0
    if d == 2:
        w = bodies.angular_velocity.reshape((-1,) + pad)
        v_solid = v0 + w[..., None] * jnp.stack([-r[..., 1], r[..., 0]], -1)
    else:
        v_solid = v0 + jnp.cross(bodies.angular_velocity.reshape((-1,) + pad + (3,)), r)
    rel = v_fluid - v_solid
    if config.shear == "tangential":
        rel = rel - jnp.sum(rel * n, -1, keepdims=True) * n
    theta = jnp.sqrt(jnp.sum(rel * rel, -1) + 1e-30) / ell
    return params.K.reshape((-1,) + pad) * _power(theta, params.m.reshape((-1,) + pad))


def erosion_rate(tau, params: ErosionParams, config: ErosionConfig):
    """``epsilon = k (tau - tau_c)^a`` where ``tau > tau_c``, else 0 (equation 8; length/time)."""
    pad = (1,) * (tau.ndim - 1)
    excess = tau - params.tau_c
    if config.smooth > 0:
        excess = config.smooth * jax.nn.softplus(excess / config.smooth)
    else:
        excess = jnp.maximum(excess, 0.0)
    return params.k.reshape((-1,) + pad) * _power(excess, params.a.reshape((-1,) + pad))


def erosion_speed(
    bodies: solid.Bodies, u, grid: Grid, bcs: Boundaries, params: ErosionParams, config: ErosionConfig
):
    """Normal speed ``-epsilon`` (world length/time) at every body cell within the band, 0 elsewhere
    and in inactive slots: the speed argument of :func:`jaxerode.bodies.advance_surfaces`."""
    tau = shear_stress(bodies, u, grid, bcs, params, config)
    eps = erosion_rate(tau, params, config)
    d = bodies.ndim
    pad = (1,) * d
    h = jnp.min(bodies.spacing, axis=1).reshape((-1,) + pad)
    near = jnp.abs(bodies.phi) < config.band * h
    live = bodies.active.reshape((-1,) + pad)
    return jnp.where(near & live, -eps, 0.0)
