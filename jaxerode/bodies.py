"""Solid bodies: a level set and a density field per body on a grid of its own (paper 4.1, 4.2).

Each body keeps, in its own local coordinates,

* ``phi``: a signed distance (negative inside, positive outside; local length units; world
  distance is ``frame.scale * phi``);
* ``density``: mass per world volume (mass/length^3) at the same cells, for inhomogeneous
  material;
* a grid: ``spacing`` and ``origin`` (local length), with cell ``i`` centred at
  ``origin + (i + 1/2) spacing``, independent of the fluid grid and often finer (paper Figure 3);
* a :class:`~jaxerode.Frame` that places the grid in the world, and a rigid velocity
  (``velocity`` of the frame origin and ``angular_velocity`` about it, equation 6).

All bodies of a simulation live in one :class:`Bodies` as stacked arrays with a ``capacity`` and
an ``active`` mask, so that adding or splitting a body recompiles nothing until the capacity grows.
Every body has the stack's array shape; a smaller body is padded (see :func:`add_body`).

Mass properties, equations (3)-(5), come in two variants: the paper's count of cells with
``phi < 0`` (``method="count"``), and a smoothed Heaviside that weights the cells cut by the
surface by their fraction inside (``method="smooth"``), which is differentiable and removes most of
the paper's surface error.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import levelset
from ._frame import Frame, rotation_matrix
from ._settings import check, setting

# phi of an empty slot and of points far outside every body (world length units, large but finite
# so that min-reductions and their derivatives stay finite).
FAR = 1e6


class Bodies(eqx.Module):
    """A stack of ``capacity`` solid bodies, each with grid shape ``shape`` (paper 4.1).

    Attributes:
        phi: ``(capacity, *shape)`` signed distance in local length units.
        density: ``(capacity, *shape)`` density (mass / world length^3).
        spacing: ``(capacity, d)`` cell size per axis (local length).
        origin: ``(capacity, d)`` local position of the lower corner of cell 0 (local length).
        frame: stacked frames, local -> world.
        velocity: ``(capacity, d)`` velocity of the frame origin (world length / time).
        angular_velocity: ``(capacity, 1)`` in 2D or ``(capacity, 3)`` in 3D (radians / time).
        active: ``(capacity,)`` which slots hold a body.
        kind: ``(capacity,)`` 0 kinematic (moves with its given velocity), 1 static (never moves),
            2 dynamic (moved by forces and contacts; :mod:`jaxerode.rigid`).
    """

    phi: Float[Array, "b ..."]
    density: Float[Array, "b ..."]
    spacing: Float[Array, "b d"]
    origin: Float[Array, "b d"]
    frame: Frame
    velocity: Float[Array, "b d"]
    angular_velocity: Float[Array, "b w"]
    active: Bool[Array, " b"]
    kind: Int[Array, " b"]

    @property
    def capacity(self) -> int:
        return self.phi.shape[0]

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.phi.shape[1:])

    @property
    def ndim(self) -> int:
        return self.phi.ndim - 1

    def local_points(self):
        """Local coordinates of every body's cell centres, ``(capacity, *shape, d)`` (local length)."""
        idx = jnp.stack(
            jnp.meshgrid(*[jnp.arange(n, dtype=self.phi.dtype) for n in self.shape], indexing="ij"), -1
        )
        pad = (1,) * self.ndim
        o = self.origin.reshape((self.capacity,) + pad + (self.ndim,))
        h = self.spacing.reshape((self.capacity,) + pad + (self.ndim,))
        return o + (idx + 0.5) * h

    def world_points(self):
        """World coordinates of every body's cell centres, ``(capacity, *shape, d)`` (length)."""
        return self.frame.to_world(self.local_points())


