"""Signed-distance primitives (negative inside, positive outside, length units) and rigid motion.

The obstacles of the fluid use these now; the solid bodies build on them.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

SHAPES = ("sphere", "box", "cylinder")


def sphere(x, centre, radius):
    """Signed distance to a sphere (a disc in 2D)."""
    return jnp.linalg.norm(x - jnp.asarray(centre, x.dtype), axis=-1) - radius


def box(x, centre, half_size):
    """Signed distance to an axis-aligned box with the given half extents (exact inside and out)."""
    d = jnp.abs(x - jnp.asarray(centre, x.dtype)) - jnp.asarray(half_size, x.dtype)
    outside = jnp.linalg.norm(jnp.maximum(d, 0.0), axis=-1)
    inside = jnp.minimum(jnp.max(d, axis=-1), 0.0)
    return outside + inside


def cylinder(x, centre, radius, half_height):
    """Signed distance to a cylinder along the local z axis (3D only)."""
    p = x - jnp.asarray(centre, x.dtype)
    d = jnp.stack([jnp.linalg.norm(p[..., :2], axis=-1) - radius, jnp.abs(p[..., 2]) - half_height], -1)
    return jnp.linalg.norm(jnp.maximum(d, 0.0), axis=-1) + jnp.minimum(jnp.max(d, axis=-1), 0.0)


def rotation_matrix(rotation, ndim):
    """Rotation from an angle (2D, radians) or a rotation vector (3D, axis times angle in radians)."""
    if ndim == 2:
        c, s = jnp.cos(rotation), jnp.sin(rotation)
        return jnp.array([[c, -s], [s, c]])
    r = jnp.asarray(rotation)
    angle = jnp.sqrt(jnp.sum(r * r) + 1e-30)
    k = r / angle
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * kx + (1.0 - jnp.cos(angle)) * (kx @ kx)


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

    def signed_distance(self, x, t):
        """Signed distance at world points ``x`` (shape ``(..., ndim)``) at time ``t``."""
        c = jnp.asarray(self.centre, x.dtype) + t * jnp.asarray(self.velocity, x.dtype)
        rot = rotation_matrix(t * jnp.asarray(self.angular_velocity, x.dtype), self.ndim).astype(x.dtype)
        local = (x - c) @ rot  # rows times R == R^T (x - c): into the body frame
        zero = jnp.zeros(self.ndim, x.dtype)
        if self.shape == "sphere":
            return sphere(local, zero, self.size[0])
        if self.shape == "box":
            return box(local, zero, self.size)
        return cylinder(local, zero, *self.size)

    def velocity_at(self, x, t):
        """Rigid velocity ``v0 + omega x d`` (equation 6) at world points ``x`` at time ``t``."""
        c = jnp.asarray(self.centre, x.dtype) + t * jnp.asarray(self.velocity, x.dtype)
        d = x - c
        v = jnp.broadcast_to(jnp.asarray(self.velocity, x.dtype), x.shape)
        if self.ndim == 2:
            w = self.angular_velocity
            return v + w * jnp.stack([-d[..., 1], d[..., 0]], axis=-1)
        return v + jnp.cross(jnp.asarray(self.angular_velocity, x.dtype), d)
