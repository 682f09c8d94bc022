"""Regular grids in 2D and 3D: cell-centred and MAC-staggered layouts, sampling, stencils.

Conventions (written once, used everywhere):

* Axis ``a`` of an array is world axis ``a`` (x, y, z); arrays are indexed ``[i, j(, k)]``.
* Cell ``i`` along axis ``a`` has its centre at ``origin[a] + (i + 1/2) * spacing[a]``.
* A MAC face field for axis ``a`` stores the ``a`` component of a vector on the faces normal to
  ``a``: face ``i`` lies at ``origin[a] + i * spacing[a]``. Along a closed (non-periodic) axis there
  are ``n + 1`` faces, the first and last on the domain boundary; along a periodic axis there are
  ``n`` (face ``i`` is the left face of cell ``i``, face ``n`` is face ``0``).
* Stencils work on *padded* arrays: one ghost layer on every side, filled by the boundary
  conditions (``jaxerode._boundary``), so the same code serves walls, inflows, outflows and periods.
* Units: lengths in metres (or any consistent length unit), like ``spacing`` and ``origin``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name
from jax.interpreters import ad, batching, mlir


@dataclasses.dataclass(frozen=True)
class Grid:
    """A regular axis-aligned grid of ``shape`` cells.

    Attributes:
        shape: cells per axis, 2 or 3 entries.
        spacing: cell size per axis (length units), all positive.
        origin: world position of the lower corner of cell ``(0, ..., 0)`` (length units).
        periodic: whether each axis wraps around.
    """

    shape: tuple[int, ...]
    spacing: tuple[float, ...]
    origin: tuple[float, ...] | None = None
    periodic: tuple[bool, ...] | None = None

    def __post_init__(self):
        shape = tuple(int(n) for n in self.shape)
        ndim = len(shape)
        if ndim not in (2, 3):
            raise ValueError(f"Grid.shape must have 2 or 3 entries, got {self.shape!r}")
        if any(n < 2 for n in shape):
            raise ValueError(f"Grid.shape entries must be at least 2, got {self.shape!r}")
        spacing = self.spacing
        if np.ndim(spacing) == 0:
            spacing = (spacing,) * ndim
        spacing = tuple(float(h) for h in spacing)
        if len(spacing) != ndim or any(not (h > 0 and math.isfinite(h)) for h in spacing):
            raise ValueError(f"Grid.spacing must be {ndim} positive numbers, got {self.spacing!r}")
        origin = (0.0,) * ndim if self.origin is None else tuple(float(o) for o in self.origin)
        if len(origin) != ndim:
            raise ValueError(f"Grid.origin must have {ndim} entries, got {self.origin!r}")
        periodic = (False,) * ndim if self.periodic is None else tuple(bool(p) for p in self.periodic)
        if len(periodic) != ndim:
            raise ValueError(f"Grid.periodic must have {ndim} entries, got {self.periodic!r}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "periodic", periodic)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> tuple[float, ...]:
        """Extent of the domain per axis (length units)."""
        return tuple(n * h for n, h in zip(self.shape, self.spacing))

    @property
    def min_spacing(self) -> float:
        return min(self.spacing)

    @property
    def cell_volume(self) -> float:
        return math.prod(self.spacing)

    def face_shape(self, axis: int) -> tuple[int, ...]:
        """Array shape of the MAC face field normal to ``axis``."""
        extra = 0 if self.periodic[axis] else 1
        return tuple(n + (extra if a == axis else 0) for a, n in enumerate(self.shape))

    def offsets(self, axis: int | None) -> tuple[float, ...]:
        """Per-axis index offset of a layout: 0.5 for cell centres, 0 along a face's own axis."""
        return tuple(0.0 if a == axis else 0.5 for a in range(self.ndim))

    def coordinates(self, axis: int | None = None, dtype=None) -> jnp.ndarray:
        """World coordinates of cell centres (``axis=None``) or of the faces normal to ``axis``.

        Returns an array of shape ``layout_shape + (ndim,)`` (length units).
        """
        shape = self.shape if axis is None else self.face_shape(axis)
        off = self.offsets(axis)
        axes = [self.origin[a] + (np.arange(shape[a]) + off[a]) * self.spacing[a] for a in range(self.ndim)]
        mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        return jnp.asarray(mesh, dtype=dtype)

    def cell_centres(self, dtype=None) -> jnp.ndarray:
        """World coordinates of the cell centres, shape ``shape + (ndim,)`` (length units)."""
        return self.coordinates(None, dtype)

    def face_centres(self, axis: int, dtype=None) -> jnp.ndarray:
        """World coordinates of the faces normal to ``axis``, shape ``face_shape(axis) + (ndim,)``."""
        return self.coordinates(axis, dtype)

    def coarsen(self) -> Grid:
        """The grid with half as many cells per axis (each coarse cell is 2^d fine cells)."""
        if any(n % 2 for n in self.shape):
            raise ValueError(f"cannot coarsen a grid of shape {self.shape}: every entry must be even")
        return Grid(
            tuple(n // 2 for n in self.shape),
            tuple(2 * h for h in self.spacing),
            self.origin,
            self.periodic,
        )


# ---------------------------------------------------------------------------------------------
# Stencils on padded arrays (one ghost layer on every side).


def take(x: jnp.ndarray, axis: int, start: int, stop: int) -> jnp.ndarray:
    """``x[start:stop]`` along ``axis`` (a static slice, never a gather)."""
    idx = [slice(None)] * x.ndim
    idx[axis] = slice(start, stop)
    return x[tuple(idx)]


@jax.custom_jvp
def materialise(tree):
    """``tree`` (a pytree of arrays) unchanged, as a buffer of its own in the compiled program.

    XLA on the CPU fuses a chain of cheap elementwise operations into every consumer, so a value
    read by many kernels (the face fractions of a moving solid, the Poisson coefficients that every
    multigrid level splits into sub-lattices) is recomputed in each (``benchmarks/fluid.py``'s
    moving-sphere cases, ``docs/architecture.md``). ``lax.optimization_barrier`` does not stop that
    fusion on the CPU; the result of a loop whose trip count XLA cannot prove is a buffer. The loop
    runs once (twice where the first entry is NaN) and never changes a value. Derivatives pass
    through as the identity. Under ``vmap`` with a batched first leaf every leaf comes out batched.
    Not for values a rollout's loop could hoist (a still obstacle's): XLA does not hoist the loop.
    Other backends get ``tree`` as it is (measured on the CPU only).
    """
    leaves = [x for x in jax.tree.leaves(tree) if jnp.size(x) > 0]
    if not leaves or jax.default_backend() != "cpu":
        return tree
    first = jnp.ravel(jnp.asarray(leaves[0]))[0]
    trips = jnp.where(jnp.isnan(first), 2, 1).astype(jnp.int32)

    def body(carry):
        k, t = carry
        # A select XLA cannot fold (k is never above 1): the loop must copy its carry once.
        return k + 1, jax.tree.map(lambda a: jnp.where(k > 1, jnp.zeros_like(a), a), t)

    return jax.lax.while_loop(lambda c: c[0] < trips, body, (jnp.asarray(0, jnp.int32), tree))[1]


@materialise.defjvp
def _materialise_jvp(primals, tangents):
    return materialise(primals[0]), tangents[0]


def interior(x: jnp.ndarray, skip: int | None = None) -> jnp.ndarray:
    """Strip the ghost layer from every axis except ``skip``."""
    idx = tuple(slice(None) if a == skip else slice(1, -1) for a in range(x.ndim))
    return x[idx]


def shifted(x: jnp.ndarray, axis: int, shift: int) -> jnp.ndarray:
    """The interior of a padded array, displaced by ``shift`` in {-1, 0, 1} along ``axis``."""
    idx = tuple(
        slice(1 + shift, x.shape[a] - 1 + shift) if a == axis else slice(1, -1) for a in range(x.ndim)
    )
    return x[idx]


def laplacian(xp: jnp.ndarray, spacing: tuple[float, ...]) -> jnp.ndarray:
    """Second-order (2d+1)-point Laplacian of a padded array; returns the interior (units 1/length^2)."""
    centre = interior(xp)
    out = jnp.zeros_like(centre)
    for a, h in enumerate(spacing):
        out = out + (shifted(xp, a, 1) - 2 * centre + shifted(xp, a, -1)) / (h * h)
    return out


def cell_gradient(xp: jnp.ndarray, axis: int, spacing: float, periodic: bool) -> jnp.ndarray:
    """Face-normal derivative of a padded cell field along ``axis``: the MAC face layout.

    Face ``i`` is between cells ``i - 1`` and ``i`` (ghosts at ``-1`` and ``n``); second order.
    """
    x = interior(xp, skip=axis)
    d = jnp.diff(x, axis=axis) / spacing  # n + 1 faces, including both boundary faces
    if periodic:
        d = take(d, axis, 0, x.shape[axis] - 2)
    return d


def divergence(u: tuple[jnp.ndarray, ...], spacing: tuple[float, ...], periodic: tuple[bool, ...]):
    """Cell-centred divergence of a MAC face field (units of u per length); second order."""
    out = 0
    for a, (ua, h) in enumerate(zip(u, spacing)):
        if periodic[a]:
            out = out + (jnp.roll(ua, -1, axis=a) - ua) / h
        else:
            n = ua.shape[a]
            out = out + (take(ua, a, 1, n) - take(ua, a, 0, n - 1)) / h
    return out


def weighted_slices(x: jnp.ndarray, starts, coeffs, shape) -> jnp.ndarray:
    """``sum_k coeffs[k] * x[starts[k] : starts[k] + shape]`` over the last ``len(shape)`` axes
    (static starts and weights, dimensionless; the result has the units of ``x``).

    A primitive of its own so that reverse mode reads it back in the same form: its transpose pads
    the cotangent once and sums shifted slices of that. JAX's own transpose of a slice is a pad per
    slice, and XLA on the CPU materialised each one (measured: most of the gradient of the advection).
    """
    starts = tuple(tuple(int(i) for i in st) for st in starts)
    inner = x.shape[x.ndim - len(shape) :]
    for st in starts:
        if len(st) != len(shape) or any(i < 0 or i + m > k for i, m, k in zip(st, shape, inner)):
            raise ValueError(f"weighted_slices: start {st} with shape {tuple(shape)} is outside {inner}")
    return _weighted_slices_p.bind(
        x, starts=starts, coeffs=tuple(float(c) for c in coeffs), shape=tuple(int(m) for m in shape)
    )


def _weighted_slices_impl(x, *, starts, coeffs, shape):
    total = 0
    for st, c in zip(starts, coeffs):
        total = total + c * x[(Ellipsis, *(slice(i, i + m) for i, m in zip(st, shape)))]
    return total


def _weighted_slices_abstract(x, *, starts, coeffs, shape):
    return jax.core.ShapedArray(x.shape[: x.ndim - len(shape)] + shape, x.dtype)


def _weighted_slices_transpose(ct, x, *, starts, coeffs, shape):
    d = len(shape)
    full = x.aval.shape[x.aval.ndim - d :]
    lo = [max(st[a] for st in starts) for a in range(d)]
    hi = [max(full[a] - shape[a] - st[a] for st in starts) for a in range(d)]
    ct_p = jnp.pad(ct, [(0, 0)] * (ct.ndim - d) + list(zip(lo, hi)))
    back = tuple(tuple(lo[a] - st[a] for a in range(d)) for st in starts)
    return [_weighted_slices_p.bind(ct_p, starts=back, coeffs=coeffs, shape=full)]


def _primitive(name, impl, abstract, transpose=None, jvp=None, batch=None):
    """A primitive with one output, lowered through ``impl``'s ``jnp`` code, with the transpose,
    JVP and batching rules given."""
    prim = jax.extend.core.Primitive(name)
    prim.def_impl(impl)
    prim.def_abstract_eval(abstract)
    mlir.register_lowering(prim, mlir.lower_fun(impl, multiple_results=False))
    if transpose is not None:
        ad.primitive_transposes[prim] = transpose
    if jvp is not None:
        ad.primitive_jvps[prim] = jvp
    if batch is not None:
        batching.primitive_batchers[prim] = batch
    return prim


def _linear_primitive(name, impl, abstract, transpose):
    """A primitive linear in its one array argument that acts on its trailing axes: lowered
    through ``impl``'s ``jnp`` code, transposed by ``transpose``, batched on a leading axis."""

    def batch(args, dims, **params):
        (x,), (b,) = args, dims
        return prim.bind(jnp.moveaxis(x, b, 0), **params), 0

    prim = _primitive(name, impl, abstract, batch=batch)
    ad.deflinear2(prim, transpose)
    return prim


_cotangent_buffer_p = _linear_primitive(
    "jaxerode_cotangent_buffer",
    lambda x: x,
    lambda x: jax.core.ShapedArray(x.shape, x.dtype, weak_type=x.weak_type),
    lambda ct, x: [materialise(ct)],
)


def cotangent_buffer(x: jnp.ndarray) -> jnp.ndarray:
    """``x`` unchanged, and its tangent too; in reverse mode its cotangent becomes a buffer of its
    own (``materialise``) before it flows on.

    Where a costly cotangent (the transpose of a 3^d-point interpolation) meets the transposes of
    slices and ghost layers upstream, XLA on the CPU fuses it into their pads and evaluates it
    element by element inside the pad's bounds test; from a buffer the pads are plain copies. The
    value and forward mode compile as without it.
    """
    return _cotangent_buffer_p.bind(x)


_weighted_slices_p = _linear_primitive(
    "jaxerode_weighted_slices", _weighted_slices_impl, _weighted_slices_abstract, _weighted_slices_transpose
)


def pad_ghosts(x: jnp.ndarray, rules) -> jnp.ndarray:
    """One ghost layer on both ends of each of the last ``len(rules)`` axes of ``x``.

    ``rules[a]`` is ``(periodic, (s_lo, c_lo), (s_hi, c_hi))``: a periodic axis wraps; otherwise
    the ghost beyond each end is ``s * edge + c``, with ``edge`` the nearest layer, ``c`` in the
    units of ``x`` and ``s`` dimensionless. Edges and corners come out as padding the axes one after
    another, in order, gives them.

    In 3D on the CPU the copy is one gather from a buffer of its own: one concatenation per axis
    copies the array once per axis, and in a profile of a 64^3 smoke step those copies took 28% of
    the kernel time. In 2D (and on other backends, not measured) the concatenations stay; they
    were faster in 2D. A primitive of its own, so that reverse mode transposes the concatenations
    (slices and adds) whichever way the value was computed, never a scatter.
    """
    d = len(rules)
    per = tuple(bool(r[0]) for r in rules)
    scale = tuple((1.0, 1.0) if r[0] else (float(r[1][0]), float(r[2][0])) for r in rules)
    y = _pad_ghosts_p.bind(x, periodic=per, scale=scale)
    inner = x.shape[x.ndim - d :]
    total = None
    for a, r in enumerate(rules):
        if per[a] or (r[1][1] == 0.0 and r[2][1] == 0.0):
            continue
        # sum_a c_a(i_a) prod_{b > a} s_b(i_b): padding axis a adds c_a, later axes scale it
        term = np.zeros(inner[a] + 2, np.float64)
        term[0], term[-1] = r[1][1], r[2][1]
        term = jnp.asarray(term.reshape([-1 if b == a else 1 for b in range(d)]), x.dtype)
        for b in range(a + 1, d):
            sb = _ghost_scale(inner[b], scale[b])
            if sb is not None:
                term = term * jnp.asarray(sb.reshape([-1 if c == b else 1 for c in range(d)]), x.dtype)
        total = term if total is None else total + term
    return y if total is None else y + total


def _ghost_scale(n, scale):
    if scale == (1.0, 1.0):
        return None
    s = np.ones(n + 2, np.float64)
    s[0], s[-1] = scale
    return s


def _pad_ghosts_chain(x, periodic, scale):
    """The linear part of the padding as one concatenation per axis."""
    lead = x.ndim - len(periodic)

    def scaled(edge, s):
        return edge if s == 1.0 else jnp.zeros_like(edge) if s == 0.0 else s * edge

    for a, per in enumerate(periodic):
        ax, n = lead + a, x.shape[lead + a]
        lo, hi = (
            (take(x, ax, n - 1, n), take(x, ax, 0, 1)) if per else (take(x, ax, 0, 1), take(x, ax, n - 1, n))
        )
        x = jnp.concatenate([scaled(lo, scale[a][0]), x, scaled(hi, scale[a][1])], axis=ax)
    return x


def _pad_ghosts_impl(x, *, periodic, scale):
    d = len(periodic)
    if d < 3 or jax.default_backend() != "cpu":
        # in 2D the concatenations were faster than the gather (measured at 128^2 and 256^2);
        # other backends were not measured
        return _pad_ghosts_chain(x, periodic, scale)
    lead = x.ndim - d
    inner = x.shape[lead:]
    shape = tuple(n + 2 for n in inner)
    index = []
    for per, n in zip(periodic, inner):
        i = np.arange(-1, n + 1)
        index.append(np.mod(i, n) if per else np.clip(i, 0, n - 1))
    # Constant indices (XLA keeps one copy per padded shape); computed from iotas in the program
    # instead, they were fused into the gathers and made the 3D steps slower again.
    flat = np.ravel_multi_index(np.meshgrid(*index, indexing="ij"), inner).astype(np.int32).ravel()
    # a gather from a fused producer runs element by element (0.7 to 1.5 ms a gather at 64^3,
    # against about 0.2 from a buffer)
    x = materialise(x)
    y = jnp.take(x.reshape(x.shape[:lead] + (-1,)), jnp.asarray(flat), axis=lead, mode="clip")
    y = y.reshape(x.shape[:lead] + shape)
    for a, (n, sc) in enumerate(zip(inner, scale)):
        s = _ghost_scale(n, sc)
        if s is None:
            continue
        bshape = [-1 if b == a else 1 for b in range(d)]
        y = y * jnp.asarray(s.reshape(bshape), x.dtype)
        if 0.0 in sc:  # a zero ghost is 0 even beside a NaN or an infinity, as in the chain
            y = jnp.where(jnp.asarray((s == 0.0).reshape(bshape)), jnp.zeros((), x.dtype), y)
    return y


def _pad_ghosts_abstract(x, *, periodic, scale):
    d = len(periodic)
    return jax.core.ShapedArray(x.shape[: x.ndim - d] + tuple(n + 2 for n in x.shape[x.ndim - d :]), x.dtype)


def _pad_ghosts_transpose(ct, x, *, periodic, scale):
    # JAX's own transpose of the concatenations: a fold of the ghosts onto the edges written with
    # one-hot masks made the 2D gradient slower (measured at 128^2)
    aval = jax.ShapeDtypeStruct(x.aval.shape, x.aval.dtype)
    return list(jax.linear_transpose(lambda v: _pad_ghosts_chain(v, periodic, scale), aval)(ct))


_pad_ghosts_p = _linear_primitive(
    "jaxerode_pad_ghosts", _pad_ghosts_impl, _pad_ghosts_abstract, _pad_ghosts_transpose
)


def faces_to_cells(ua: jnp.ndarray, axis: int, periodic: bool) -> jnp.ndarray:
    """Average a face field onto cell centres along its own axis."""
    if periodic:
        return 0.5 * (ua + jnp.roll(ua, -1, axis=axis))
    n = ua.shape[axis]
    shape = tuple(n - 1 if a == axis else m for a, m in enumerate(ua.shape))
    starts = [tuple(int(a == axis) for a in range(ua.ndim)), (0,) * ua.ndim]
    return weighted_slices(ua, starts, (0.5, 0.5), shape)


def cells_to_faces(xp: jnp.ndarray, axis: int, periodic: bool) -> jnp.ndarray:
    """Average a padded cell field onto the faces normal to ``axis`` (the MAC face layout)."""
    x = interior(xp, skip=axis)
    n = x.shape[axis]
    avg = 0.5 * (take(x, axis, 1, n) + take(x, axis, 0, n - 1))
    if periodic:
        avg = take(avg, axis, 0, n - 2)
    return avg


# ---------------------------------------------------------------------------------------------
# Sampling.


def _index_coordinates(grid: Grid, points: jnp.ndarray, offsets, padded_shape):
    """Continuous indices of world ``points`` into a padded array with layout ``offsets``."""
    coords = []
    for a in range(grid.ndim):
        s = (points[..., a] - grid.origin[a]) / grid.spacing[a] - offsets[a] + 1.0
        n_pad = padded_shape[a]
        if grid.periodic[a]:
            n = n_pad - 2
            s = jnp.mod(s - 1.0, n) + 1.0
        else:
            s = jnp.clip(s, 0.0, n_pad - 1.0)
        coords.append(s)
    return coords


def sample(
    grid: Grid,
    xp: jnp.ndarray,
    offsets: tuple[float, ...],
    points: jnp.ndarray,
    order: int = 1,
    with_bounds: bool = False,
):
    """Interpolate a padded field at world ``points`` (shape ``(..., ndim)``, length units).

    ``order=1`` is multilinear (second-order accurate); ``order=3`` is Catmull-Rom cubic
    (fourth-order in smooth regions), clamped to the range of the two nearest samples per axis so
    that it adds no new extrema. Along closed axes points are clamped to the padded array, so the
    ghost layer supplies the boundary condition within half a cell outside the domain.

    With ``with_bounds=True`` also returns the minimum and maximum of the 2^d nearest samples
    (used to clamp MacCormack/BFECC advection).
    """
    coords = _index_coordinates(grid, points, offsets, xp.shape)
    base, frac = [], []
    for a, s in enumerate(coords):
        i0 = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, xp.shape[a] - 2)
        base.append(i0)
        frac.append(s - i0.astype(s.dtype))

    corners = []
    for bits in itertools.product((0, 1), repeat=grid.ndim):
        idx = tuple(b + bit for b, bit in zip(base, bits))
        corners.append((bits, xp[idx]))

    if order == 1:
        out = 0
        for bits, v in corners:
            w = 1
            for a, bit in enumerate(bits):
                w = w * (frac[a] if bit else 1 - frac[a])
            out = out + w * v
    elif order == 3:
        out = _catmull_rom(xp, base, frac)
    else:
        raise ValueError(f"sample: order must be 1 or 3, got {order!r}")

    if order == 3 or with_bounds:
        vals = jnp.stack([v for _, v in corners])
        lo, hi = vals.min(axis=0), vals.max(axis=0)
        if order == 3:
            out = jnp.clip(out, lo, hi)
        if with_bounds:
            return out, lo, hi
    return out