def empty(capacity: int, shape, dtype=None) -> Bodies:
    """A stack with room for ``capacity`` bodies of grid ``shape``, all slots inactive."""
    shape = tuple(int(n) for n in shape)
    d = len(shape)
    if d not in (2, 3) or any(n < 4 for n in shape):
        raise ValueError(f"body grid shape must be 2 or 3 entries of at least 4, got {shape!r}")
    if capacity < 1:
        raise ValueError(f"body capacity must be at least 1, got {capacity!r}")
    dtype = jnp.result_type(float) if dtype is None else dtype
    ident = Frame.identity(d, dtype)
    frames = jax.tree.map(lambda a: jnp.broadcast_to(a, (capacity,) + a.shape), ident)
    return Bodies(
        phi=jnp.full((capacity,) + shape, FAR, dtype),
        density=jnp.zeros((capacity,) + shape, dtype),
        spacing=jnp.ones((capacity, d), dtype),
        origin=jnp.zeros((capacity, d), dtype),
        frame=frames,
        velocity=jnp.zeros((capacity, d), dtype),
        angular_velocity=jnp.zeros((capacity, 1 if d == 2 else 3), dtype),
        active=jnp.zeros((capacity,), bool),
        kind=jnp.zeros((capacity,), jnp.int32),
    )


def _pad_to(array, shape, spacing, name):
    """Pad a body field to the stack's shape past its upper ends (a distance grows by h per cell)."""
    array = np.asarray(array)
    if array.shape == tuple(shape):
        return array
    if array.ndim != len(shape) or any(a > s for a, s in zip(array.shape, shape)):
        raise ValueError(
            f"body {name} has shape {array.shape}, which does not fit the stack's {tuple(shape)}"
        )
    out = array
    for a, (n, m) in enumerate(zip(array.shape, shape)):
        if m == n:
            continue
        width = [(0, 0)] * array.ndim
        width[a] = (0, m - n)
        out = np.pad(out, width, mode="edge")
        if name == "phi":
            ramp = np.zeros(m)
            ramp[n:] = (np.arange(1, m - n + 1)) * spacing[a]
            out = out + ramp.reshape([-1 if b == a else 1 for b in range(array.ndim)])
    return out


def add_body(
    bodies: Bodies,
    phi,
    spacing,
    origin=None,
    frame: Frame | None = None,
    density=1.0,
    velocity=None,
    angular_velocity=None,
    kind="kinematic",
) -> tuple[Bodies, int]:
    """Put a body in the first free slot (host side); grows the capacity (doubling) when full.

    Args:
        phi: signed distance on the body grid (local length), shape at most the stack's shape
            (a smaller grid is padded past its upper ends, the distance growing by a cell per cell).
        spacing: cell size, one number or one per axis (local length).
        origin: local position of the lower corner of cell 0 (local length); default zeros.
        frame: local -> world frame; default identity.
        density: a number or an array like ``phi`` (mass / length^3).
        velocity: rigid velocity of the frame origin (length/time).
        angular_velocity: rigid angular velocity of the frame (rad/time).
        kind: ``"kinematic"`` (moves with its given velocity), ``"static"`` or ``"dynamic"``
            (:mod:`jaxerode.rigid`).

    Returns ``(bodies, index)``. Growing the capacity changes array shapes (one recompilation).
    """
    d = bodies.ndim
    dtype = bodies.phi.dtype
    h = np.broadcast_to(np.asarray(spacing, float), (d,))
    if np.any(~np.isfinite(h)) or np.any(h <= 0):
        raise ValueError(f"body spacing must be positive, got {spacing!r}")
    phi = np.asarray(phi, float)
    if phi.ndim != d:
        raise ValueError(f"body phi must be {d}-dimensional like the stack, got shape {phi.shape}")
    if not np.all(np.isfinite(phi)):
        raise ValueError("body phi holds NaN or infinite values")
    rho = np.broadcast_to(np.asarray(density, float), phi.shape)
    if np.any(~np.isfinite(rho)) or np.any(rho < 0):
        raise ValueError("body density must be finite and non-negative")
    phi = _pad_to(phi, bodies.shape, h, "phi")
    rho = _pad_to(rho, bodies.shape, h, "density")
    free = np.flatnonzero(~np.asarray(bodies.active))
    if free.size == 0:
        bigger = empty(2 * bodies.capacity, bodies.shape, dtype)
        bodies = jax.tree.map(lambda big, old: big.at[: old.shape[0]].set(old), bigger, bodies)
        free = np.flatnonzero(~np.asarray(bodies.active))
    i = int(free[0])
    frame = Frame.identity(d, dtype) if frame is None else frame
    o = np.zeros(d) if origin is None else np.asarray(origin, float)
    v = np.zeros(d) if velocity is None else np.asarray(velocity, float)
    w = np.zeros(1 if d == 2 else 3) if angular_velocity is None else np.atleast_1d(angular_velocity)
    for name, arr, n in (("origin", o, d), ("velocity", v, d), ("angular_velocity", w, 1 if d == 2 else 3)):
        if arr.shape != (n,):
            raise ValueError(f"body {name} must have {n} entries, got {arr.tolist()!r}")

    def put(field, value):
        return field.at[i].set(jnp.asarray(value, field.dtype))

    bodies = Bodies(
        phi=put(bodies.phi, phi),
        density=put(bodies.density, rho),
        spacing=put(bodies.spacing, h),
        origin=put(bodies.origin, o),
        frame=jax.tree.map(lambda f, new: f.at[i].set(jnp.asarray(new, f.dtype)), bodies.frame, frame),
        velocity=put(bodies.velocity, v),
        angular_velocity=put(bodies.angular_velocity, w),
        active=bodies.active.at[i].set(True),
        kind=bodies.kind.at[i].set(_kind_code(kind)),
    )
    return bodies, i


