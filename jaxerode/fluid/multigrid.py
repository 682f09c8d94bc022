"""Geometric multigrid V-cycle, used as the preconditioner of the pressure PCG.

Cell-centred multigrid on the weighted Poisson operator ``-div(w grad q)``: each coarser level halves
every axis and doubles the spacing; a coarse face's weight is the mean of the fine faces it covers
(so obstacles and open sides survive coarsening), and each level's operator is the rediscretised
stencil (``stencil_operator``). Restriction is ``2^-d`` times the transpose of prolongation, so the
V-cycle is symmetric; with the smoother's sweeps in a palindromic order it is a symmetric positive
definite operator, as PCG requires.
Sweeps run inside ``lax.fori_loop``: unrolled chains of stencils compile to slower code on CPU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from ..boundary import Boundaries
from ..grid import Grid, take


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


def _neighbour(q, axis: int, side: int, periodic: bool):
    """``q`` at the neighbouring cell ``i + side`` (side = -1 or 1) along ``axis``; zero beyond a
    non-periodic side (a wall's face weight is zero, an open side's ghost pressure is zero)."""
    if periodic:
        return jnp.roll(q, -side, axis=axis)
    cfg = [(0, 0, 0)] * q.ndim
    cfg[axis] = (-1, 1, 0) if side > 0 else (1, -1, 0)
    return lax.pad(q, jnp.zeros((), q.dtype), cfg)


def _pad(q, periodic):
    """One ghost layer on every side: zeros, or the wrapped values along periodic axes."""
    qp = jnp.pad(q, [(0, 0) if p else (1, 1) for p in periodic])
    if any(periodic):
        qp = jnp.pad(qp, [(1, 1) if p else (0, 0) for p in periodic], mode="wrap")
    return qp


def _offset(qp, axis: int, side: int):
    """The interior of a padded array displaced by ``side`` cells along ``axis``."""
    return qp[
        tuple(slice(1 + side, qp.shape[a] - 1 + side) if a == axis else slice(1, -1) for a in range(qp.ndim))
    ]


def stencil_operator(grid: Grid, weights, dirichlet=None):
    """The operator ``q -> -div(w grad q)`` in stencil form, its diagonal and the mask of free cells.

    ``A q = diag q - sum_a (lo_a q[i-1] + hi_a q[i+1])`` with ``lo_a = w_a[i] / h_a^2`` and
    ``hi_a = w_a[i+1] / h_a^2``. Cells whose diagonal vanishes (inside solids) and ``dirichlet``
    cells (held at q = 0) are identity rows whose neighbours see q = 0; the faces into a Dirichlet
    cell keep their weight in its neighbours' diagonals.
    """
    diag = 0
    lo_hi = []
    for a, w in enumerate(weights):
        h2 = grid.spacing[a] ** 2
        n = grid.shape[a]
        if grid.periodic[a]:
            lo, hi = w / h2, jnp.roll(w, -1, axis=a) / h2
        else:
            lo, hi = take(w, a, 0, n) / h2, take(w, a, 1, n + 1) / h2
        diag = diag + lo + hi
        lo_hi.append((lo, hi))
    fixed = diag <= 0
    if dirichlet is not None:
        fixed = fixed | dirichlet
    keep = jnp.where(fixed, 0.0, 1.0).astype(diag.dtype)
    diag = jnp.where(fixed, 1.0, diag)
    coeffs = []
    for a, (lo, hi) in enumerate(lo_hi):
        p = grid.periodic[a]
        coeffs.append((lo * keep * _neighbour(keep, a, -1, p), hi * keep * _neighbour(keep, a, 1, p)))

    def apply(q):
        # One padded copy read at 2d + 1 offsets: XLA materialises it once, where shifting q
        # per neighbour lets it fuse (and recompute) the producer of q into every shift.
        qp = _pad(q, grid.periodic)
        out = diag * q
        for a, (lo, hi) in enumerate(coeffs):
            out = out - lo * _offset(qp, a, -1) - hi * _offset(qp, a, 1)
        return out

    return apply, diag, keep


def restrict_constant(r: jnp.ndarray) -> jnp.ndarray:
    """Mean of each block of 2^d cells."""
    shape = []
    for n in r.shape:
        shape += [n // 2, 2]
    return r.reshape(shape).mean(axis=tuple(range(1, 2 * r.ndim, 2)))


def prolong_constant(e: jnp.ndarray) -> jnp.ndarray:
    """Copy each coarse value to its 2^d children."""
    expanded = e.reshape(sum(((n, 1) for n in e.shape), ()))
    shape = sum(((n, 2) for n in e.shape), ())
    return jnp.broadcast_to(expanded, shape).reshape(tuple(2 * n for n in e.shape))


def prolong_linear(e: jnp.ndarray, grid: Grid, weights) -> jnp.ndarray:
    """Linear interpolation of a coarse cell field onto its children, axis by axis, each child at
    ``e + (w / 4) (e_nb - e)`` with ``e_nb`` the parent's neighbour on the child's side and ``w``
    the coarse face weight between them: (bi/tri)linear in open fluid, a copy of the parent across
    walls and solids (zero normal gradient), towards zero beyond an open side."""
    for a in range(e.ndim):
        n = e.shape[a]
        w = weights[a]
        if grid.periodic[a]:
            wl, wh = w, jnp.roll(w, -1, axis=a)
            below, above = jnp.roll(e, 1, axis=a), jnp.roll(e, -1, axis=a)
        else:
            wl, wh = take(w, a, 0, n), take(w, a, 1, n + 1)
            below, above = _neighbour(e, a, -1, False), _neighbour(e, a, 1, False)
        for b in range(a):  # axes already refined: the coarse weight covers both children
            wl, wh = jnp.repeat(wl, 2, axis=b), jnp.repeat(wh, 2, axis=b)
        first = e + 0.25 * wl * (below - e)
        second = e + 0.25 * wh * (above - e)
        shape = list(e.shape)
        shape[a] = 2 * n
        e = jnp.stack([first, second], axis=a + 1).reshape(shape)
    return e


def levels(grid: Grid, min_cells: int = 4):
    """The grids of the hierarchy, finest first: halve while every axis stays even and >= 2 min_cells."""
    grids = [grid]
    while all(n % 2 == 0 and n // 2 >= min_cells for n in grids[-1].shape):
        grids.append(grids[-1].coarsen())
    return grids


def _colours(shape, dtype):
    """Masks of the red (even index sum) and black cells."""
    idx = sum(
        jnp.arange(n).reshape([-1 if b == a else 1 for b in range(len(shape))]) for a, n in enumerate(shape)
    )
    red = (jnp.broadcast_to(idx, shape) % 2 == 0).astype(dtype)
    return red, 1.0 - red


def vcycle_preconditioner(
    grid: Grid,
    bcs: Boundaries,
    weights,
    fluid,
    smoothing: int = 2,
    *,
    smoother: str = "jacobi",
    prolongation: str = "constant",
    coarse_sweeps: int | None = None,
    min_cells: int = 4,
):
    """Return ``r -> z``, one V-cycle from a zero guess on ``-div(w grad q) z = r``."""
    grids = levels(grid, min_cells)
    data = []
    w = weights
    for level, g in enumerate(grids):
        if level > 0:
            w = coarsen_weights(grids[level - 1], w)
        apply, diag, _ = stencil_operator(g, w)
        inv = 1.0 / diag
        if smoother == "jacobi":
            omega = 0.8 if grid.ndim == 2 else 6.0 / 7.0
            masks = (omega * inv,)
        else:
            red, black = _colours(g.shape, diag.dtype)
            masks = (red * inv, black * inv)
        data.append((apply, masks, w))
    k = len(masks)  # updates per sweep
    if coarse_sweeps is None:
        coarse_sweeps = min(4 * max(grids[-1].shape), 200) if k == 1 else max(grids[-1].shape)

    if prolongation == "constant":

        def prolong(level, e):
            return prolong_constant(e)

        def restrict(level, r):
            return restrict_constant(r)

    else:

        def prolong(level, e):
            return prolong_linear(e, grids[level], data[level][2])

        def restrict(level, r):
            coarse = jax.ShapeDtypeStruct(grids[level].shape, r.dtype)
            (out,) = jax.linear_transpose(lambda e: prolong(level, e), coarse)(r)
            return out * (0.5**grid.ndim)

    def updates(level, r, x, count):
        """``count`` updates ``x += m (r - A x)``, the masks taken in turn from the second
        (black first for Gauss-Seidel), in a ``fori_loop`` (XLA materialises its carry; chained
        stencils fused into one another would recompute each other's points)."""
        apply, masks, _ = data[level]
        if k == 1:
            return lax.fori_loop(0, count, lambda i, x: x + masks[0] * (r - apply(x)), x)
        stacked = jnp.stack(masks)

        def update(i, x):
            m = lax.dynamic_index_in_dim(stacked, (i + 1) % k, keepdims=False)
            return x + m * (r - apply(x))

        return lax.fori_loop(0, count, update, x)

    def cycle(level, r):
        apply, masks, _ = data[level]
        x = masks[0] * r  # the first update from a zero guess
        if level == len(grids) - 1:
            # Jacobi: coarse_sweeps updates; Gauss-Seidel: red (black red) x coarse_sweeps
            return updates(level, r, x, k * coarse_sweeps - (k == 1))
        x = updates(level, r, x, k * smoothing - 1)
        x = x + prolong(level + 1, cycle(level + 1, restrict(level + 1, r - apply(x))))
        # The reverse order of the pre-smoothing (black first): the V-cycle is symmetric.
        return updates(level, r, x, k * smoothing)

    def precondition(r):
        return cycle(0, r) * fluid + (1.0 - fluid) * r

    return precondition
