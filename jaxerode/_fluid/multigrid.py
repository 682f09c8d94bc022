"""Geometric multigrid V-cycle, used as the preconditioner of the pressure PCG.

Cell-centred multigrid on the weighted Poisson operator ``-div(w grad q)``: each coarser level halves
every axis and doubles the spacing; a coarse face's weight is the mean of the fine faces it covers
(so obstacles and open sides survive coarsening), and each level's operator is the rediscretised
stencil (``stencil_operator``). Restriction is the mean of the 2^d children and prolongation copies
a coarse value to its children (restriction is 2^-d times the transpose of prolongation).

The smoother is red-black Gauss-Seidel (``smoother``; damped Jacobi is an option), ``smoothing``
sweeps before and after each coarse correction, red-black before and black-red after, so the
sequence of updates is a palindrome and the V-cycle a symmetric positive definite operator, as PCG
requires. On every level but the coarsest it runs on the parity sub-lattices
(``_SplitGaussSeidel``), where a half-sweep touches only the cells it updates.

Compiled-code shape matters as much as the arithmetic on CPU: XLA fuses an elementwise producer
into each consumer, so chained stencils without a materialised array between them recompute every
point 2d + 1 times per stencil, compounding. The sweeps therefore run as ``lax.fori_loop`` carries
(XLA inlines loops of one trip, so none has one), and each operator reads its neighbours from one
padded copy of its argument.
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
from jax import lax

from .._grid import Grid, materialise, take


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
    """One ghost layer on every side: zeros, or the wrapped values along periodic axes (``None``:
    no ghost layer on that axis)."""
    qp = jnp.pad(q, [(0, 0) if p is None or p else (1, 1) for p in periodic])
    if any(periodic):
        qp = jnp.pad(qp, [(1, 1) if p else (0, 0) for p in periodic], mode="wrap")
    return qp


def _offset(qp, axis: int, side: int):
    """The interior of a padded array displaced by ``side`` cells along ``axis``."""
    return qp[
        tuple(slice(1 + side, qp.shape[a] - 1 + side) if a == axis else slice(1, -1) for a in range(qp.ndim))
    ]


def stencil_parts(grid: Grid, weights, dirichlet=None, keep_buffers=False):
    """``stencil_operator``'s ``(apply, diag, keep)`` and the off-diagonal coefficients
    ``((lo_a, hi_a) per axis)`` (1/length^2); ``keep_buffers``: the coefficients are materialised
    (``grid.materialise``). ``vcycle_preconditioner(fine=...)`` takes it as its finest level."""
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
    if keep_buffers:
        diag, keep, coeffs = materialise((diag, keep, coeffs))

    def apply(q):
        # One padded copy read at 2d + 1 offsets: XLA materialises it once, where shifting q
        # per neighbour lets it fuse (and recompute) the producer of q into every shift.
        qp = _pad(q, grid.periodic)
        out = diag * q
        for a, (lo, hi) in enumerate(coeffs):
            out = out - lo * _offset(qp, a, -1) - hi * _offset(qp, a, 1)
        return out

    return apply, diag, keep, coeffs


def stencil_operator(grid: Grid, weights, dirichlet=None, keep_buffers=False):
    """The operator ``q -> -div(w grad q)`` in stencil form, its diagonal and the mask of free cells.

    ``A q = diag q - sum_a (lo_a q[i-1] + hi_a q[i+1])`` with ``lo_a = w_a[i] / h_a^2`` and
    ``hi_a = w_a[i+1] / h_a^2``. Cells whose diagonal vanishes (inside solids) and ``dirichlet``
    cells (held at q = 0) are identity rows whose neighbours see q = 0; the faces into a Dirichlet
    cell keep their weight in its neighbours' diagonals. ``keep_buffers``: see ``stencil_parts`` (for
    weights that change every step).
    """
    apply, diag, keep, _ = stencil_parts(grid, weights, dirichlet, keep_buffers)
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


class _SplitGaussSeidel:
    """Red-black Gauss-Seidel on the 2^d parity sub-lattices of a grid with even sides.

    Sub-lattice ``p`` (a parity per axis) holds the cells ``2 i + p``. All neighbours of a cell lie
    in sub-lattices of the other colour, so a half-sweep updates half the cells reading only the
    other half: half the work of the whole operator applied under a colour mask
    (``smoother="rbgs_masked"``). Each colour's 2^(d-1) sub-lattices are stacked on leading axes
    indexed by the parities of axes 1..d-1 (axis 0's parity follows from the colour), so a
    half-sweep is one elementwise kernel: along axis ``a >= 1`` a cell's neighbours lie in the
    other colour's sub-lattice with parity ``a`` flipped (the stack reversed along that axis),
    along axis 0 in the one at the same stack index; which of the two neighbours is shifted by one
    cell depends on the parity (a select). Restriction and prolongation act on the sub-lattices
    directly: the 2^d children of coarse cell ``I`` are entry ``I`` of every sub-lattice.
    """

    def __init__(self, grid: Grid, coeffs, diag):
        d = grid.ndim
        self.ndim = d
        self.periodic = grid.periodic
        self.stack = d - 1  # leading stack axes
        # bits[k]: whether the parity of axis k + 1 is odd, broadcast over the stacked arrays.
        self.bits = [
            jnp.arange(2).reshape([2 if b == k else 1 for b in range(self.stack + d)]) == 1
            for k in range(self.stack)
        ]
        par = sum(b.astype(jnp.int32) for b in self.bits) % 2
        self.odd0 = (par == 1, par == 0)  # whether axis 0's parity is odd, red and black
        inv = 1.0 / diag
        fields = [inv, diag] + [c for pair in coeffs for c in pair]
        self.coeffs = [[self.split(f, colour) for f in fields] for colour in (0, 1)]

    def split(self, q, colour: int):
        """The stacked sub-lattices of one colour (0 red, 1 black) of a whole-grid array."""
        subs = []
        for rest in itertools.product((0, 1), repeat=self.stack):
            p0 = (sum(rest) + colour) % 2
            subs.append(q[tuple(slice(o, None, 2) for o in (p0, *rest))])
        return jnp.stack(subs).reshape((2,) * self.stack + subs[0].shape)

    def merge(self, red, black):
        """The whole-grid array from its stacked red and black sub-lattices."""
        d = self.ndim
        m = red.shape[self.stack :]
        subs = {}
        for rest in itertools.product((0, 1), repeat=self.stack):
            par = sum(rest) % 2
            subs[(par, *rest)] = red[rest]
            subs[(1 - par, *rest)] = black[rest]
        stacked = jnp.stack([subs[p] for p in itertools.product((0, 1), repeat=d)]).reshape((2,) * d + m)
        order = [i for a in range(d) for i in (d + a, a)]
        return stacked.transpose(order).reshape(tuple(2 * n for n in m))

    def neighbour_sum(self, colour: int, other, coeffs):
        """``sum_a lo_a x[i - e_a] + hi_a x[i + e_a]`` on the sub-lattices of ``colour``, from
        ``other``, the stacked values on the other colour."""
        k, d = self.stack, self.ndim
        # One padded copy (XLA materialises it) read at static offsets; none on the stack axes.
        xp = _pad(other, (None,) * k + tuple(self.periodic))

        def offset(x, a, s):
            idx = [slice(None)] * k + [slice(1, n - 1) for n in x.shape[k:]]
            idx[k + a] = slice(1 + s, x.shape[k + a] - 1 + s)
            return x[tuple(idx)]

        total = 0
        for a in range(d):
            x = xp if a == 0 else lax.rev(xp, (a - 1,))
            odd = self.odd0[colour] if a == 0 else self.bits[a - 1]
            # Parity 0: the cell below is one sub-lattice cell lower, the one above aligned.
            lo = jnp.where(odd, offset(x, a, 0), offset(x, a, -1))
            hi = jnp.where(odd, offset(x, a, 1), offset(x, a, 0))
            total = total + coeffs[2 + 2 * a] * lo + coeffs[3 + 2 * a] * hi
        return total

    def update(self, colour: int, rs, other):
        """One half-sweep: the new values of ``colour`` from those of the other colour."""
        coeffs = self.coeffs[colour]
        return coeffs[0] * (rs[colour] + self.neighbour_sum(colour, other, coeffs))

    def sweeps(self, rs, x, first: int, count: int):
        """``count`` sweeps, each a half-sweep of colour ``first`` and one of the other, from
        ``x``, the values on the other colour; returns the values on ``first`` and the other."""

        # A fori_loop whose carry is both colours: XLA materialises each half-sweep (fused into
        # the next, it would be recomputed at every neighbour), and no colour is copied from one
        # carry slot to another, as a loop over single half-sweeps with a cond had to (0.11
        # against 0.20 ms per half-sweep at 64^3, timed alone). The colours are static.
        def body(i, carry):
            _, other = carry
            mine = self.update(first, rs, other)
            return mine, self.update(1 - first, rs, mine)

        if count > 1:
            return lax.fori_loop(0, count, body, (x, x))  # the first slot is only overwritten

        # XLA inlines a loop of one trip and fused its two half-sweeps (twice as slow at 64^3):
        # one half-sweep per trip instead, the colour picked by a cond.
        def half(i, carry):
            x, _ = carry
            mine = lambda x: self.update(first, rs, x)
            other = lambda x: self.update(1 - first, rs, x)
            return lax.cond(i == 0, mine, other, x), x

        other, mine = lax.fori_loop(0, 2, half, (x, x))
        return mine, other

    def cycle(self, r, smoothing: int, coarse):
        """A V-cycle on this level: ``smoothing`` sweeps before and after ``coarse`` (the
        correction from the next level, a function of the restricted residual), red-black before
        and black-red after, so that the V-cycle is symmetric."""
        rs = (self.split(r, 0), self.split(r, 1))
        # From a zero guess: the first red half-sweep reads zeros and gives rs / diag.
        red, black = self.sweeps(rs, jnp.zeros_like(rs[1]), 0, smoothing)
        # After a black half-sweep the black residual is zero: only red cells restrict.
        residual = rs[0] + self.neighbour_sum(0, black, self.coeffs[0]) - self.coeffs[0][1] * red
        # A sum of the stacked slices: a reduction over the stack axes compiled to a slow kernel.
        total = sum(residual[p] for p in itertools.product((0, 1), repeat=self.stack))
        e = coarse(total * (0.5**self.ndim))
        # The black half-sweep that follows overwrites black cells: only red takes the correction.
        black, red = self.sweeps(rs, red + e, 1, smoothing)
        return self.merge(red, black)


def vcycle_preconditioner(
    grid: Grid,
    weights,
    fluid,
    smoothing: int = 2,
    *,
    smoother: str | None = None,
    coarse_sweeps: int | None = None,
    min_cells: int = 4,
    keep_buffers: bool = False,
    fine=None,
):
    """Return ``r -> z``, one V-cycle from a zero guess on ``-div(w grad q) z = r``.

    ``smoother``: ``"rbgs"`` (the default: red-black Gauss-Seidel on the parity sub-lattices,
    ``_SplitGaussSeidel``), ``"rbgs_masked"`` (the same updates computed on the whole grid under
    colour masks: the reference, twice the work) or ``"jacobi"`` (damped).
    ``coarse_sweeps``: sweeps on the coarsest grid (default 4 n Jacobi sweeps, at most 200, or n
    Gauss-Seidel sweeps on its n cells a side, masked). The coarsest grid has at least
    ``min_cells`` cells a side. ``keep_buffers``: each level's coefficients are materialised once
    (``grid.materialise``), where XLA would recompute them from the weights in every kernel that
    reads them; for weights that change every step (moving solids), not for still ones, whose
    hierarchy XLA hoists out of a rollout. ``fine``: the finest level's ``stencil_parts`` of the
    same ``weights`` where the caller has built them already (the operator PCG applies), so that
    they are not built twice.
    """
    if smoother is None:
        smoother = "rbgs"
    if smoother not in ("jacobi", "rbgs", "rbgs_masked"):
        raise ValueError(f"smoother must be 'jacobi', 'rbgs' or 'rbgs_masked', got {smoother!r}")
    grids = levels(grid, min_cells)
    data = []
    w = weights
    for level, g in enumerate(grids):
        if level > 0:
            w = coarsen_weights(grids[level - 1], w)
        if level == 0 and fine is not None:
            apply, diag, _, coeffs = fine
        else:
            apply, diag, _, coeffs = stencil_parts(g, w, keep_buffers=keep_buffers)
        inv = 1.0 / diag
        split = None
        if smoother == "jacobi":
            omega = 0.8 if grid.ndim == 2 else 6.0 / 7.0
            masks = (omega * inv,)
        else:
            red, black = _colours(g.shape, diag.dtype)
            masks = (red * inv, black * inv)
            if smoother == "rbgs" and level < len(grids) - 1:
                split = _SplitGaussSeidel(g, coeffs, diag)
        data.append((apply, masks, split))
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
        apply, masks, split = data[level]
        if split is not None:
            return split.cycle(r, smoothing, lambda rc: cycle(level + 1, rc))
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
