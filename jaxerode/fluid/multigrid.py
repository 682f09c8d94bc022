"""Geometric multigrid V-cycle, used as the preconditioner of the pressure PCG.

Cell-centred multigrid on the weighted Poisson operator ``-div(w grad q)``: each coarser level halves
every axis and doubles the spacing; a coarse face's weight is the mean of the fine faces it covers
(so obstacles and open sides survive coarsening), and each level's operator is the rediscretised
stencil (``stencil_operator``). Restriction is the mean of the 2^d children and prolongation copies
a coarse value to its children (restriction is 2^-d times the transpose of prolongation).

The smoother is damped Jacobi in 2D and red-black Gauss-Seidel in 3D (``smoother``), ``smoothing``
sweeps before and after each coarse correction; Gauss-Seidel goes red-black before and black-red
after, so the sequence of updates is a palindrome and the V-cycle a symmetric positive definite
operator, as PCG requires.

Compiled-code shape matters as much as the arithmetic on CPU: XLA fuses an elementwise producer
into each consumer, so chained stencils without a materialised array between them recompute every
point 2d + 1 times per stencil, compounding. The sweeps therefore run as ``lax.fori_loop`` carries
(XLA inlines loops of one trip, so the structure keeps chains short), and each operator reads its
neighbours from one padded copy of its argument.
"""

from __future__ import annotations

import itertools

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


def restrict(r: jnp.ndarray) -> jnp.ndarray:
    """Mean of each block of 2^d cells."""
    # A sum of 2^d strided slices, not a reshaped mean, which XLA compiles to a slow CPU reduction
    # over the interleaved block axes (projections interleaved in one process: 11.2 to 10.2 ms at
    # 256^2, 46.2 to 41.4 ms at 64^3, no change at 128^2).
    total = 0
    for offs in itertools.product((0, 1), repeat=r.ndim):
        total = total + r[tuple(slice(o, None, 2) for o in offs)]
    return total * (0.5**r.ndim)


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
    smoother: str | None = None,
    coarse_sweeps: int | None = None,
    min_cells: int = 4,
):
    """Return ``r -> z``, one V-cycle from a zero guess on ``-div(w grad q) z = r``.

    ``smoother``: ``"jacobi"`` (damped) or ``"rbgs"`` (red-black Gauss-Seidel); by default Jacobi in
    2D and Gauss-Seidel in 3D, the faster of the two per smoke step in ``benchmarks/fluid.py``.
    ``coarse_sweeps``: sweeps on the coarsest grid (default 4 n Jacobi sweeps, at most 200, or n
    Gauss-Seidel sweeps on its n cells a side). The coarsest grid has at least ``min_cells`` cells a side.
    """
    if smoother is None:
        smoother = "jacobi" if grid.ndim == 2 else "rbgs"
    if smoother not in ("jacobi", "rbgs"):
        raise ValueError(f"smoother must be 'jacobi' or 'rbgs', got {smoother!r}")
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
        x = x + prolong(cycle(level + 1, restrict(r - apply(x))))
        # The reverse order of the pre-smoothing (black first): the V-cycle is symmetric.
        return updates(level, r, x, k * smoothing)

    def precondition(r):
        # Identity on solid cells; masking both sides keeps the operator symmetric.
        return cycle(0, r * fluid) * fluid + (1.0 - fluid) * r

    return precondition