KIND_NAMES = ("kinematic", "static", "dynamic")


def _kind_code(kind) -> int:
    if isinstance(kind, str):
        if kind not in KIND_NAMES:
            raise ValueError(f"body kind must be one of {list(KIND_NAMES)}, got {kind!r}")
        return KIND_NAMES.index(kind)
    if int(kind) not in (0, 1, 2):
        raise ValueError(f"body kind must be 0, 1 or 2, got {kind!r}")
    return int(kind)


def remove_body(bodies: Bodies, index: int) -> Bodies:
    """Free slot ``index`` (its arrays are reset to an empty body)."""
    blank = empty(1, bodies.shape, bodies.phi.dtype)
    return jax.tree.map(lambda f, b: f.at[index].set(b[0]), bodies, blank)


# ---------------------------------------------------------------------------------------------
# Sampling between the bodies' grids and the world (paper Figure 3).


def _interp(field, coords):
    """Multilinear interpolation of ``field`` at continuous cell indices ``coords`` (list per axis).

    Indices are clamped to the grid, so values beyond the edges are the edge's.
    """
    base, frac = [], []
    for a, s in enumerate(coords):
        n = field.shape[a]
        s = jnp.clip(s, 0.0, n - 1.0)
        i0 = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, n - 2)
        base.append(i0)
        frac.append(s - i0.astype(s.dtype))
    out = 0.0
    for bits in itertools.product((0, 1), repeat=len(coords)):
        w = 1.0
        for a, bit in enumerate(bits):
            w = w * (frac[a] if bit else 1.0 - frac[a])
        out = out + w * field[tuple(b + bit for b, bit in zip(base, bits))]
    return out


def _sample_one(field, spacing, origin, frame, points, is_distance: bool):
    local = frame.to_local(points)
    coords = [(local[..., a] - origin[a]) / spacing[a] - 0.5 for a in range(field.ndim)]
    value = _interp(field, coords)
    if is_distance:
        # Outside the grid, add the distance to the grid's box of cell centres: a lower bound of
        # the true distance that keeps the sign right and grows as it should far away.
        out = 0.0
        for a, s in enumerate(coords):
            over = jnp.maximum(jnp.maximum(-s, s - (field.shape[a] - 1)), 0.0) * spacing[a]
            out = out + over**2
        value = value + jnp.sqrt(out + 1e-30) - 1e-15
        value = frame.scale * value
    return value