def _catmull_rom(xp, base, frac):
    ndim = len(base)
    weights = []
    for t in frac:
        t2, t3 = t * t, t * t * t
        weights.append(
            (
                -0.5 * t3 + t2 - 0.5 * t,
                1.5 * t3 - 2.5 * t2 + 1.0,
                -1.5 * t3 + 2.0 * t2 + 0.5 * t,
                0.5 * t3 - 0.5 * t2,
            )
        )
    out = 0
    for offs in itertools.product(range(4), repeat=ndim):
        idx = tuple(jnp.clip(b + o - 1, 0, xp.shape[a] - 1) for a, (b, o) in enumerate(zip(base, offs)))
        w = 1
        for a, o in enumerate(offs):
            w = w * weights[a][o]
        out = out + w * xp[idx]
    return out


# ---------------------------------------------------------------------------------------------
# Interpolation at points displaced by at most one cell from a layout's own sample points.


def neighbours(xp: jnp.ndarray, ndim: int | None = None):
    """All 3^d shifted copies of the interior of a padded array, keyed by offset in {-1, 0, 1}^d,
    over its last ``ndim`` axes (all of them by default; leading axes are batch axes)."""
    d = xp.ndim if ndim is None else ndim
    lead = xp.ndim - d
    out = {}
    for offs in itertools.product((-1, 0, 1), repeat=d):
        idx = tuple(slice(1 + o, xp.shape[lead + a] - 1 + o) for a, o in enumerate(offs))
        out[offs] = xp[(Ellipsis, *idx)]
    return out


