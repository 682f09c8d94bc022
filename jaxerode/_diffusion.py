"""Implicit diffusion: the kappa-term of equation (1) and the viscous term of the momentum equation.

Both are ``dq/dt = c lap(q)`` with boundary conditions from the ghost layer, discretised with the
theta scheme

    (I - theta c dt L) q^{n+1} = (I + (1 - theta) c dt L) q^n,

backward Euler for ``theta = 1`` (first order, L-stable, the default) and Crank-Nicolson for
``theta = 1/2`` (second order, A-stable). Both are unconditionally stable. Entries with a
prescribed value (solid faces, boundary faces of walls and inflows) are held fixed and enter the
right-hand side, which keeps the matrix symmetric positive definite for PCG; the solve goes
through lineax, so ``c`` (a Params leaf) gets its derivative from the implicit function theorem.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._boundary import Boundaries, boundary_face_mask, pad_cells, pad_face
from ._fluid.pcg import solve_spd
from ._grid import Grid, cell_gradient, divergence, laplacian


def implicit_diffuse(q, c_dt, lap, free, theta, diag_bound, rtol, max_steps, vmap="auto"):
    """One theta-scheme step of ``dq/dt = c lap(q)``.

    Args:
        q: the field before the step.
        c_dt: diffusion coefficient times the time step (length^2).
        lap: the discrete Laplacian with the full (possibly inhomogeneous) boundary conditions;
            affine in its argument.
        free: 1 where ``q`` is unknown, 0 where it is held at its current value.
        theta: 1 for backward Euler, 1/2 for Crank-Nicolson.
        diag_bound: an upper bound of the diagonal of ``-lap`` (1/length^2), for Jacobi.
        vmap: how a vmapped solve runs (:data:`jaxerode._fluid.pcg.VMAP_MODES`).

    Returns ``(q_new, stats)`` (``num_steps``, ``residual`` relative to the right-hand side, and
    ``converged``).
    """
    zero = jnp.zeros_like(q)
    lap0 = lap(zero)
    fixed = (1.0 - free) * q
    rhs = q
    if theta < 1.0:
        rhs = rhs + (1.0 - theta) * c_dt * lap(q)
    rhs = free * (rhs + theta * c_dt * lap(fixed)) + fixed

    def apply(v):
        return free * (v - theta * c_dt * (lap(free * v) - lap0)) + (1.0 - free) * v

    diag = 1.0 + theta * c_dt * diag_bound * free
    # No warm start: lineax reuses the options in the tangent solves of jax.jvp, where the field
    # itself is a poor first guess. The norm bound lets PCG stop at the attainable accuracy.
    anorm = jax.lax.stop_gradient(1.0 + theta * c_dt * diag_bound)
    out, stats = solve_spd(
        apply, rhs, rtol=rtol, max_steps=max_steps, preconditioner=lambda r: r / diag, anorm=anorm, vmap=vmap
    )
    return out, stats


def diffuse_scalar(
    S,
    kappa_dt,
    grid: Grid,
    bcs: Boundaries,
    fractions,
    name="",
    theta=1.0,
    rtol=1e-6,
    max_steps=200,
    vmap="auto",
):
    """Diffuse a cell-centred scalar: ``div(f grad S)`` with face fluid fractions ``f`` (no flux
    through solids or walls; inflows hold their value). ``kappa_dt`` is kappa times dt (length^2)."""

    def lap(v):
        vp = pad_cells(v, grid, bcs, name)
        flux = tuple(
            f * cell_gradient(vp, a, grid.spacing[a], grid.periodic[a]) for a, f in enumerate(fractions)
        )
        return divergence(flux, grid.spacing, grid.periodic)

    free = jnp.ones_like(S)
    bound = sum(4.0 / h**2 for h in grid.spacing)
    return implicit_diffuse(S, kappa_dt, lap, free, theta, bound, rtol, max_steps, vmap)


def diffuse_velocity(
    u, nu_dt, grid: Grid, bcs: Boundaries, fractions, theta=1.0, rtol=1e-6, max_steps=200, vmap="auto"
):
    """Viscous step for each MAC component (``nu_dt`` is kinematic viscosity times dt, length^2).

    Returns ``(u, stats)`` with the largest iteration count and residual of the components' solves.

    No-slip and moving walls come from the ghost layer; faces inside solids and the prescribed
    boundary faces are held at their values (the solid's velocity, the wall or inflow velocity).
    """
    out, stats = [], []
    bound = sum(4.0 / h**2 for h in grid.spacing)
    for a, ua in enumerate(u):

        def lap(v, a=a):
            return laplacian(pad_face(v, a, grid, bcs), grid.spacing)

        free = boundary_face_mask(grid, bcs, a, ua.dtype) * (fractions[a] > 0).astype(ua.dtype)
        new, st = implicit_diffuse(ua, nu_dt, lap, free, theta, bound, rtol, max_steps, vmap)
        out.append(new)
        stats.append(st)
    # the worst of the components' solves
    worst = {k: jnp.max(jnp.stack([st[k] for st in stats])) for k in ("num_steps", "residual")}
    worst["converged"] = jnp.all(jnp.stack([st["converged"] for st in stats]))
    return tuple(out), worst