def sample(bodies: Bodies, points, field: str = "phi"):
    """Each body's ``field`` at world ``points`` (``(..., d)``, length): ``(capacity, ...)``.

    ``"phi"`` is returned in world length units (scaled by the frame) and extended past each grid by
    the distance to it; ``"density"`` is clamped at the grid's edge. Inactive slots give ``FAR``
    (for ``phi``) or 0.
    """
    values = getattr(bodies, field)
    is_distance = field == "phi"
    out = jax.vmap(lambda f, h, o, fr: _sample_one(f, h, o, fr, points, is_distance))(
        values, bodies.spacing, bodies.origin, bodies.frame
    )
    mask = bodies.active.reshape((-1,) + (1,) * (out.ndim - 1))
    return jnp.where(mask, out, FAR if is_distance else 0.0)


def sample_own(bodies: Bodies, points, field: str = "phi"):
    """Each body's ``field`` at its own world ``points`` (``(capacity, ..., d)``, length):
    ``(capacity, ...)``, as ``sample`` but body ``i`` only at ``points[i]``."""
    is_distance = field == "phi"
    out = jax.vmap(lambda f, h, o, fr, p: _sample_one(f, h, o, fr, p, is_distance))(
        getattr(bodies, field), bodies.spacing, bodies.origin, bodies.frame, points
    )
    mask = bodies.active.reshape((-1,) + (1,) * (out.ndim - 1))
    return jnp.where(mask, out, FAR if is_distance else 0.0)


def union_distance(bodies: Bodies, points):
    """Signed distance of the union of the active bodies at world ``points`` (length) and the index
    of the nearest body at each point."""
    phis = sample(bodies, points, "phi")
    return jnp.min(phis, axis=0), jnp.argmin(phis, axis=0)


def rigid_velocity(bodies: Bodies, points):
    """Each body's rigid velocity ``v0 + omega x (x - x0)`` (equation 6) at world ``points``:
    ``(capacity, ..., d)`` (length/time), with ``x0`` the frame origin."""
    pad = (1,) * (points.ndim - 1)
    x0 = bodies.frame.translation.reshape((bodies.capacity,) + pad + (bodies.ndim,))
    v0 = bodies.velocity.reshape((bodies.capacity,) + pad + (bodies.ndim,))
    w = bodies.angular_velocity.reshape((bodies.capacity,) + pad + (-1,))
    r = points - x0
    if bodies.ndim == 2:
        spin = w * jnp.stack([-r[..., 1], r[..., 0]], -1)
    else:
        spin = jnp.cross(w, r)
    return v0 + spin


def sample_fluid(values, fluid_origin, fluid_spacing, bodies: Bodies, offsets=None):
    """A fluid field (cell values ``values`` on a grid with ``fluid_origin``, ``fluid_spacing``, world
    length) at every body's cell centres: ``(capacity, *shape)``. Multilinear, clamped at the edges.

    ``offsets`` gives the layout's sample position per axis in cells (0.5 for cell centres, the
    default; 0 along a MAC component's own axis).
    """
    x = bodies.world_points()
    d = bodies.ndim
    offsets = (0.5,) * d if offsets is None else offsets
    coords = [(x[..., a] - fluid_origin[a]) / fluid_spacing[a] - offsets[a] for a in range(d)]
    return _interp(values, coords)


def surface_points(bodies: Bodies, distance=0.0):
    """For every body cell: the nearest surface point pushed ``distance`` (world length) outside
    along the normal, ``x - phi n + distance n``, and the unit outward normal ``n`` in world axes
    (central differences of ``phi``). Both ``(capacity, *shape, d)``; where the laws of section 5
    sample the fluid and exchange mass."""
    d = bodies.ndim
    pad = (1,) * d
    g = jax.vmap(lambda p, h: jnp.stack([jnp.gradient(p, axis=a) / h[a] for a in range(d)], -1))(
        bodies.phi, bodies.spacing
    )
    n_local = g / jnp.sqrt(jnp.sum(g * g, -1, keepdims=True) + 1e-30)
    n = jnp.einsum("b...ij,b...j->b...i", bodies.frame.rotation.reshape((-1,) + pad + (d, d)), n_local)
    phi_w = bodies.phi * bodies.frame.scale.reshape((-1,) + pad)
    return bodies.world_points() + (distance - phi_w)[..., None] * n, n


