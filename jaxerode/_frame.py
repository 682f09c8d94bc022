"""Rigid frames with a uniform scale: body-local coordinates <-> world coordinates (paper 4.1).

A frame maps a body-local point ``x`` to the world point ``scale * R x + translation``. Each solid
body keeps its level set and density on a grid of its own, in local coordinates; the frame places
that grid in the fluid's world (paper Figure 3). Frames stack: a leading axis on every leaf makes
a frame per body, and the methods broadcast over it.

Units: ``translation`` in world length units; ``scale`` is world length per local length
(dimensionless); the rotation is proper orthogonal.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


def rotation_matrix(rotation, ndim: int) -> jnp.ndarray:
    """Rotation matrix from an angle (2D, radians) or a rotation vector (3D, axis times angle).

    Rodrigues' formula; smooth at zero angle (the series is used there), so derivatives with
    respect to the rotation are finite everywhere.
    """
    r = jnp.asarray(rotation)
    if ndim == 2:
        c, s = jnp.cos(r), jnp.sin(r)
        return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
    theta2 = jnp.sum(r * r)
    small = theta2 < 1e-12
    safe2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe2)
    # sin(t)/t and (1 - cos t)/t^2, with their Taylor series near zero
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe2)
    z = jnp.zeros((), r.dtype)
    k = jnp.stack([jnp.stack([z, -r[2], r[1]]), jnp.stack([r[2], z, -r[0]]), jnp.stack([-r[1], r[0], z])])
    return jnp.eye(3, dtype=r.dtype) + a * k + b * (k @ k)


class Frame(eqx.Module):
    """Body-local -> world map ``x_world = scale * rotation @ x_local + translation``.

    Attributes:
        rotation: ``(..., d, d)`` proper rotation matrix, local axes in world coordinates.
        translation: ``(..., d)`` world position of the local origin (length).
        scale: ``(...)`` world length per local length.
    """

    rotation: Float[Array, "*b d d"]
    translation: Float[Array, "*b d"]
    scale: Float[Array, "*b"]

    @staticmethod
    def identity(ndim: int, dtype=None) -> Frame:
        """The frame whose local coordinates are world coordinates."""
        return Frame(jnp.eye(ndim, dtype=dtype), jnp.zeros(ndim, dtype=dtype), jnp.ones((), dtype=dtype))

    @staticmethod
    def make(ndim: int, translation=None, rotation=None, scale=1.0, dtype=None) -> Frame:
        """A frame from a translation (length), a rotation (angle or rotation vector, radians) and a scale."""
        t = jnp.zeros(ndim, dtype) if translation is None else jnp.asarray(translation, dtype)
        if t.shape != (ndim,):
            raise ValueError(f"Frame translation must have {ndim} entries, got shape {t.shape}")
        rot = (
            jnp.zeros(() if ndim == 2 else (3,), dtype) if rotation is None else jnp.asarray(rotation, dtype)
        )
        if rot.shape != (() if ndim == 2 else (3,)):
            raise ValueError(
                f"Frame rotation must be {'an angle' if ndim == 2 else 'a 3-vector'}, got shape {rot.shape}"
            )
        s = jnp.asarray(scale, dtype)
        return Frame(rotation_matrix(rot, ndim).astype(t.dtype), t, s.astype(t.dtype))

    @property
    def ndim(self) -> int:
        return self.translation.shape[-1]

    def to_world(self, x):
        """World coordinates of local points ``x`` (``(..., d)``; a stacked frame broadcasts on the left)."""
        r, t, s = self._expand(x)
        return s * jnp.einsum("...ij,...j->...i", r, x) + t

    def to_local(self, x):
        """Local coordinates of world points ``x`` (inverse of :meth:`to_world`)."""
        r, t, s = self._expand(x)
        return jnp.einsum("...ji,...j->...i", r, x - t) / s

    def vector_to_world(self, v):
        """A local vector (a direction or a velocity in local units) in world axes, scaled."""
        r, _, s = self._expand(v)
        return s * jnp.einsum("...ij,...j->...i", r, v)

    def vector_to_local(self, v):
        """A world vector in local axes and local length units."""
        r, _, s = self._expand(v)
        return jnp.einsum("...ji,...j->...i", r, v) / s

    def _expand(self, x):
        # a stacked frame (leading axes b) applied to points (b..., p..., d): insert point axes
        nb = self.scale.ndim
        extra = x.ndim - 1 - nb
        if extra < 0:
            raise ValueError(
                f"points of shape {x.shape} have fewer leading axes than the frame stack {self.scale.shape}"
            )
        pad = (1,) * extra
        r = self.rotation.reshape(self.rotation.shape[:nb] + pad + self.rotation.shape[nb:])
        t = self.translation.reshape(self.translation.shape[:nb] + pad + self.translation.shape[nb:])
        s = self.scale.reshape(self.scale.shape + pad + (1,))
        return r, t, s