def sample_displaced(xp: jnp.ndarray, disp, with_bounds: bool = False):
    """Multilinear interpolation of a padded field at its own sample points displaced by ``disp``.

    ``disp`` holds one array per axis, the displacement in cells, clipped to [-1, 1] (the CFL bound
    keeps a time step's displacement within one cell). Equal to :func:`sample` with ``order=1`` at
    those points, but built from shifted slices with hat weights instead of gathers, which is several
    times faster on CPU. With ``with_bounds=True`` also returns the minimum and maximum of the 2^d
    samples of the cell that contains each displaced point.
    """
    # Materialise the inputs: otherwise XLA fuses whatever computed them (a padded, averaged trace
    # velocity) into each of the 3^d shifted reads and recomputes it 3^d times (measured: 2.5x to
    # 5x slower at 64^3).
    xp, disp = jax.lax.optimization_barrier((xp, list(disp)))
    sampler = _sample_keeping_slopes if len(disp) < 3 else _sample_recomputed  # 1D and 2D keep them
    return sampler(xp, disp, with_bounds)


def _sample(xp, disp, with_bounds):
    disp = [jnp.clip(s, -1.0, 1.0) for s in disp]
    out = _hat_interpolate(xp, disp)
    if not with_bounds:
        return out
    # The containing cell spans offsets {0, sign(s)} per axis (sign(0) = +1, as floor() does).
    ahead = tuple(s >= 0 for s in disp)
    lo, hi = _cell_bounds(xp, ahead)
    return out, lo, hi