def per_body(value, capacity: int, name: str, dtype=None):
    """A constant given as a number or one number per body slot, as a ``(capacity,)`` array."""
    v = jnp.asarray(value, jnp.result_type(float) if dtype is None else dtype)
    if v.ndim > 1 or (v.ndim == 1 and v.shape[0] != capacity):
        raise ValueError(f"{name} must be a number or {capacity} numbers, got shape {v.shape}")
    return jnp.broadcast_to(v, (capacity,))


# ---------------------------------------------------------------------------------------------
# Mass properties, equations (3)-(5).


def heaviside(phi, width):
    """Smoothed indicator of the inside, ``1`` for ``phi < -width``, ``0`` for ``phi > width``, with the
    sine-smoothed ramp between (Osher and Fedkiw eq. 1.22 mirrored); ``width`` in phi's units."""
    x = jnp.clip(phi / width, -1.0, 1.0)
    return 0.5 * (1.0 - x - jnp.sin(math.pi * x) / math.pi)


def inside_fraction(phi, spacing, width: float = 1.0):
    """Smoothed fraction of each cell inside the solid: the Richardson combination
    ``(4 H_w - H_2w) / 3`` of sine-smoothed Heavisides of half-widths ``w`` and ``2 w``, with ``w``
    ``width`` cells; the weight of ``method="smooth"`` mass properties and of mass exchange."""
    # Each smoothed Heaviside alone is biased by the surface's curvature, relative error about
    # (w / R)^2; the combination cancels that term, leaving a fourth-order remainder.
    w = width * jnp.min(spacing)
    return (4.0 * heaviside(phi, w) - heaviside(phi, 2.0 * w)) / 3.0


def _properties_one(phi, density, spacing, origin, frame, method, width):
    d = phi.ndim
    if method == "count":
        inside = (phi < 0).astype(phi.dtype)
    elif method == "smooth":
        inside = inside_fraction(phi, spacing, width)
    else:
        raise ValueError(f"mass-properties method must be 'count' or 'smooth', got {method!r}")
    s = frame.scale
    cell = jnp.prod(spacing) * s**d  # world volume of a cell
    volume = jnp.sum(inside) * cell
    m = density * inside * cell
    mass = jnp.sum(m)
    safe = jnp.where(mass > 0, mass, 1.0)
    # Moments from marginal sums (no (cells, d, d) temporaries): local cell-centre coordinates per
    # axis, first moments from 1D marginals, mixed second moments from 2D marginals.
    axes = [origin[a] + (jnp.arange(n, dtype=phi.dtype) + 0.5) * spacing[a] for a, n in enumerate(phi.shape)]

    def marginal(*keep):
        return jnp.sum(m, axis=tuple(b for b in range(d) if b not in keep))

    com_local = jnp.stack([jnp.sum(marginal(a) * axes[a]) for a in range(d)]) / safe
    rows = []
    for a in range(d):
        row = []
        for b in range(d):
            if a == b:
                raw = jnp.sum(marginal(a) * axes[a] ** 2)
            else:
                lo, hi = min(a, b), max(a, b)
                raw = jnp.einsum("ij,i,j->", marginal(lo, hi), axes[lo], axes[hi])
            row.append(raw - mass * com_local[a] * com_local[b])
        rows.append(jnp.stack(row))
    # about the centre of mass, in world lengths and local axes; a cell is a small box, not a
    # point, so it adds its own moment (h^2 / 12 per axis)
    second = jnp.stack(rows) * s**2 + mass * jnp.diag((spacing * s) ** 2 / 12.0)
    if d == 2:
        inertia = jnp.trace(second).reshape(1, 1)  # about the axis normal to the plane
    else:
        inertia = jnp.trace(second) * jnp.eye(3, dtype=phi.dtype) - second
        inertia = frame.rotation @ inertia @ frame.rotation.T
    centre = frame.to_world(com_local)
    return volume, mass, centre, inertia


