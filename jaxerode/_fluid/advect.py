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

from .._boundary import Boundaries, closed_box, pad_cells, pad_face
from .._grid import (
    Grid,
    divergence,
    faces_to_cells,
    sample,
    sample_displaced,
    take,
    weighted_slices,
)

SCHEMES = ("semi_lagrangian", "maccormack", "maccormack_unclamped")


def velocity_sampler(grid: Grid, bcs: Boundaries, u) -> Callable[[jnp.ndarray], jnp.ndarray]:
    """Return ``points -> velocity`` (shape ``(..., ndim)``), interpolating a MAC field linearly."""
    padded = [pad_face(ua, a, grid, bcs) for a, ua in enumerate(u)]

    def at(points):
        return jnp.stack([sample(grid, up, grid.offsets(a), points) for a, up in enumerate(padded)], axis=-1)

    return at


def velocity_on_layout(u, grid: Grid, bcs: Boundaries, axis: int | None):
    """The MAC velocity at the sample points of a layout (cell centres, or the faces normal to
    ``axis``), by averaging its two or four nearest faces: slices only, no interpolation."""
    if axis is None:
        return tuple(faces_to_cells(ub, b, grid.periodic[b]) for b, ub in enumerate(u))
    out = []
    for b, ub in enumerate(u):
        if b == axis:
            out.append(ub)
            continue
        up = pad_face(ub, b, grid, bcs)
        m = grid.face_shape(axis)[axis]
        # Along ``axis`` the b-faces half a cell either side of the axis-face; along ``b`` those
        # below and above the axis-face's cell centre.
        lo = [0 if c == axis else 1 for c in range(grid.ndim)]
        hi = [1 if c == axis else 2 if c == b else 1 for c in range(grid.ndim)]
        shape = [m if c == axis else grid.shape[c] for c in range(grid.ndim)]
        starts = [
            tuple(pick_a[c] if c == axis else pick_b[c] if c == b else lo[c] for c in range(grid.ndim))
            for pick_a in (lo, hi)
            for pick_b in (lo, hi)
        ]
        out.append(weighted_slices(up, starts, (0.25,) * 4, shape))
    return tuple(out)


def trace_displacement(vel, grid: Grid, dt):
    """Displacement in cells from each sample point to its departure point after ``dt`` (RK2
    midpoint rule), with ``vel`` the velocity on the same layout; each stage is clipped to one cell,
    the most a step within the CFL bound can move."""
    h = grid.spacing
    half = [-0.5 * dt * v / h[a] for a, v in enumerate(vel)]
    # ghosts that copy the edge (wrap on periodic axes): a cell field's beside walls
    padded = [pad_cells(v, grid, closed_box(grid.ndim)) for v in vel]
    return [-dt * sample_displaced(vp, half) / h[a] for a, vp in enumerate(padded)]


def backtrace(points, velocity, dt):
    """Departure points of ``points`` after ``dt`` (time) through ``velocity``: RK2 midpoint rule."""
    mid = points - 0.5 * dt * velocity(points)
    return points - dt * velocity(mid)


def _advect(grid, q, pad, axis, u_flux, bcs, dt, scheme, order):
    """Advect the values ``q`` of one field on the layout ``axis``; ``pad`` adds its ghost layer."""
    if scheme not in SCHEMES:
        raise ValueError(f"advection scheme must be one of {SCHEMES}, got {scheme!r}")
    if order == 1:
        vel = velocity_on_layout(u_flux, grid, bcs, axis)

        def transport(values, dt, with_bounds=False):
            return sample_displaced(pad(values), trace_displacement(vel, grid, dt), with_bounds)

    else:
        offsets = grid.offsets(axis)
        points = grid.cell_centres(q.dtype) if axis is None else grid.face_centres(axis, q.dtype)
        velocity = velocity_sampler(grid, bcs, u_flux)

        def transport(values, dt, with_bounds=False):
            return sample(grid, pad(values), offsets, backtrace(points, velocity, dt), order, with_bounds)

    if scheme == "semi_lagrangian":
        return transport(q, dt)
    if scheme == "maccormack_unclamped":
        fwd = transport(q, dt)
        return fwd + 0.5 * (q - transport(fwd, -dt))
    fwd, lo, hi = transport(q, dt, with_bounds=True)
    return jnp.clip(fwd + 0.5 * (q - transport(fwd, -dt)), lo, hi)


def advect_cells(S, grid: Grid, bcs: Boundaries, u_flux, dt, scheme="maccormack", order=1, name=""):
    """Advect a cell-centred scalar ``S`` named ``name`` through the MAC velocity ``u_flux``
    (length/time) over ``dt`` (time)."""
    pad = lambda v: pad_cells(v, grid, bcs, name)
    return _advect(grid, S, pad, None, u_flux, bcs, dt, scheme, order)


def advect_faces(u, grid: Grid, bcs: Boundaries, u_flux, dt, scheme="maccormack", order=1):
    """Advect each component of the MAC velocity ``u`` through ``u_flux`` over ``dt`` (time);
    self-advection when ``u_flux`` is ``u`` (or its blend with the solids' velocity)."""
    out = []
    for a, ua in enumerate(u):
        pad = lambda v, a=a: pad_face(v, a, grid, bcs)
        out.append(_advect(grid, ua, pad, a, u_flux, bcs, dt, scheme, order))
    return tuple(out)


def advect_conservative(S, grid: Grid, bcs: Boundaries, u_flux, dt, name=""):
    """Advect a cell-centred scalar in flux form: ``S - dt div(u S_upwind)`` with first-order upwind
    face values, so the field's total changes only by what crosses the domain's sides (mass
    conserved to roundoff). More diffusive than the semi-Lagrangian and MacCormack schemes; stable
    for CFL <= 1 / d. Inflow faces carry the inflow's value of the field."""
    padded = pad_cells(S, grid, bcs, name)
    fluxes = []
    for a in range(grid.ndim):
        ua = u_flux[a]
        inner = [slice(1, -1)] * grid.ndim
        inner[a] = slice(None)
        line = padded[tuple(inner)]  # padded along axis a only
        n = S.shape[a]
        if grid.periodic[a]:
            left, right = take(line, a, 0, n), take(line, a, 1, n + 1)  # faces i: cells i-1 and i
        else:
            left, right = take(line, a, 0, n + 1), take(line, a, 1, n + 2)
        value = jnp.where(ua > 0, left, right)
        if not grid.periodic[a]:
            for where, idx in ((0, 0), (1, n)):
                side = bcs[a][where]
                if side.kind == "inflow":
                    face = [slice(None)] * grid.ndim
                    face[a] = slice(idx, idx + 1)
                    value = value.at[tuple(face)].set(jnp.asarray(side.value(name), S.dtype))
        fluxes.append(ua * value)
    return S - dt * divergence(tuple(fluxes), grid.spacing, grid.periodic)