def _bounds_chain(nb, ahead, index=False):
    """The minimum and maximum over the neighbours ``nb`` (keyed by offset) inside the cell that
    ``ahead`` (per axis: displacement >= 0) selects; with ``index=True`` also the position in
    ``nb`` of the neighbour that attains each: at a tie the centre (the cell's own value), else the
    first in ``nb``'s order; a NaN neighbour wins, as it makes the bound NaN."""
    keys = list(nb)
    centre = (0,) * len(ahead)
    lo = hi = nb[centre]
    if index:
        start = jnp.full(jnp.broadcast_shapes(lo.shape, ahead[0].shape), keys.index(centre), jnp.int32)
        ilo = ihi = start
    for k, (offs, v) in enumerate(nb.items()):
        inside = True
        for a, o in enumerate(offs):
            if o == 1:
                inside = inside & ahead[a]
            elif o == -1:
                inside = inside & ~ahead[a]
        if inside is True:
            continue
        if index:
            ilo = jnp.where(inside & ((v < lo) | jnp.isnan(v)), k, ilo)
            ihi = jnp.where(inside & ((v > hi) | jnp.isnan(v)), k, ihi)
        lo = jnp.where(inside, jnp.minimum(lo, v), lo)
        hi = jnp.where(inside, jnp.maximum(hi, v), hi)
    return (lo, hi, ilo, ihi) if index else (lo, hi)