class MassProperties(eqx.Module):
    """Equations (3)-(5) per body: world volume (length^d), mass, centre of mass (world length) and
    inertia tensor about the centre of mass in world axes (mass length^2; ``(1, 1)`` in 2D)."""

    volume: Float[Array, " b"]
    mass: Float[Array, " b"]
    centre: Float[Array, "b d"]
    inertia: Float[Array, "b w w"]


def mass_properties(bodies: Bodies, method: str = "smooth", width: float = 1.0) -> MassProperties:
    """Volume, mass, centre of mass and inertia of every body, equations (3)-(5).

    ``method="count"`` is the paper's sum over cells with ``phi < 0``; ``"smooth"`` weights each cell
    by a smoothed Heaviside of ``phi`` over ``width`` cells either side of the surface: a cell cut
    by the surface counts by about its fraction inside, the error is second order in the cell size,
    and the result is differentiable in ``phi`` and ``density``. Inactive slots give zeros.
    """
    v, m, c, i = jax.vmap(lambda p, r, h, o, f: _properties_one(p, r, h, o, f, method, width))(
        bodies.phi, bodies.density, bodies.spacing, bodies.origin, bodies.frame
    )
    act = bodies.active
    return MassProperties(
        volume=jnp.where(act, v, 0.0),
        mass=jnp.where(act, m, 0.0),
        centre=jnp.where(act[:, None], c, 0.0),
        inertia=jnp.where(act[:, None, None], i, 0.0),
    )


# ---------------------------------------------------------------------------------------------
# Inside the step: settings, rigid motion of the frames, surface motion, reinitialisation.


@dataclasses.dataclass(frozen=True)
class BodySettings:
    """Static settings of the bodies in a simulation (part of :class:`~jaxerode.Config`).

    Attributes:
        capacity: slots in the stack (bodies beyond it need a new compilation).
        shape: grid shape of every body (cells per axis).
        scheme: level-set derivatives, ``"weno5"`` or ``"eno2"``.
        cfl: level-set CFL number per substep (TVD-RK3), in (0, 1].
        max_substeps: most level-set substeps per fluid step; a step that needs more reports its
            CFL number in ``State.levelset_cfl`` (the outer loop stops with an error).
        move_surfaces: move the level sets by the normal speeds each step (off: bodies are rigid
            obstacles whose shape never changes, and no level-set work is done).
        reinit_every: reinitialise every this many steps (0: never).
        reinit_iterations: pseudo-time steps per reinitialisation.
        rigid_motion: move each frame with its body's velocity and angular velocity.
    """

    # The integer bounds are far above any real use and low enough that a slip (a few extra
    # zeros) is refused at once instead of a compile or a loop that never ends.
    capacity: int = setting(kind="int", low=1, high=65536)
    shape: tuple[int, ...] = ()
    scheme: str = setting("weno5", choices=levelset.SCHEMES)
    cfl: float = setting(0.5, low=0.0, high=1.0, low_open=True)
    max_substeps: int = setting(4, low=1, high=1000)
    move_surfaces: bool = setting(False)
    reinit_every: int = setting(10, low=0, high=10**6)
    reinit_iterations: int = setting(10, low=1, high=1000)  # about that many cells from the surface
    rigid_motion: bool = setting(True)

    def __post_init__(self):
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        if len(self.shape) not in (2, 3) or any(n < 4 for n in self.shape):
            raise ValueError(f"BodySettings.shape must be 2 or 3 entries >= 4, got {self.shape!r}")
        check(self)


