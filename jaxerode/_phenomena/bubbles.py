"""Bubbles, paper section 7: passive particles born in proportion to the gas a reaction produces,
carried by the fluid and rising with a buoyant velocity.

Each bubble stands for ``gas_per_bubble`` moles of gas. A step adds the moles its reaction released
to a running total, and for every whole ``gas_per_bubble`` in that total one bubble is born (at
most ``births_per_step``; the rest waits for the next step), at a surface point picked with
probability proportional to the local production, jittered by up to half a fluid cell. Bubbles
move with the fluid velocity plus a rise velocity against gravity (the terminal velocity of a
buoyant bubble, a Param), by a midpoint step, and die when they leave the domain. They do not push
the fluid (one-way coupling, as in the paper, after Greenwood and House 2004).

Births are discrete and random (a PRNG key lives in the state), so nothing about bubbles is
differentiated: their update is wrapped in ``stop_gradient`` and the rest of the step does not read
them. Capacity overflow (more live bubbles than slots) overwrites the oldest, counted in
``Bubbles.dropped``.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._boundary import Boundaries
from .._fluid.advect import velocity_sampler
from .._grid import Grid
from .._settings import Constant, check, setting


@dataclasses.dataclass(frozen=True)
class BubbleConfig:
    """Static bubble settings.

    Attributes:
        gas: the product field whose moles the bubbles carry (a product of the reaction).
        capacity: bubble slots (a ring buffer).
        gas_per_bubble: moles of gas one bubble stands for.
        births_per_step: most bubbles born in one step.
        seed: PRNG seed of the birth positions.
    """

    gas: str = setting("gas")
    capacity: int = setting(4096, low=1, high=2**24)
    gas_per_bubble: float = setting(1e-4, low=0.0, low_open=True)
    births_per_step: int = setting(64, low=1, high=2**20)
    seed: int = setting(0, low=0)

    def __post_init__(self):
        check(self)


# The bubbles' constant (``[bubbles]``; ``Params.bubble_rise_speed``).
CONSTANTS = {"rise_speed": Constant(0.1, low=0.0, unit="length/time")}


class Bubbles(eqx.Module):
    """Bubble particles.

    Attributes:
        x: ``(capacity, d)`` positions (world length).
        alive: ``(capacity,)`` which slots hold a bubble.
        age: ``(capacity,)`` time since birth (time).
        pending: moles of gas released but not yet turned into bubbles.
        next: the ring buffer's next slot.
        born, dropped: bubbles born so far, and live bubbles overwritten for lack of slots.
        key: PRNG key of the birth positions.
    """

    x: Float[Array, "p d"]
    alive: Bool[Array, " p"]
    age: Float[Array, " p"]
    pending: Float[Array, ""]
    next: Int[Array, ""]
    born: Int[Array, ""]
    dropped: Int[Array, ""]
    key: jax.Array


def make_bubbles(config: BubbleConfig, ndim: int, dtype=None) -> Bubbles:
    """An empty set of bubbles."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    p = config.capacity
    return Bubbles(
        x=jnp.zeros((p, ndim), dtype),
        alive=jnp.zeros((p,), bool),
        age=jnp.zeros((p,), dtype),
        pending=jnp.zeros((), dtype),
        next=jnp.zeros((), jnp.int32),
        born=jnp.zeros((), jnp.int32),
        dropped=jnp.zeros((), jnp.int32),
        key=jax.random.PRNGKey(config.seed),
    )


def _inside(grid: Grid, x):
    lo = jnp.asarray(grid.origin, x.dtype)
    hi = lo + jnp.asarray(grid.size, x.dtype)
    ok = jnp.ones(x.shape[:-1], bool)
    for a in range(grid.ndim):
        if not grid.periodic[a]:
            ok = ok & (x[..., a] >= lo[a]) & (x[..., a] <= hi[a])
    return ok


def _wrap(grid: Grid, x):
    lo = jnp.asarray(grid.origin, x.dtype)
    size = jnp.asarray(grid.size, x.dtype)
    periodic = jnp.asarray(grid.periodic)
    return jnp.where(periodic, lo + jnp.mod(x - lo, size), x)


def update(
    bubbles: Bubbles,
    produced,
    sites,
    u,
    grid: Grid,
    bcs: Boundaries,
    gravity,
    rise_speed,
    dt,
    config: BubbleConfig,
) -> Bubbles:
    """Birth, motion and death of the bubbles over one step ``dt`` (time).

    Args:
        produced: ``(...)`` moles of gas released this step at each site (the reaction's output).
        sites: ``(..., d)`` world positions of those sites (one fluid cell outside the surface).
        u: the fluid's MAC velocity (length/time).
        gravity: gravity vector (length/time^2); bubbles rise against it.
        rise_speed: rise velocity relative to the fluid (length/time).
    """
    b = jax.lax.stop_gradient(bubbles)
    produced = jax.lax.stop_gradient(produced).reshape(-1)
    sites = jax.lax.stop_gradient(sites).reshape(-1, grid.ndim)
    u = jax.lax.stop_gradient(u)
    dtype = b.x.dtype

    # Births: one per whole gas_per_bubble, at sites drawn by production.
    # the net production (the field's own gain), placed where production is positive
    total = b.pending + jnp.sum(produced)
    wanted = jnp.floor(jnp.maximum(total, 0.0) / config.gas_per_bubble)
    count = jnp.minimum(wanted, config.births_per_step).astype(jnp.int32)
    pending = total - count.astype(dtype) * config.gas_per_bubble
    key, pick, jitter = jax.random.split(b.key, 3)
    weights = jnp.maximum(produced, 0.0)
    logits = jnp.where(weights > 0, jnp.log(jnp.where(weights > 0, weights, 1.0)), -jnp.inf)
    any_site = jnp.any(weights > 0)
    logits = jnp.where(any_site, logits, 0.0)
    which = jax.random.categorical(pick, logits, shape=(config.births_per_step,))
    offset = (jax.random.uniform(jitter, (config.births_per_step, grid.ndim), dtype) - 0.5) * jnp.asarray(
        grid.spacing, dtype
    )
    new_x = sites[which] + offset
    k = jnp.arange(config.births_per_step, dtype=jnp.int32)
    slots = (b.next + k) % config.capacity
    born = k < count
    dropped = jnp.sum(born & b.alive[slots]).astype(jnp.int32)
    target = jnp.where(born, slots, config.capacity)  # unborn rows are dropped
    x = b.x.at[target].set(new_x, mode="drop")
    alive = b.alive.at[target].set(True, mode="drop")
    age = b.age.at[target].set(0.0, mode="drop")

    # Motion: fluid velocity plus the rise velocity, midpoint rule.
    g = jnp.asarray(gravity, dtype)
    up = -g / (jnp.sqrt(jnp.sum(g * g)) + 1e-30)
    vel = velocity_sampler(grid, bcs, u)

    def v(p):
        return vel(p) + jax.lax.stop_gradient(rise_speed) * up

    mid = x + 0.5 * dt * v(x)
    x = _wrap(grid, x + dt * v(mid))
    alive = alive & _inside(grid, x)
    return Bubbles(
        x=jnp.where(alive[:, None], x, 0.0),
        alive=alive,
        age=jnp.where(alive, age + dt, 0.0),
        pending=pending,
        next=(b.next + count) % config.capacity,
        born=b.born + count,
        dropped=b.dropped + dropped,
        key=key,
    )
