"""Pressure projection on the MAC grid with walls, inflows, open sides and solid obstacles.

The discretisation is the variational one of Batty, Bertails and Bridson (2007) (the paper's
[BBB07]): each face has a fluid fraction ``f`` in [0, 1] taken from the obstacles' signed distance,
the flux through a face is ``f u + (1 - f) u_solid``, and the pressure equation is

    -div(f grad q) = -div(f u* + (1 - f) u_solid),        u = u* - grad q   on faces with f > 0,

with ``q = p dt / rho``. The operator is symmetric positive semidefinite; cells with no open face
become identity rows. A domain with no open side has a constant null space, removed by a rank-one
term (the operator plus ``c m m^T / |m|`` on the fluid cells ``m``) and a zero-mean right-hand side,
so the matrix is definite and its implicit derivative well defined.

A per-cell ``dirichlet`` mask (cells held at q = 0) is accepted for the free-surface liquid: such
cells become identity rows with a zero right-hand side and their neighbours see q = 0.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from .._boundary import Boundaries, boundary_face_mask, closed_box, is_closed, pad_cells, pad_pressure
from .._grid import Grid, cell_gradient, cells_to_faces, divergence
from .._settings import check, setting
from . import multigrid
from .pcg import VMAP_MODES, solve_spd

# The absolute residual floor of the pressure solve, in units of eps |flux|_max / dx sqrt(N_fluid).
# Measured on projected (divergence-free) fields in float32 at 128^2 and 64^3, CG stalls at
# 1e-6 to 6e-6 of these units. It guards right-hand sides that are themselves roundoff (a flow at
# rest), where a relative test cannot pass; in the increment form of ``project`` it also ends some
# smoke steps at 256^2 and 64^3 with relative residuals of 1.1e-5 to 2e-5 (benchmarks/fluid.py).
ROUNDOFF_FLOOR = 1e-2


@dataclasses.dataclass(frozen=True)
class PressureConfig:
    """Static settings of the pressure solve.

    Attributes:
        rtol: relative residual ``||b - A q|| / ||b||`` at which PCG stops.
        max_iterations: iteration cap of PCG.
        preconditioner: ``"multigrid"`` (a geometric V-cycle), ``"jacobi"`` or ``"none"``.
        smoothing: multigrid smoother sweeps (red-black Gauss-Seidel) before and after each
            coarse correction.
        vmap: how a vmapped solve (``jax.jacfwd``'s tangents, a batch of scenes) runs:
            ``"sequential"`` (its members one after another), ``"batched"`` (one loop until the
            slowest member converges) or ``"auto"`` (sequential on the CPU, where it was faster).
            The implicit diffusion and viscosity solves follow it too.
    """

    rtol: float = setting(1e-5, low=0.0, high=1.0, low_open=True, high_open=True)
    # bounded so that a slip of a few zeros is refused at once rather than a solve that never ends
    max_iterations: int = setting(500, low=1, high=100_000)
    preconditioner: str = setting("multigrid", choices=("multigrid", "jacobi", "none"))
    smoothing: int = setting(2, low=1, high=100)
    vmap: str = setting("auto", choices=VMAP_MODES)

    def __post_init__(self):
        check(self)


def fluid_fractions(grid: Grid, bcs: Boundaries, solid_phi: jnp.ndarray | None, dtype):
    """Fluid fraction of each MAC face, from the obstacles' signed distance at cell centres.

    ``solid_phi`` is negative inside solids (length units). The fraction is a linear ramp over one
    cell across the surface, ``clip(1/2 + phi_face / dx, 0, 1)``: exact for a plane at any offset
    when it crosses the face normal, smooth in ``phi``, so derivatives flow through obstacle shape.
    Returns one array per axis in the face layout (``None`` obstacles: all ones).
    """
    if solid_phi is None:
        return tuple(jnp.ones(grid.face_shape(a), dtype) for a in range(grid.ndim))
    # The solid's distance continues past the domain's sides with zero gradient whatever the side
    # is: an inflow's scalar values must not pin the distance there (that halved inflow faces).
    phip = pad_cells(solid_phi, grid, closed_box(grid.ndim))
    out = []
    for a in range(grid.ndim):
        phi_f = cells_to_faces(phip, a, grid.periodic[a])
        out.append(jnp.clip(0.5 + phi_f / grid.spacing[a], 0.0, 1.0))
    return tuple(out)


def face_weights(grid: Grid, bcs: Boundaries, fractions):
    """Weights of the pressure operator: fluid fraction, and 0 on wall and inflow boundary faces."""
    return tuple(f * boundary_face_mask(grid, bcs, a, f.dtype) for a, f in enumerate(fractions))


def poisson(grid: Grid, bcs: Boundaries, weights, dirichlet=None, keep_buffers=False):
    """The operator ``q -> -div(w grad q)``, its diagonal and the mask of free cells, with identity
    rows where the diagonal vanishes (cells inside solids) or where ``dirichlet`` holds q at 0.

    In stencil form (``multigrid.stencil_operator``): the faces of walls and inflows carry no flux
    (their weight is zeroed here), beyond an open side the pressure is 0.
    """
    weights = tuple(w * boundary_face_mask(grid, bcs, a, w.dtype) for a, w in enumerate(weights))
    return multigrid.stencil_operator(grid, weights, dirichlet, keep_buffers)


def preconditioner(grid: Grid, weights, stencil, config: PressureConfig, dirichlet=None, keep_buffers=False):
    """The preconditioner ``r -> z`` of the pressure solve that ``config.preconditioner`` names
    (None for ``"none"``), for the operator of ``weights`` (``poisson``'s, walls and inflows zeroed)
    whose ``multigrid.stencil_parts`` are ``stencil``. Units: z in those of q per those of r."""
    if config.preconditioner == "multigrid":
        # The V-cycle's finest level is PCG's operator, unless Dirichlet cells make them differ.
        return multigrid.vcycle_preconditioner(
            grid,
            weights,
            stencil[2],
            config.smoothing,
            keep_buffers=keep_buffers,
            fine=stencil if dirichlet is None else None,
        )
    if config.preconditioner == "jacobi":
        diag = stencil[1]
        return lambda r: r / diag
    return None


def project(
    u_star,
    grid: Grid,
    bcs: Boundaries,
    fractions,
    u_solid,
    q0,
    config: PressureConfig,
    dirichlet=None,
    keep_buffers: bool = False,
):
    """Make ``u_star`` divergence free (equation of continuity) with the given obstacles.

    Args:
        u_star: MAC velocity (length/time) whose boundary faces already hold the prescribed values.
        fractions: per-face fluid fractions (``fluid_fractions``).
        u_solid: MAC velocity of the solids (length/time), used where a face is (partly) solid.
        q0: warm start for ``q = p dt / rho`` (length^2/time); the result does not depend on it.
        config: tolerance, iteration cap and preconditioner.
        keep_buffers: materialise the operator's and the preconditioner's coefficients once
            (``multigrid.vcycle_preconditioner``): for solids that move or change every step.

    Returns:
        ``(u, q, stats)`` with ``stats = {"num_steps", "residual", "converged"}`` (``residual``: the
        true residual relative to that of the warm start); ``u`` equals ``u_solid`` on fully solid faces.
    """
    weights = face_weights(grid, bcs, fractions)  # ``poisson``'s weights: walls and inflows zeroed
    stencil = multigrid.stencil_parts(grid, weights, dirichlet, keep_buffers)
    apply, diag, fluid, _ = stencil
    # Increment form: apply the warm start's gradient first and solve for the correction from zero.
    # The same projection, but the divergence left behind carries the roundoff of the correction
    # (eps ||A|| ||dq||) instead of that of the whole pressure, which in float32 at 256^2 stalled
    # the solve near a relative residual of 2e-4. The residual is then relative to the warm start's
    # initial residual, as PhiML measures it.
    u_star = subtract_gradient(u_star, q0 * fluid, grid, bcs, fractions, u_solid)
    flux = tuple(f * u + (1.0 - f) * us for f, u, us in zip(fractions, u_star, u_solid))
    rhs = -divergence(flux, grid.spacing, grid.periodic) * fluid
    closed = is_closed(bcs) and dirichlet is None
    anorm = 2.0 * jnp.max(diag)
    if closed:
        # Remove the constant null space: zero-mean right-hand side and a rank-one term.
        nfluid = jnp.maximum(jnp.sum(fluid), 1.0)
        rhs = rhs - fluid * (jnp.sum(rhs) / nfluid)
        scale_rank_one = jnp.sum(diag * fluid) / nfluid
        anorm = anorm + scale_rank_one

        def operator(q):
            return apply(q) + fluid * (scale_rank_one * jnp.sum(q * fluid) / nfluid)

    else:
        operator = apply

    precond = preconditioner(grid, weights, stencil, config, dirichlet, keep_buffers)
    # An absolute floor: without it a right-hand side that is only roundoff (a flow already
    # divergence free) runs PCG to max_iterations chasing a relative tolerance it cannot meet.
    eps = jnp.finfo(rhs.dtype).eps
    scale = functools.reduce(jnp.maximum, [jnp.max(jnp.abs(fa)) / h for fa, h in zip(flux, grid.spacing)])
    atol = ROUNDOFF_FLOOR * eps * scale * jnp.sqrt(jnp.sum(fluid))
    dq, stats = solve_spd(
        operator,
        rhs,
        rtol=config.rtol,
        max_steps=config.max_iterations,
        preconditioner=precond,
        atol=jax.lax.stop_gradient(atol),
        anorm=jax.lax.stop_gradient(anorm),
        vmap=config.vmap,
    )
    u = subtract_gradient(u_star, dq * fluid, grid, bcs, fractions, u_solid)
    return u, (q0 + dq) * fluid, stats


def subtract_gradient(u, q, grid: Grid, bcs: Boundaries, fractions, u_solid):
    """``u - grad q`` on the faces whose velocity the projection may change; fully solid faces
    (fluid fraction 0) take the solid's velocity ``u_solid``."""
    qp = pad_pressure(q, grid, bcs)
    out = []
    for a, (ua, f, us) in enumerate(zip(u, fractions, u_solid)):
        g = cell_gradient(qp, a, grid.spacing[a], grid.periodic[a])
        out.append(jnp.where(f > 0, ua - boundary_face_mask(grid, bcs, a, ua.dtype) * g, us))
    return tuple(out)


def flux_divergence(u, grid: Grid, fractions, u_solid):
    """Divergence of the face fluxes ``f u + (1 - f) u_solid`` (1/time): what projection zeroes."""
    flux = tuple(f * ua + (1.0 - f) * us for f, ua, us in zip(fractions, u, u_solid))
    return divergence(flux, grid.spacing, grid.periodic)
