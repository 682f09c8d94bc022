"""Differentiable residuals between simulated bodies and targets (jnp; safe under jit, grad, jvp).

Every ``*_residual`` returns a flat vector of fixed length (it never depends on the values, only
on the shapes), so that it can be a least-squares residual for optimistix; a scalar loss is the sum
of its squares. Units are stated per function: ``phi`` on a body grid is in the body's LOCAL
length units; anything sampled through :func:`jaxerode.bodies.sample` (silhouettes, surface
points) is in WORLD length units (local times the frame's scale).

Image convention: that of :class:`fitting.targets.Camera` (row 0 at the top of the picture).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxerode import bodies as B
from jaxerode import meshes

from .targets import Camera, body_frame, body_grid, outline_shares


def _bump(x):
    """``cos^2(pi x / 2)`` for ``|x| < 1``, else 0: 1 at 0, C1 (zero slope) at ``|x| = 1``."""
    return jnp.where(jnp.abs(x) < 1.0, jnp.cos(0.5 * math.pi * jnp.clip(x, -1.0, 1.0)) ** 2, 0.0)


def _one_body(bodies: B.Bodies, slot: int, phi=None) -> B.Bodies:
    """A one-slot stack holding body ``slot`` (with ``phi`` replacing its level set if given)."""
    one = jax.tree.map(lambda a: a[slot : slot + 1], bodies)
    if phi is not None:
        one = eqx.tree_at(lambda b: b.phi, one, jnp.asarray(phi, bodies.phi.dtype)[None])
    return one


# ---------------------------------------------------------------------------------------------
# Signed distances on the body grid.


def sdf_residual(phi, target, band, stop_weight_gradient: bool = False):
    """Cell-wise ``w * (phi - target)`` near the surfaces, flat (all cells; length units of phi).

    ``phi`` and ``target`` are signed distances on the same grid (same length units, usually the
    body's local ones); ``band`` is in those units. The weight is a smooth "or" of the two
    surfaces' bands, ``w = 1 - (1 - b(target / band)) (1 - b(phi / band))`` with
    ``b(x) = cos^2(pi x / 2)`` for ``|x| < 1`` (else 0): 1 on either surface, 0 where both are
    farther than ``band`` from theirs, C1 everywhere, so the squared residual ``w^2 (phi - t)^2`` is
    smooth in ``phi``. The weight's own derivative is kept (the gradient is exact); with
    ``stop_weight_gradient`` it is cut (a Gauss-Newton-like step on the band only, and then the
    gradient is no longer that of the residual's values).
    """
    phi = jnp.asarray(phi)
    target = jnp.asarray(target, phi.dtype)
    if phi.shape != target.shape:
        raise ValueError(f"sdf_residual: phi has shape {phi.shape}, target {target.shape}")
    p = jax.lax.stop_gradient(phi) if stop_weight_gradient else phi
    w = 1.0 - (1.0 - _bump(target / band)) * (1.0 - _bump(p / band))
    return (w * (phi - target)).ravel()


def occupancy(phi, width):
    """Smoothed occupancy of a signed distance: 1 inside (``phi < -width``), 0 outside
    (``phi > width``), the sine-smoothed ramp of :func:`jaxerode.bodies.heaviside` between (1/2 on
    the surface; C2). ``width`` in phi's length units."""
    # clipped: the ramp's sine leaves -2e-17 at its ends, and a mask should stay in [0, 1]
    return jnp.clip(B.heaviside(phi, width), 0.0, 1.0)


def occupancy_residual(phi, target_phi, width):
    """Flat ``occupancy(phi) - occupancy(target_phi)`` (dimensionless), both signed distances on
    the same grid, ``width`` in their length units. Bounded: far errors count no more than 1."""
    phi = jnp.asarray(phi)
    target_phi = jnp.asarray(target_phi, phi.dtype)
    if phi.shape != target_phi.shape:
        raise ValueError(f"occupancy_residual: phi has shape {phi.shape}, target {target_phi.shape}")
    return (occupancy(phi, width) - occupancy(target_phi, width)).ravel()


def soft_iou(a, b):
    """Intersection over union of soft masks in [0, 1]: ``sum(min(a, b)) / sum(max(a, b))`` (the
    Ruzicka similarity: binary masks give their IoU, and identical soft masks give 1, which the
    product form ``sum(a b) / sum(a + b - a b)`` does not); two empty masks give 1."""
    a = jnp.asarray(a)
    b = jnp.asarray(b, a.dtype)
    inter = jnp.sum(jnp.minimum(a, b))
    union = jnp.sum(jnp.maximum(a, b))
    empty = union <= 0
    return jnp.where(empty, 1.0, inter / jnp.where(empty, 1.0, union))


# ---------------------------------------------------------------------------------------------
# Silhouettes.


def _box_range(o_local, d_local, lo, hi):
    """Ray parameters where local rays ``o + t d`` enter and leave the box ``lo..hi`` (slab test)."""
    tiny = 1e-12
    d = jnp.where(jnp.abs(d_local) < tiny, tiny, d_local)  # axis-parallel rays: huge finite slabs
    t1 = (lo - o_local) / d
    t2 = (hi - o_local) / d
    return jnp.max(jnp.minimum(t1, t2), -1), jnp.min(jnp.maximum(t1, t2), -1)


def silhouette(bodies: B.Bodies, slot: int, camera: Camera, width, samples: int = 64, temperature=None):
    """Soft silhouette of body ``slot`` seen by ``camera``: ``(rows, cols)`` in [0, 1].

    ``width`` (WORLD length) is the half-width of the occupancy ramp: a pixel is ~1 where its ray
    passes deeper than ``width`` inside the solid, ~0 where it misses by more than ``width``, 1/2
    where it grazes the surface.

    3D: each ray is clipped to the world image of the body grid's box of cell centres (in the body's
    local coordinates, so any frame works; a ray that misses takes the box's diagonal around its
    closest approach to the box centre) and sampled at ``samples`` evenly spaced midpoints, where
    the body's world-unit ``phi`` is interpolated (:func:`jaxerode.bodies.sample`). Their soft
    minimum is the softmax-weighted mean ``m = sum(p phi)``, ``p = softmax(-phi / temperature)``
    (``temperature`` world length, default ``width / 10``): it never undershoots the smallest
    sample, so it does not dilate the silhouette (overshoot about ``temperature / 2`` at a grazing
    ray), and shifts exactly with ``phi``. The pixel is :func:`occupancy` of ``m``. Use enough
    samples that their spacing along a ray is below a cell.

    2D (``camera.ndim == 2``): the occupancy of ``phi`` at the pixel centres.

    ``slot``, ``camera`` and ``samples`` are static under ``jit``. Differentiable w.r.t. the
    bodies' ``phi`` and frames.
    """
    if camera.ndim != bodies.ndim:
        raise ValueError(f"silhouette: the camera is {camera.ndim}D, the bodies {bodies.ndim}D")
    dtype = bodies.phi.dtype
    one = _one_body(bodies, slot)
    if camera.ndim == 2:
        phi = B.sample(one, jnp.asarray(camera.pixel_points(), dtype), "phi")[0]
        return occupancy(phi, width)
    o, d, t_near, t_far = camera.rays()
    o, d = jnp.asarray(o, dtype), jnp.asarray(d, dtype)
    big = 1e30
    t_near = jnp.asarray(np.maximum(t_near, -big), dtype)
    t_far = jnp.asarray(np.minimum(t_far, big), dtype)
    frame = jax.tree.map(lambda a: a[0], one.frame)
    o_l, d_l = frame.to_local(o), frame.vector_to_local(d)  # same t: o + t d <-> o_l + t d_l
    h, origin = one.spacing[0], one.origin[0]
    n = jnp.asarray(np.asarray(bodies.shape, np.float64), dtype)
    lo, hi = origin + 0.5 * h, origin + (n - 0.5) * h
    t0, t1 = _box_range(o_l, d_l, lo, hi)
    t0, t1 = jnp.maximum(t0, t_near), jnp.minimum(t1, t_far)
    # A missed ray still needs a finite segment near the body, for a smooth mask that tends to 0.
    dd = jnp.sum(d_l * d_l, -1)
    tc = jnp.sum((0.5 * (lo + hi) - o_l) * d_l, -1) / dd
    reach = 0.5 * jnp.sqrt(jnp.sum((hi - lo) ** 2) / dd)
    hit = t0 < t1
    t0, t1 = jnp.where(hit, t0, tc - reach), jnp.where(hit, t1, tc + reach)
    s = (jnp.arange(samples, dtype=dtype) + 0.5) / samples
    t = t0[..., None] + s * (t1 - t0)[..., None]
    points = o[..., None, :] + t[..., None] * d[..., None, :]
    phi = B.sample(one, points, "phi")[0]  # (rows, cols, samples), world length
    tau = 0.1 * width if temperature is None else temperature
    p = jax.nn.softmax(-phi / tau, axis=-1)
    m = jnp.sum(p * phi, -1)
    return occupancy(m, width)


def silhouette_residual(mask, target):
    """Flat ``mask - target`` (dimensionless), both ``(rows, cols)`` masks in [0, 1]."""
    mask = jnp.asarray(mask)
    target = jnp.asarray(target, mask.dtype)
    if mask.shape != target.shape:
        raise ValueError(f"silhouette_residual: mask has shape {mask.shape}, target {target.shape}")
    return (mask - target).ravel()


# ---------------------------------------------------------------------------------------------
# Two-sided surface distance.


# Newton steps onto the simulated surface: one leaves corner cells (where phi is no distance)
# short of it (CHANGELOG.md has the mismatch at the truth with one and with three).
_NEWTON_STEPS = 3


def _delta_root(phi, width):
    """Square root of a smoothed delta of ``phi`` (1/sqrt(length)): ``delta = cos^4(pi phi / 2w) /
    (3 w / 4)`` for ``|phi| < w`` integrates to 1 across the surface, and its root ``cos^2`` is C1."""
    return _bump(phi / width) / jnp.sqrt(0.75 * width)


def surface_residual(
    phi_local,
    bodies: B.Bodies,
    slot: int,
    target_points_world,
    target_sdf,
    width,
    point_areas=None,
    dead_zone=0.0,
):
    """Two-sided surface mismatch of body ``slot``: one flat vector of length ``P + cells``.

    * (a) the body's signed distance (``phi_local``, the slot's level set in LOCAL units, on its
      grid and frame from ``bodies``) sampled at the target's surface points
      ``target_points_world`` (``(P, d)``, WORLD length), in WORLD length units: 0 where the
      simulated surface passes through them. Multiplied by ``sqrt(point_areas)`` (world length^(d-1)
      per point, from :func:`target_surface_points` with ``with_areas=True``) when given, so that
      its squared sum is the surface integral over the target; otherwise unweighted.
    * (b) the target's signed distance ``target_sdf`` (same grid, LOCAL units, converted to world
      by the frame's scale) interpolated at each body cell's nearest point on the simulated
      surface (one Newton step, ``x - phi grad phi / |grad phi|^2``, central differences),
      times ``sqrt(delta(phi) * cell)``: ``delta`` a
      smoothed delta of the body's world-unit ``phi`` of half-width ``width`` (world length),
      ``cell`` the world cell volume. Its squared sum approximates the integral over the SIMULATED
      surface of the squared distance to the target (exact weights for ``phi`` a signed distance).

    Both halves are in world length times sqrt(world area) when areas are given. Differentiable in
    ``phi_local`` (and the frame); the vector's length depends only on shapes.
    """
    phi_local = jnp.asarray(phi_local, bodies.phi.dtype)
    if phi_local.shape != bodies.shape:
        raise ValueError(f"surface_residual: phi_local has shape {phi_local.shape}, the grid {bodies.shape}")
    target_sdf = jnp.asarray(target_sdf, phi_local.dtype)
    if target_sdf.shape != bodies.shape:
        raise ValueError(f"surface_residual: target_sdf has shape {target_sdf.shape}, grid {bodies.shape}")
    pts = jnp.asarray(target_points_world, phi_local.dtype)
    if pts.ndim != 2 or pts.shape[-1] != bodies.ndim:
        raise ValueError(f"surface_residual: target points must be (P, {bodies.ndim}), got shape {pts.shape}")
    one = _one_body(bodies, slot, phi_local)
    a = B.sample(one, pts, "phi")[0]
    if point_areas is not None:
        a = a * jnp.sqrt(jnp.asarray(point_areas, phi_local.dtype))
    scale, h = bodies.frame.scale[slot], bodies.spacing[slot]
    cell = jnp.prod(h * scale)
    # The band's cells lie up to `width` off the simulated surface, and the target's distance
    # changes across it: take it at each cell's nearest point of the simulated surface, one
    # Newton step x - phi grad phi / |grad phi|^2 (exact where phi is linear), interpolated
    # there, else the band's spread swamps small mismatches.
    d = bodies.ndim
    frame = jax.tree.map(lambda a: a[slot], bodies.frame)
    grads = [jnp.gradient(phi_local, axis=k) / h[k] for k in range(d)]

    def at(field, local):  # multilinear, LOCAL units
        return B.sample(_one_body(bodies, slot, field), frame.to_world(local), "phi")[0] / scale

    local = _one_body(bodies, slot).local_points()[0]
    value, grad_p = phi_local, jnp.stack(grads, -1)
    for _ in range(_NEWTON_STEPS):
        local = local - value[..., None] * grad_p / (jnp.sum(grad_p * grad_p, -1, keepdims=True) + 1e-30)
        value, grad_p = at(phi_local, local), jnp.stack([at(g, local) for g in grads], -1)
    t_surface = B.sample(_one_body(bodies, slot, target_sdf), frame.to_world(local), "phi")[0]
    if dead_zone:
        t_surface = t_surface - dead_zone * jnp.tanh(t_surface / dead_zone)
    b = _delta_root(scale * phi_local, width) * jnp.sqrt(cell) * t_surface
    return jnp.concatenate([a.ravel(), b.ravel()])


def points_residual(phi_local, bodies: B.Bodies, slot: int, points_world, areas):
    """The body's signed distance (``phi_local``, the slot's level set, LOCAL units) at the target
    surface's ``points_world`` (``(P, d)``, WORLD length), in WORLD length, times
    ``sqrt(areas / sum(areas))``: its squared sum is the mean squared distance over the target
    surface, 0 where the simulated surface passes through every point. Exact for a mesh of the
    simulated shape itself: the multilinear sampler is linear along grid edges, where marching
    cubes puts its vertices."""
    one = _one_body(bodies, slot, jnp.asarray(phi_local, bodies.phi.dtype))
    pts = jnp.asarray(points_world, one.phi.dtype)
    w = jnp.asarray(areas, one.phi.dtype)
    return B.sample(one, pts, "phi")[0] * jnp.sqrt(w / jnp.sum(w))


def target_surface_points(target_sdf, bodies: B.Bodies, slot: int, with_areas: bool = False):
    """Points on the zero level of ``target_sdf`` (body ``slot``'s grid, LOCAL units), in WORLD
    coordinates: ``(P, d)`` numpy (host side, not differentiable).

    3D: the vertices of :func:`jaxerode.meshes.marching_cubes`; 2D: the vertices of
    :func:`jaxerode.meshes.contours` (each closed curve's repeated end point dropped). With
    ``with_areas`` also returns each point's share of the surface, ``(P,)`` world length^(d-1): a
    third of its triangles' areas (3D) or half of its two segments' lengths (2D).
    """
    grid, frame = body_grid(bodies, slot), body_frame(bodies, slot)
    phi = np.asarray(target_sdf, np.float64)
    if bodies.ndim == 3:
        mesh = meshes.marching_cubes(phi, grid, frame)
        points = np.asarray(mesh.vertices, np.float64)
        areas = np.zeros(len(points))
        np.add.at(areas, mesh.faces.ravel(), np.repeat(mesh.area_faces / 3.0, 3))
    else:
        pts, ars = [], []
        for c in meshes.contours(phi, grid, frame):
            closed = len(c) > 1 and np.allclose(c[0], c[-1])
            c = c[:-1] if closed else c  # the repeated end point
            pts.append(c)
            ars.append(outline_shares(c, closed))
        points = np.concatenate(pts) if pts else np.zeros((0, 2))
        areas = np.concatenate(ars) if ars else np.zeros(0)
    if len(points) == 0:
        raise ValueError(f"target_surface_points: the target of slot {slot} has no surface (phi > 0)")
    return (points, areas) if with_areas else points


# ---------------------------------------------------------------------------------------------
# Regularisers for fitted maps.


def pseudo_huber(r, delta):
    """Residuals whose squares sum to the pseudo-Huber loss ``2 delta^2 (sqrt(1 + (r/delta)^2) - 1)``:
    ``r * sqrt(2 / (1 + sqrt(1 + (r / delta)^2)))``, about ``r`` where ``|r| << delta`` and growing
    like ``sqrt(2 delta |r|)`` beyond it, smooth everywhere (``delta`` in the units of ``r``)."""
    r = jnp.asarray(r)
    return r * jnp.sqrt(2.0 / (1.0 + jnp.sqrt(1.0 + (r / delta) ** 2)))


def smoothness_residual(field, spacing):
    """Forward differences of a map on a grid divided by the spacing, all axes, flat (units of
    the map per length; ``spacing`` a number or one per axis). Its squared sum is a discrete
    Dirichlet energy (without the cell volume)."""
    field = jnp.asarray(field)
    h = jnp.broadcast_to(jnp.asarray(spacing, field.dtype), (field.ndim,))
    out = [jnp.diff(field, axis=a).ravel() / h[a] for a in range(field.ndim)]
    return jnp.concatenate(out)


def range_residual(x, lo, hi):
    """How far each entry of ``x`` lies outside ``[lo, hi]`` (units of x), flat: 0 inside, linear
    outside (``lo - x`` below, ``x - hi`` above)."""
    x = jnp.asarray(x)
    return (jnp.maximum(lo - x, 0.0) + jnp.maximum(x - hi, 0.0)).ravel()