@jax.custom_jvp
def _cell_bounds(xp, ahead):
    return _bounds_chain(neighbours(xp, len(ahead)), ahead)


@_cell_bounds.defjvp
def _cell_bounds_jvp(primals, tangents):
    # The tangent of each bound is the tangent of the neighbour that attains it (the first one at a
    # tie, where autodiff of the chain would split it). Autodiff of the chain transposed it into one
    # pad per neighbour, and XLA recomputed the chain inside each: in 3D those kernels took 45% of
    # the gradient's kernel time (the 3D flume at 32^3, MacCormack, a trace). The pick is a primitive
    # with a transpose in gather form (``_pick_spread``).
    xp, ahead = primals
    lo, hi, ilo, ihi = _bounds_chain(neighbours(xp, len(ahead)), ahead, index=True)
    dxp = tangents[0]
    d = len(ahead)
    return (lo, hi), (_pick_p.bind(dxp, ilo, ndim=d), _pick_p.bind(dxp, ihi, ndim=d))


def _pick(dxp, idx, *, ndim):
    """``dxp[. + o_k]`` with ``k = idx`` per point, ``o_k`` the ``k``-th offset of ``neighbours``:
    linear in the padded ``dxp``; leading axes broadcast."""
    out = 0
    for k, v in enumerate(neighbours(dxp, ndim).values()):
        out = jnp.where(idx == k, v, out)
    return out


