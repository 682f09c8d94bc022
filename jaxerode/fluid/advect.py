"""Semi-Lagrangian advection of cell and MAC face fields, with a MacCormack/BFECC correction.

The advective part of equation (1), ``dS/dt = -(u . grad) S``, and of the momentum equation. Each
sample point is traced back through the velocity with a second-order Runge-Kutta (midpoint) step
and the field is interpolated there: unconditionally stable, first order in time (the
interpolation error accumulates per step). ``"maccormack"`` adds the MacCormack correction of Selle
et al. (2008): advect forward, advect the result back, and correct by half the round-trip error;
second order in smooth regions, clamped to the values of the departure stencil so that it adds no
new extrema (where the clamp acts it falls back towards first order).

The clamp is a limiter with kinks: where the corrected value ties with a bound (structurally common,
for example on a field that is flat or at rest) the step has no derivative, and central differences
and automatic differentiation disagree. ``"maccormack_unclamped"`` drops the clamp: smooth, so its
derivatives match finite differences, at the price of small over- and undershoots near steep fronts.
Use it (or ``"semi_lagrangian"``) when fitting.
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp

from ..boundary import Boundaries, pad_cells, pad_face
from ..grid import Grid, sample

SCHEMES = ("semi_lagrangian", "maccormack", "maccormack_unclamped")


def velocity_sampler(grid: Grid, bcs: Boundaries, u) -> Callable[[jnp.ndarray], jnp.ndarray]:
    """Return ``points -> velocity`` (shape ``(..., ndim)``), interpolating a MAC field linearly."""
    padded = [pad_face(ua, a, grid, bcs) for a, ua in enumerate(u)]

    def at(points):
        return jnp.stack(
            [sample(grid, up, grid.offsets(a), points) for a, up in enumerate(padded)], axis=-1
        )

    return at


def backtrace(points, velocity, dt):
    """Departure points of ``points`` after ``dt`` (time) through ``velocity``: RK2 midpoint rule."""
    mid = points - 0.5 * dt * velocity(points)
    return points - dt * velocity(mid)


def _advect(grid, q, pad, offsets, points, velocity, dt, scheme, order):
    """Advect the values ``q`` of one field; ``pad`` adds its boundary ghost layer."""
    if scheme not in SCHEMES:
        raise ValueError(f"advection scheme must be one of {SCHEMES}, got {scheme!r}")
    depart = backtrace(points, velocity, dt)
    if scheme == "semi_lagrangian":
        return sample(grid, pad(q), offsets, depart, order)
    clamp = scheme == "maccormack"
    out = sample(grid, pad(q), offsets, depart, order, with_bounds=clamp)
    fwd = out[0] if clamp else out
    back = sample(grid, pad(fwd), offsets, backtrace(points, velocity, -dt), order)
    corrected = fwd + 0.5 * (q - back)
    return jnp.clip(corrected, out[1], out[2]) if clamp else corrected


def advect_cells(S, grid: Grid, bcs: Boundaries, velocity, dt, scheme="maccormack", order=1, name=""):
    """Advect a cell-centred scalar ``S`` named ``name`` by ``velocity`` over ``dt`` (time)."""
    pad = lambda v: pad_cells(v, grid, bcs, name)  # noqa: E731
    return _advect(grid, S, pad, grid.offsets(None), grid.cell_centres(S.dtype), velocity, dt, scheme, order)


def advect_faces(u, grid: Grid, bcs: Boundaries, velocity, dt, scheme="maccormack", order=1):
    """Advect each component of the MAC velocity ``u`` by ``velocity`` over ``dt`` (self-advection
    when ``velocity`` samples ``u``)."""
    out = []
    for a, ua in enumerate(u):
        pad = lambda v, a=a: pad_face(v, a, grid, bcs)  # noqa: E731
        points = grid.face_centres(a, ua.dtype)
        out.append(_advect(grid, ua, pad, grid.offsets(a), points, velocity, dt, scheme, order))
    return tuple(out)