def move_frames(bodies: Bodies, dt) -> Bodies:
    """Carry each active frame along its rigid velocity for ``dt`` (time): translation by ``v dt``,
    rotation by ``omega dt`` (exact for a constant angular velocity)."""
    d = bodies.ndim
    w = bodies.angular_velocity[:, 0] if d == 2 else bodies.angular_velocity
    turn = jax.vmap(lambda r: rotation_matrix(r * dt, d))(w)
    act = bodies.active
    rot = jnp.where(act[:, None, None], turn @ bodies.frame.rotation, bodies.frame.rotation)
    trans = jnp.where(act[:, None], bodies.frame.translation + dt * bodies.velocity, bodies.frame.translation)
    return eqx.tree_at(lambda b: (b.frame.rotation, b.frame.translation), bodies, (rot, trans))


def advance_surfaces(bodies: Bodies, speed, dt, settings: BodySettings, velocity=None):
    """Move every active body's level set by its normal speed (equation 2) over ``dt`` (time).

    ``speed`` is ``(capacity,)`` or ``(capacity, *shape)`` in world length/time (positive grows the
    body); ``velocity`` optionally ``(capacity, d, *shape)`` in local axes and world length/time.
    All bodies take the same number of TVD-RK3 substeps, the fewest that keep every body under
    ``settings.cfl`` (at most ``settings.max_substeps``). Returns ``(bodies, cfl_number)``.
    """
    d = bodies.ndim
    dtype = bodies.phi.dtype
    scale = bodies.frame.scale.reshape((-1,) + (1,) * d)
    speed = jnp.asarray(speed, dtype)
    if speed.ndim == 0:
        speed = jnp.broadcast_to(speed, (bodies.capacity,))
    if speed.ndim == 1:
        speed = speed.reshape((bodies.capacity,) + (1,) * d)
    live = bodies.active.reshape((-1,) + (1,) * d)
    speed = jnp.where(live, jnp.broadcast_to(speed, bodies.phi.shape), 0.0) / scale  # local units
    vel = None if velocity is None else velocity / scale[:, None]
    if vel is None:
        rates = jax.vmap(lambda s, h: levelset.cfl_rate(h, s, None, dtype))(speed, bodies.spacing)
    else:
        rates = jax.vmap(lambda s, v, h: levelset.cfl_rate(h, s, v, dtype))(speed, vel, bodies.spacing)
    rate = jnp.max(rates)
    n = levelset.substep_count(rate, dt, settings.cfl, settings.max_substeps)
    sub = dt / n.astype(bodies.phi.dtype)

    def one(p, s, v, h):
        return levelset.rk3(lambda q: levelset.motion_rate(q, h, s, v, settings.scheme), p, sub)

    def body(phi, i):
        def go(p):
            if vel is None:
                return jax.vmap(lambda a, s, h: one(a, s, None, h))(p, speed, bodies.spacing)
            return jax.vmap(one)(p, speed, vel, bodies.spacing)

        return jax.lax.cond(i < n, go, lambda p: p, phi), None

    phi, _ = jax.lax.scan(body, bodies.phi, jnp.arange(settings.max_substeps, dtype=jnp.int32))
    phi = jnp.where(bodies.active.reshape((-1,) + (1,) * d), phi, bodies.phi)
    return eqx.tree_at(lambda b: b.phi, bodies, phi), sub * rate


def reinitialise(bodies: Bodies, iterations: int, scheme: str = "weno5", only=None) -> Bodies:
    """Reinitialise every active body's level set (see :func:`jaxerode.levelset.reinitialise`),
    or with ``only`` (``(capacity,)`` bools) those it marks."""
    phi = jax.vmap(lambda p, h: levelset.reinitialise(p, h, iterations, scheme))(bodies.phi, bodies.spacing)
    keep = bodies.active if only is None else bodies.active & only
    phi = jnp.where(keep.reshape((-1,) + (1,) * bodies.ndim), phi, bodies.phi)
    return eqx.tree_at(lambda b: b.phi, bodies, phi)