def _pick_spread(ct, idx, ndim):
    """The transpose of :func:`_pick` in ``dxp``: ``dxp_bar[j] = sum_k [idx[j-1-o_k] = k]
    ct[j-1-o_k]``, a gather over buffered copies of ``ct`` and ``idx`` padded by two (``idx`` by -1,
    which picks nothing)."""
    d = ndim
    ct_p = jnp.pad(ct, [(0, 0)] * (ct.ndim - d) + [(2, 2)] * d)
    idx_p = jnp.pad(idx, [(0, 0)] * (idx.ndim - d) + [(2, 2)] * d, constant_values=-1)
    ct_p, idx_p = materialise((ct_p, idx_p))
    n = ct.shape[ct.ndim - d :]
    total = 0
    for k, _, sl in _back_slices(n):
        total = total + jnp.where(idx_p[sl] == k, ct_p[sl], jnp.zeros((), ct.dtype))
    return total


def _pick_abstract(dxp, idx, *, ndim):
    lead = jnp.broadcast_shapes(dxp.shape[: dxp.ndim - ndim], idx.shape[: idx.ndim - ndim])
    return jax.core.ShapedArray(lead + tuple(m - 2 for m in dxp.shape[dxp.ndim - ndim :]), dxp.dtype)


def _pick_transpose(ct, dxp, idx, *, ndim):
    if not ad.is_undefined_primal(dxp) or ad.is_undefined_primal(idx):
        raise NotImplementedError("the neighbour pick is linear in its first operand only")
    if type(ct) is ad.Zero:
        return (ad.Zero(dxp.aval), None)
    return (_unbroadcast(_pick_spread(ct, idx, ndim), dxp.aval.shape), None)


