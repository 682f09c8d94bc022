"""Geometric multigrid V-cycle, used as the preconditioner of the pressure PCG.

Cell-centred multigrid on the weighted Poisson operator ``-div(w grad q)``: each coarser level halves
every axis and doubles the spacing; a coarse face's weight is the mean of the fine faces it covers
(so obstacles and open sides survive coarsening); restriction is the mean of the 2^d children and
prolongation copies a coarse value to its children (restriction is a multiple of the transpose of
prolongation). The smoother is damped Jacobi, the same number of sweeps before and after the
coarse correction, so the V-cycle is a symmetric positive definite operator, as PCG requires.
Sweeps run inside ``lax.fori_loop``: unrolled chains of stencils compile to slower code on CPU.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from ..boundary import Boundaries
from ..grid import Grid


def coarsen_weights(grid: Grid, weights):
    """Face weights of the next coarser level."""
    out = []
    for a, w in enumerate(weights):
        idx = [slice(None)] * grid.ndim
        idx[a] = slice(0, None, 2)
        w = w[tuple(idx)]
        for b in range(grid.ndim):
            if b == a:
                continue
            shape = list(w.shape)
            shape[b : b + 1] = [shape[b] // 2, 2]
            w = w.reshape(shape).mean(axis=b + 1)
        out.append(w)
    return tuple(out)


def restrict(r: jnp.ndarray) -> jnp.ndarray:
    """Mean of each block of 2^d cells."""
    shape = []
    for n in r.shape:
        shape += [n // 2, 2]
    return r.reshape(shape).mean(axis=tuple(range(1, 2 * r.ndim, 2)))


def prolong(e: jnp.ndarray) -> jnp.ndarray:
    """Copy each coarse value to its 2^d children."""
    expanded = e.reshape(sum(((n, 1) for n in e.shape), ()))
    shape = sum(((n, 2) for n in e.shape), ())
    return jnp.broadcast_to(expanded, shape).reshape(tuple(2 * n for n in e.shape))


def levels(grid: Grid, min_cells: int = 4):
    """The grids of the hierarchy, finest first: halve while every axis stays even and >= 2 min_cells."""
    grids = [grid]
    while all(n % 2 == 0 and n // 2 >= min_cells for n in grids[-1].shape):
        grids.append(grids[-1].coarsen())
    return grids


def vcycle_preconditioner(grid: Grid, bcs: Boundaries, weights, fluid, smoothing: int = 2):
    """Return ``r -> z``, one V-cycle from a zero guess on ``-div(w grad q) z = r``."""
    from .pressure import poisson  # the operator lives with the projection

    omega = 0.8 if grid.ndim == 2 else 6.0 / 7.0
    grids = levels(grid)
    ops = []
    w = weights
    for level, g in enumerate(grids):
        if level > 0:
            w = coarsen_weights(grids[level - 1], w)
        apply, diag, _ = poisson(g, bcs, w)
        ops.append((apply, diag))
    coarse_sweeps = min(4 * max(grids[-1].shape), 200)

    def jacobi(level, r, x, sweeps):
        apply, diag = ops[level]

        def sweep(_, x):
            return x + omega * (r - apply(x)) / diag

        return lax.fori_loop(0, sweeps, sweep, x)

    def cycle(level, r):
        apply, diag = ops[level]
        if level == len(grids) - 1:
            return jacobi(level, r, omega * r / diag, coarse_sweeps - 1)
        x = jacobi(level, r, omega * r / diag, smoothing - 1)
        x = x + prolong(cycle(level + 1, restrict(r - apply(x))))
        return jacobi(level, r, x, smoothing)

    def precondition(r):
        return cycle(0, r) * fluid + (1.0 - fluid) * r

    return precondition
