"""Signed-distance primitives and constructive solid geometry (paper 4.1: each solid is a level set).

Every primitive returns phi at points ``x`` of shape ``(..., d)``: negative inside, positive
outside, in the length units of ``x``. The exact ones (``sphere``, ``box``, ``capsule``, ``cylinder``,
``torus``, ``plane``) satisfy ``|grad phi| = 1`` away from their medial axes. All are jnp, jit-able
and differentiable; norms use a guarded square root, so the derivative is finite (zero) at the one
point where a distance to a point or an axis is zero.

The CSG operators act on phi arrays of one shape (a body's grid, or the same points). Of exact
distances, ``union`` is exact outside the solid and ``intersection`` inside it; elsewhere, and for
``difference`` and ``smooth_union``, |phi| is a lower bound on the distance with the right sign,
which is all a level set needs before it is reinitialised.

The obstacles of the fluid (:class:`Obstacle`) use the same primitives.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax.numpy as jnp
import numpy as np

from ._frame import rotation_matrix

SHAPES = ("sphere", "box", "cylinder")


def _norm(v):
    """Euclidean norm over the last axis, with a zero (not NaN) derivative at the zero vector."""
    s = jnp.sum(v * v, axis=-1)
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def _vec(v, x):
    return jnp.asarray(v, x.dtype)


def sphere(x, centre, radius):
    """Signed distance to a sphere (a disc in 2D) of ``radius`` about ``centre`` (length units)."""
    return _norm(x - _vec(centre, x)) - radius


def box(x, centre, half_size):
    """Signed distance to an axis-aligned box (a rectangle in 2D) with half extents ``half_size``.

    Exact inside and out (length units).
    """
    d = jnp.abs(x - _vec(centre, x)) - _vec(half_size, x)
    outside = _norm(jnp.maximum(d, 0.0))
    inside = jnp.minimum(jnp.max(d, axis=-1), 0.0)
    return outside + inside


def cylinder(x, centre, radius, half_height):
    """Signed distance to a capped cylinder along the local z axis (3D only; length units)."""
    if x.shape[-1] != 3:
        raise ValueError(f"cylinder is 3D only: points must have 3 coordinates, got shape {x.shape}")
    p = x - _vec(centre, x)
    d = jnp.stack([_norm(p[..., :2]) - radius, jnp.abs(p[..., 2]) - half_height], -1)
    return _norm(jnp.maximum(d, 0.0)) + jnp.minimum(jnp.max(d, axis=-1), 0.0)


def capsule(x, a, b, radius):
    """Signed distance to a capsule: the points within ``radius`` of the segment from ``a`` to ``b``.

    A stadium in 2D. ``a`` and ``b`` are the segment's endpoints, ``radius`` its thickness (length
    units); ``a == b`` gives a sphere.
    """
    a, b = _vec(a, x), _vec(b, x)
    ab = b - a
    ap = x - a
    den = jnp.sum(ab * ab)
    # a degenerate segment (a == b) is its endpoint: t = 0, not 0/0
    t = jnp.clip(jnp.sum(ap * ab, axis=-1) / jnp.where(den > 0, den, 1.0), 0.0, 1.0)
    return _norm(ap - t[..., None] * ab) - radius


def torus(x, centre, major_radius, minor_radius):
    """Signed distance to a torus about the local z axis, its core circle in the local xy plane.

    ``major_radius`` is the radius of the core circle, ``minor_radius`` that of the tube (length
    units). 3D only.
    """
    if x.shape[-1] != 3:
        raise ValueError(f"torus is 3D only: points must have 3 coordinates, got shape {x.shape}")
    p = x - _vec(centre, x)
    q = jnp.stack([_norm(p[..., :2]) - major_radius, p[..., 2]], -1)
    return _norm(q) - minor_radius


def plane(x, point, normal):
    """Signed distance to the half-space below a plane: ``phi = (x - point) . n``, ``n = normal / |normal|``.

    ``point`` lies on the plane, ``normal`` points out of the solid (up, for ground); any nonzero
    length. A line in 2D. Length units.
    """
    n = _vec(normal, x)
    n = n / jnp.sqrt(jnp.sum(n * n))
    return jnp.sum((x - _vec(point, x)) * n, axis=-1)


def ground(x, height, up_axis: int = 1):
    """Signed distance to the ground: the half-space ``x[up_axis] < height`` (length units).

    ``up_axis`` defaults to y, the axis gravity acts along in the scenes.
    """
    d = x.shape[-1]
    if not -d <= up_axis < d:
        raise ValueError(f"ground: up_axis must be an axis of {d}D points, got {up_axis!r}")
    return x[..., up_axis] - height


# ---------------------------------------------------------------------------------------------
# Constructive solid geometry on phi arrays.


def union(phi, *others):
    """The solid occupied by any of the operands: pointwise minimum of their phi."""
    return functools.reduce(jnp.minimum, others, phi)


def intersection(phi, *others):
    """The solid occupied by all of the operands: pointwise maximum of their phi."""
    return functools.reduce(jnp.maximum, others, phi)


def difference(a, b):
    """Solid ``a`` with solid ``b`` carved out: ``max(a, -b)``."""
    return jnp.maximum(a, -b)


def smooth_union(a, b, radius):
    """Union of two solids with the crease filled over a blend of width ``radius`` (length units).

    The quadratic polynomial smooth minimum: with ``h = clip(1/2 + (b - a) / (2 radius), 0, 1)``,
    ``phi = b + h (a - b) - radius h (1 - h)``. It equals ``min(a, b)`` where ``|a - b| >= radius``
    and lies below it (by at most ``radius / 4``, at ``a == b``) inside the blend; it is C1.
    """
    h = jnp.clip(0.5 + 0.5 * (b - a) / radius, 0.0, 1.0)
    return b + h * (a - b) - radius * h * (1.0 - h)


# ---------------------------------------------------------------------------------------------
# Obstacles of the fluid.


@dataclasses.dataclass(frozen=True)
class Obstacle:
    """A rigid solid obstacle in the fluid moving with constant linear and angular velocity.

    Attributes:
        shape: ``"sphere"``, ``"box"`` or ``"cylinder"`` (3D).
        centre: centre at time 0 (length).
        size: ``(radius,)``, box half extents, or ``(radius, half_height)``.
        velocity: linear velocity (length/time).
        angular_velocity: radians/time; a scalar in 2D, a vector in 3D.
    """

    shape: str
    centre: tuple[float, ...]
    size: tuple[float, ...]
    velocity: tuple[float, ...] | None = None
    angular_velocity: float | tuple[float, ...] = 0.0

    def __post_init__(self):
        if self.shape not in SHAPES:
            raise ValueError(f"Obstacle.shape must be one of {SHAPES}, got {self.shape!r}")
        object.__setattr__(self, "centre", tuple(float(c) for c in self.centre))
        object.__setattr__(self, "size", tuple(float(c) for c in self.size))
        ndim = len(self.centre)
        need = {"sphere": 1, "box": ndim, "cylinder": 2}[self.shape]
        if len(self.size) != need or any(not (s > 0 and math.isfinite(s)) for s in self.size):
            raise ValueError(
                f"Obstacle.size of a {self.shape} must be {need} positive numbers, got {self.size!r}"
            )
        if self.shape == "cylinder" and ndim != 3:
            raise ValueError("Obstacle.shape 'cylinder' needs 3D; use 'sphere' for a disc in 2D")
        vel = (0.0,) * ndim if self.velocity is None else tuple(float(v) for v in self.velocity)
        if len(vel) != ndim:
            raise ValueError(f"Obstacle.velocity must have {ndim} entries, got {self.velocity!r}")
        object.__setattr__(self, "velocity", vel)
        w = self.angular_velocity
        w = (
            float(w)
            if ndim == 2
            else tuple(float(v) for v in (w if not isinstance(w, (int, float)) else (0.0, 0.0, w)))
        )
        object.__setattr__(self, "angular_velocity", w)

    @property
    def ndim(self) -> int:
        return len(self.centre)

    @property
    def moving(self) -> bool:
        """Whether the obstacle moves (a still one's fields do not depend on time)."""
        return any(v != 0 for v in self.velocity) or any(w != 0 for w in np.ravel(self.angular_velocity))

    def signed_distance(self, x, t):
        """Signed distance at world points ``x`` (shape ``(..., ndim)``) at time ``t``."""
        if self.moving:
            c = jnp.asarray(self.centre, x.dtype) + t * jnp.asarray(self.velocity, x.dtype)
            rot = rotation_matrix(t * jnp.asarray(self.angular_velocity, x.dtype), self.ndim)
            # R^T (x - c), into the body frame, as sums of products: a matrix product with an inner
            # axis of 2 or 3 compiles to a CPU dot kernel of its own, slow beside fused arithmetic.
            d = x - c
            rot = rot.astype(x.dtype)
            n = self.ndim
            local = jnp.stack([sum(d[..., j] * rot[j, i] for j in range(n)) for i in range(n)], axis=-1)
        else:
            # Free of t, so XLA hoists a still obstacle's fields out of a rollout's loop.
            local = x - jnp.asarray(self.centre, x.dtype)
        zero = jnp.zeros(self.ndim, x.dtype)
        if self.shape == "sphere":
            return sphere(local, zero, self.size[0])
        if self.shape == "box":
            return box(local, zero, self.size)
        return cylinder(local, zero, *self.size)

    def velocity_at(self, x, t):
        """Rigid velocity ``v0 + omega x d`` (equation 6) at world points ``x`` at time ``t``."""
        if not self.moving:
            return jnp.zeros(x.shape, x.dtype)
        c = jnp.asarray(self.centre, x.dtype) + t * jnp.asarray(self.velocity, x.dtype)
        d = x - c
        v = jnp.broadcast_to(jnp.asarray(self.velocity, x.dtype), x.shape)
        if self.ndim == 2:
            w = self.angular_velocity
            return v + w * jnp.stack([-d[..., 1], d[..., 0]], axis=-1)
        return v + jnp.cross(jnp.asarray(self.angular_velocity, x.dtype), d)