def _pick_jvp(primals, tangents, *, ndim):
    dxp, idx = primals
    return _pick_p.bind(dxp, idx, ndim=ndim), _pick_p.bind(ad.instantiate_zeros(tangents[0]), idx, ndim=ndim)


def _batch_in_front(args, dims, ndim):
    """Every operand with the batch axis in front (size 1 where it has none) and as many leading
    axes as the others (unit axes after the batch axis): the primitives broadcast leading axes
    aligned from the right, so operands with fewer of them would otherwise misalign the batch."""
    moved = [jnp.expand_dims(x, 0) if b is None else jnp.moveaxis(x, b, 0) for x, b in zip(args, dims)]
    lead = max(x.ndim - ndim for x in moved)
    return [x.reshape(x.shape[:1] + (1,) * (lead - x.ndim + ndim) + x.shape[1:]) for x in moved]


def _pick_batch(args, dims, *, ndim):
    return _pick_p.bind(*_batch_in_front(args, dims, ndim), ndim=ndim), 0


_pick_p = _primitive(
    "jaxerode_neighbour_pick", _pick, _pick_abstract, _pick_transpose, _pick_jvp, _pick_batch
)


# Reverse mode keeps only ``xp`` and ``disp`` and recomputes the 3^d hat weights and the bounds:
# kept, they were most of a step's intermediates (1100 floats per cell at 32^3). In 2D it also keeps
# the d slopes of the tangent rule (``_hat_interpolate_jvp``): recomputed, they were the costliest
# kernels left in the gradient at 128^2 (2D gradient through 10 steps 7% faster, 4% more
# intermediates a step; scratch runs); in 3D their contractions share the value's, and keeping them
# was not faster (264 against 251 ms, one scratch gradient through 10 steps at 32^3).
_sample_recomputed = jax.checkpoint(_sample, static_argnums=(2,))
_sample_keeping_slopes = jax.checkpoint(
    _sample, static_argnums=(2,), policy=jax.checkpoint_policies.save_only_these_names("jaxerode_hat_slope")
)


def _hats(s):
    """The hat weights of the offsets -1, 0, 1 for displacements ``s`` in [-1, 1] (cells)."""
    return jnp.maximum(-s, 0.0), 1.0 - jnp.abs(s), jnp.maximum(s, 0.0)


def _slopes(s):
    """The derivatives of :func:`_hats` in ``s``."""
    one, zero = jnp.ones_like(s), jnp.zeros_like(s)
    return jnp.where(s < 0, -one, zero), -jnp.sign(s), jnp.where(s > 0, one, zero)


def _contract(table, weights):
    """Sum a table keyed by offset tuples over its last offset, weighted by ``weights[o + 1]``."""
    out = {}
    for offs, v in table.items():
        term = weights[offs[-1] + 1] * v
        out[offs[:-1]] = term if offs[:-1] not in out else out[offs[:-1]] + term
    return out


def _hat_sums(nb, disp, slopes=False):
    """``sum_o w_o(disp) nb[o]`` with the tensor-product hat weights ``w_o``, and with
    ``slopes=True`` also its derivative in each ``disp[a]``. One axis is contracted at a time (the
    last first), 3^d + ... + 3 multiply-adds per sum instead of forming all 3^d weight products;
    a slope's sum shares the contractions of the axes after its own. In 2D the products of the
    weights are summed directly: there XLA runs that faster (measured in isolation at 128^2: 0.08
    against 0.12 ms, where at 64^3 the contractions take 0.42 to 0.50 against 0.71 ms, and 1.2
    against 1.7 to 2.3 ms with the tangent)."""
    d = len(disp)
    if d < 3:
        hats = [_hats(s) for s in disp]

        def weighted(per_axis):
            return sum(
                math.prod(per_axis[a][o + 1] for a, o in enumerate(offs)) * v for offs, v in nb.items()
            )

        value = weighted(hats)
        if not slopes:
            return value
        return value, [weighted([*hats[:a], _slopes(disp[a]), *hats[a + 1 :]]) for a in range(d)]
    level = {None: nb}  # which derivative -> table of partial sums keyed by the leading offsets
    for a in reversed(range(d)):
        hats = _hats(disp[a])
        new = {which: _contract(table, hats) for which, table in level.items()}
        if slopes:
            new[a] = _contract(level[None], _slopes(disp[a]))
        level = new
    value = level.pop(None)[()]
    if not slopes:
        return value
    return value, [level[a][()] for a in range(d)]


@jax.custom_jvp
def _hat_interpolate(xp, disp):
    return _hat_sums(neighbours(xp), disp)


@_hat_interpolate.defjvp
def _hat_interpolate_jvp(primals, tangents):
    # Written out rather than traced: the same derivative, but as one weighted sum over the shifted
    # tangent slices plus one slope per axis, which XLA compiles into far fewer kernels than the
    # derivative of the weight products (measured: the gradient through 10 steps at 128^2 fell
    # from 6.3 to 3.5-3.7 times the forward run). The weighted sum is a primitive of its own so
    # that reverse mode gets a transpose in the same gather form (see ``_hat_spread``).
    xp, disp = primals
    dxp, ddisp = tangents
    value, slopes = _hat_sums(neighbours(xp), disp, slopes=True)
    # The cotangents of the padded input and of the displacements are buffered: fused into the
    # transposes upstream (pads) they were the costliest kernels of the gradient (measured at 128^2,
    # benchmarks/README.md).
    d_out = _hat_weighted_p.bind(cotangent_buffer(dxp), *disp)
    for slope, ds in zip(slopes, ddisp):
        d_out = d_out + checkpoint_name(slope, "jaxerode_hat_slope") * cotangent_buffer(ds)
    return value, d_out


def _hat_weighted(dxp, *disp):
    """``sum_o w_o(disp) dxp[. + o]``: linear in the padded ``dxp``; leading axes broadcast."""
    return _hat_sums(neighbours(dxp, len(disp)), disp)


def _back_slices(n):
    """``(k, offsets, index)`` per neighbour offset in ``neighbours``' order: ``index`` reads, from
    an array padded by two on its last ``len(n)`` axes (inner sizes ``n``), the values at ``j - 1 -
    offsets`` for every ``j`` of the padded input (``n + 2``): what a gather-form transpose sums."""
    for k, offs in enumerate(itertools.product((-1, 0, 1), repeat=len(n))):
        yield k, offs, (Ellipsis,) + tuple(slice(1 - o, 1 - o + n[a] + 2) for a, o in enumerate(offs))


def _hat_spread(ct, disp):
    """The transpose of :func:`_hat_weighted` in ``dxp``: ``dxp_bar[j] = sum_o w_o(disp[j-1-o])
    ct[j-1-o]``, written as a gather over copies of ``ct`` and ``disp`` padded by two zeros (zero
    ``ct`` outside adds nothing). JAX's own transpose scatters each shifted slice into a padded
    array of its own; XLA materialised every one (measured at 128^2: 42% of the gradient's time)."""
    d = len(disp)
    widths = [(0, 0)] * (ct.ndim - d) + [(2, 2)] * d
    ct_p = jnp.pad(ct, widths)
    disp_p = [jnp.pad(s, widths[-s.ndim :]) for s in disp]
    n = ct.shape[ct.ndim - d :]
    total = 0
    for _, offs, idx in _back_slices(n):
        weight = math.prod(_hats(s[idx])[o + 1] for s, o in zip(disp_p, offs))
        total = total + weight * ct_p[idx]
    return total


def _unbroadcast(x, shape):
    """Sum ``x`` over the leading axes that broadcasting added to an operand of ``shape``."""
    x = jnp.sum(x, axis=tuple(range(x.ndim - len(shape))))
    keep = tuple(a for a, (m, k) in enumerate(zip(x.shape, shape)) if m != k)
    return jnp.sum(x, axis=keep, keepdims=True) if keep else x


def _hat_weighted_abstract(dxp, *disp):
    d = len(disp)
    lead = jnp.broadcast_shapes(dxp.shape[: dxp.ndim - d], *(s.shape[: s.ndim - d] for s in disp))
    inner = tuple(m - 2 for m in dxp.shape[dxp.ndim - d :])
    return jax.core.ShapedArray(lead + inner, dxp.dtype)


def _hat_weighted_transpose(ct, dxp, *disp):
    if not ad.is_undefined_primal(dxp) or any(ad.is_undefined_primal(s) for s in disp):
        raise NotImplementedError("the hat-weighted sum is linear in its first operand only")
    if type(ct) is ad.Zero:
        return (ad.Zero(dxp.aval), *(None for _ in disp))
    return (_unbroadcast(_hat_spread(ct, disp), dxp.aval.shape), *(None for _ in disp))


def _hat_weighted_jvp(primals, tangents):
    # Only reached by higher derivatives (the first derivative is the primitive itself); the
    # traced derivative of the jnp form is correct there, if slower.
    tangents = [ad.instantiate_zeros(t) for t in tangents]
    return jax.jvp(_hat_weighted, tuple(primals), tuple(tangents))


def _hat_weighted_batch(args, dims):
    # no operand is copied along the batch: the primitive broadcasts leading axes
    return _hat_weighted_p.bind(*_batch_in_front(args, dims, len(args) - 1)), 0


_hat_weighted_p = _primitive(
    "jaxerode_hat_weighted",
    _hat_weighted,
    _hat_weighted_abstract,
    _hat_weighted_transpose,
    _hat_weighted_jvp,
    _hat_weighted_batch,
)
