"""Fitting targets and losses: mesh / field / PNG targets on a body grid, cameras and silhouettes,
residuals and their gradients, against analytic shapes and finite differences (tiny grids)."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.io
import trimesh

from fitting import losses as L
from fitting import targets as T
from jaxerode import bodies as B
from jaxerode._frame import Frame


def _body(phi, spacing, origin, frame=None):
    stack = B.empty(1, np.shape(phi))
    stack, slot = B.add_body(stack, phi, spacing, origin, frame)
    return stack, slot


def _local_centres(shape, spacing, origin):
    h = np.broadcast_to(spacing, (len(shape),))
    axes = [o + (np.arange(n) + 0.5) * ha for o, n, ha in zip(origin, shape, h)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def _sphere_phi(shape, spacing, origin, centre, radius):
    x = _local_centres(shape, spacing, origin)
    return np.linalg.norm(x - np.asarray(centre), axis=-1) - radius


def _fd_check(f, x, eps=1e-5, rtol=1e-4):
    """jax.grad and jax.jvp of the scalar ``f`` at the scalar ``x`` against central differences."""
    g = float(jax.grad(f)(x))
    _, t = jax.jvp(f, (x,), (jnp.ones_like(x),))
    fd = (float(f(x + eps)) - float(f(x - eps))) / (2 * eps)
    assert g != 0.0
    assert abs(g - fd) <= rtol * abs(fd), (g, fd)
    assert abs(float(t) - g) <= 1e-10 * max(abs(g), 1.0)


# A 3D sphere body seen through a rotated, translated and scaled frame.
SHAPE3 = (20, 20, 20)
H3, O3 = 0.1, (-1.0, -1.0, -1.0)
C3, R3 = np.array([0.05, -0.04, 0.03]), 0.6
FRAME3 = Frame.make(3, translation=(0.4, -0.2, 0.3), rotation=(0.3, -0.5, 0.2), scale=1.5)
# 2D disc body
SHAPE2 = (32, 32)
H2, O2 = 0.05, (-0.8, -0.8)
C2, R2 = np.array([0.03, -0.02]), 0.5


@functools.lru_cache(None)
def _sphere_body():
    return _body(_sphere_phi(SHAPE3, H3, O3, C3, R3), H3, O3, FRAME3)


def _disc_body(frame=None):
    return _body(_sphere_phi(SHAPE2, H2, O2, C2, R2), H2, O2, frame)


_silhouette = jax.jit(L.silhouette, static_argnames=("slot", "camera", "samples"))


# ---------------------------------------------------------------------------------------------
# Targets on the body grid.


def test_sdf_from_mesh_through_frame_matches_sphere(tmp_path):
    bodies, slot = _sphere_body()
    ico = trimesh.creation.icosphere(subdivisions=4, radius=R3)
    world = np.asarray(FRAME3.to_world(jnp.asarray(ico.vertices + C3)))
    mesh = trimesh.Trimesh(world, ico.faces, process=False)
    phi = T.sdf_from_mesh(mesh, bodies, slot)
    exact = _sphere_phi(SHAPE3, H3, O3, C3, R3)
    assert phi.shape == SHAPE3 and phi.dtype == np.float64
    near = np.abs(exact) < 2 * H3
    assert near.sum() > 500
    # the icosphere's facets lie inside the sphere by at most ~0.002 (a fiftieth of a cell)
    assert np.max(np.abs(phi - exact)[near]) < 0.05 * H3
    assert np.all(np.sign(phi) == np.sign(exact))
    # the same through a file, via Target.from_file; OFF goes through trimesh directly
    for ext in (".obj", ".off"):
        path = tmp_path / f"sphere{ext}"
        mesh.export(path)
        target = T.Target.from_file(path, 1.5, bodies, slot, mesh_as="sdf")
        assert target.kind == "sdf" and target.time == 1.5 and target.camera is None
        assert np.max(np.abs(target.data - phi)[near]) < 1e-6


def test_load_field_occupancy_and_errors(tmp_path):
    bodies, slot = _disc_body()
    exact = _sphere_phi(SHAPE2, H2, O2, C2, R2)
    np.save(tmp_path / "occ.npy", exact < 0)
    phi = T.load_field(tmp_path / "occ.npy", bodies, slot, kind="occupancy")
    assert np.all((phi < 0) == (exact < 0))
    near = np.abs(exact) < 4 * H2
    # staircase occupancy: the surface is known to within about half a cell
    assert np.max(np.abs(phi - exact)[near]) < 0.6 * H2
    assert abs(np.mean((phi - exact)[near])) < 0.15 * H2
    # an SDF in an npz with several arrays, picked by name
    np.savez(tmp_path / "f.npz", sdf=exact, other=np.zeros(3))
    assert np.array_equal(T.load_field(tmp_path / "f.npz", bodies, slot), exact)
    target = T.Target.from_file(tmp_path / "f.npz", 0.0, bodies, slot)
    assert target.kind == "sdf" and np.array_equal(target.data, exact)
    np.save(tmp_path / "small.npy", np.zeros((8, 9)))
    with pytest.raises(ValueError, match=r"small\.npy.*\(8, 9\).*\(32, 32\)"):
        T.load_field(tmp_path / "small.npy", bodies, slot)
    with pytest.raises(ValueError, match="missing.npy"):
        T.load_field(tmp_path / "missing.npy", bodies, slot)
    np.save(tmp_path / "bad.npy", exact * 3)
    with pytest.raises(ValueError, match=r"bad\.npy.*\[0, 1\]"):
        T.load_field(tmp_path / "bad.npy", bodies, slot, kind="occupancy")


def _disc_mask(rows, cols, centre, radius):
    r, c = np.mgrid[:rows, :cols]
    return ((r - centre[0]) ** 2 + (c - centre[1]) ** 2 < radius**2).astype(np.float64)


def test_load_silhouette_round_trip_and_rules(tmp_path):
    mask = _disc_mask(20, 30, (8.0, 17.0), 6.0)
    cam = T.Camera.orthographic(None, (0, 0), (3, 2), (20, 30))
    # dark disc on a light background, grey
    skimage.io.imsave(tmp_path / "grey.png", ((1 - mask) * 255).astype(np.uint8), check_contrast=False)
    assert np.array_equal(T.load_silhouette(tmp_path / "grey.png", cam), mask)
    # RGB, dark red on white
    rgb = np.where(mask[..., None] > 0, [90, 0, 0], [255, 255, 255]).astype(np.uint8)
    skimage.io.imsave(tmp_path / "rgb.png", rgb, check_contrast=False)
    assert np.array_equal(T.load_silhouette(tmp_path / "rgb.png", cam), mask)
    # white on transparent: the alpha channel decides
    rgba = np.full((20, 30, 4), 255, np.uint8)
    rgba[..., 3] = (mask * 255).astype(np.uint8)
    skimage.io.imsave(tmp_path / "rgba.png", rgba, check_contrast=False)
    assert np.array_equal(T.load_silhouette(tmp_path / "rgba.png"), mask)
    target = T.Target.from_file(tmp_path / "grey.png", 2.0, _disc_body()[0], 0, camera=cam)
    assert target.kind == "silhouette" and np.array_equal(target.data, mask)
    wrong = T.Camera.orthographic(None, (0, 0), (3, 2), (21, 30))
    with pytest.raises(ValueError, match=r"grey\.png.*20 x 30.*21 x 30"):
        T.load_silhouette(tmp_path / "grey.png", wrong)
    with pytest.raises(ValueError, match="nothing.png"):
        T.load_silhouette(tmp_path / "nothing.png", cam)
    with pytest.raises(ValueError, match="needs a camera"):
        T.Target.from_file(tmp_path / "grey.png", 2.0, _disc_body()[0], 0)
    with pytest.raises(ValueError, match=r"x\.txt.*'\.txt'"):
        T.Target.from_file(tmp_path / "x.txt", 2.0, _disc_body()[0], 0)


def test_camera_conventions():
    cam = T.Camera.orthographic(2, (0.0, 0.0), (2.0, 1.0), (2, 4))
    o, d, tn, tf = cam.rays()
    assert o.shape == (2, 4, 3)
    np.testing.assert_allclose(o[0, 0], [0.25, 0.75, 0.0])  # row 0 on top, column 0 on the left
    np.testing.assert_allclose(o[1, 3], [1.75, 0.25, 0.0])
    np.testing.assert_allclose(d[0, 0], [0, 0, -1])
    assert np.all(np.isinf(tn)) and np.all(tn < 0) and np.all(tf > 0)
    assert cam.image_axes() == (0, 1)
    np.testing.assert_allclose(T.Camera.orthographic(1, (0, 0), (1, 1), (1, 1)).rays()[1][0, 0], [0, 1, 0])
    np.testing.assert_allclose(T.Camera.orthographic(0, (0, 0), (1, 1), (1, 1)).rays()[1][0, 0], [-1, 0, 0])
    cam2 = T.Camera.orthographic(None, (0.0, 0.0), (2.0, 1.0), (2, 4))
    np.testing.assert_allclose(cam2.pixel_points()[0, 0], [0.25, 0.75])
    p = T.Camera.perspective((0, 0, 5), (0, 0, 0), 90.0, (3, 3))
    _, d, tn, _ = p.rays()
    np.testing.assert_allclose(d[1, 1], [0, 0, -1], atol=1e-12)
    assert d[0, 1, 1] > 0 and d[1, 2, 0] > 0  # top row looks up, right column looks right
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    assert hash(p) == hash(T.Camera.perspective((0, 0, 5), (0, 0, 0), 90.0, (3, 3)))
    with pytest.raises(ValueError, match="parallel"):
        T.Camera.perspective((0, 0, 5), (0, 0, 0), 60.0, (3, 3), up=(0, 0, 1))
    with pytest.raises(ValueError, match="axis"):
        T.Camera.orthographic(3, (0, 0), (1, 1), (2, 2))


def test_camera_projects_points_onto_their_pixels():
    """``Camera.project`` inverts ``rays``: a point along a pixel's ray lands on that pixel's
    (row, col), for orthographic cameras along each axis, in 2D and through a pinhole."""
    rows, cols = np.meshgrid(np.arange(3), np.arange(4), indexing="ij")
    want = np.stack([rows, cols], -1).astype(float)
    for axis in (0, 1, 2):
        cam = T.Camera.orthographic(axis, (-1.0, 0.5), (2.0, 1.5), (3, 4))
        o, d, _, _ = cam.rays()
        np.testing.assert_allclose(cam.project(o + 0.7 * d), want, atol=1e-12)
    cam2 = T.Camera.orthographic(None, (-1.0, 0.5), (2.0, 1.5), (3, 4))
    np.testing.assert_allclose(cam2.project(cam2.pixel_points()), want, atol=1e-12)
    p = T.Camera.perspective((0.3, 0.2, 5), (0, 0, 0), 50.0, (3, 4), up=(0.1, 1.0, 0.0))
    o, d, _, _ = p.rays()
    np.testing.assert_allclose(p.project(o + 2.5 * d), want, atol=1e-9)
    assert np.all(np.isnan(p.project(np.array([0.3, 0.2, 6.0]))))  # behind the pinhole


def test_visual_hull_of_two_views_of_a_box():
    """A box seen from the front and the side: the hull of the two silhouettes is the box
    (within the half-cell staircase of an occupancy's distance); a cell outside either view
    is outside the hull."""
    shape, h = (16, 12, 14), 0.1
    x = _local_centres(shape, h, (0.0, 0.0, 0.0))
    lo, hi = np.array([0.3, 0.2, 0.4]), np.array([1.2, 0.9, 1.0])
    box = np.all((x > lo) & (x < hi), -1)
    bodies, slot = _body(np.where(box, -1.0, 1.0), h, (0.0, 0.0, 0.0))
    targets = []
    for axis in (0, 2):
        cam = T.Camera.orthographic(axis, (0.0, 0.0), (1.6, 1.6), (64, 64))
        o = cam.rays()[0]
        hv = [a for a in range(3) if a != axis]
        solid = np.all((o[..., hv] > lo[hv]) & (o[..., hv] < hi[hv]), -1)
        targets.append(T.Target(0.0, slot, "silhouette", solid.astype(float), cam))
    sdf = T.visual_hull(targets, bodies, slot)
    np.testing.assert_array_equal(sdf < 0, box)
    exact = np.max(np.maximum(lo - x, x - hi), -1)  # the box's distance off its faces (inside)
    inside = box & (exact < -h)
    np.testing.assert_allclose(sdf[inside], exact[inside], atol=0.5 * h + 1e-12)
    with pytest.raises(ValueError, match="at least one silhouette"):
        T.visual_hull([], bodies, slot)


# ---------------------------------------------------------------------------------------------
# Silhouettes.


def _ortho_view():
    """The sphere body seen along world y, and the analytic disc of its world image."""
    centre = np.asarray(FRAME3.to_world(jnp.asarray(C3)))
    radius = 1.5 * R3
    cx, cz = centre[0], centre[2]
    cam = T.Camera.orthographic(1, (cx - 1.3, cz - 1.2), (cx + 1.4, cz + 1.3), (32, 30))
    o = cam.rays()[0]
    disc = ((o[..., 0] - cx) ** 2 + (o[..., 2] - cz) ** 2 < radius**2).astype(np.float64)
    return cam, disc, radius


def test_orthographic_silhouette_of_sphere_matches_disc():
    bodies, slot = _sphere_body()
    cam, disc, radius = _ortho_view()
    mask = np.asarray(_silhouette(bodies, slot, cam, 0.05))
    assert mask.shape == (32, 30) and mask.min() >= 0 and mask.max() <= 1
    assert float(L.soft_iou(mask, disc)) >= 0.95
    pixel = (2.7 / 30) * (2.5 / 32)
    assert abs(mask.sum() * pixel / (math.pi * radius**2) - 1) < 0.03
    # an off-centre disc shows the orientation: the mask's centroid sits on the analytic one
    r, c = np.mgrid[:32, :30]
    assert abs((mask * r).sum() / mask.sum() - (disc * r).sum() / disc.sum()) < 0.2
    assert abs((mask * c).sum() / mask.sum() - (disc * c).sum() / disc.sum()) < 0.2


def test_perspective_silhouette_apparent_radius():
    phi = _sphere_phi((16, 16, 16), 0.1, (-0.8, -0.8, -0.8), (0, 0, 0), 0.5)
    bodies, slot = _body(phi, 0.1, (-0.8, -0.8, -0.8))
    distance, fov, n = 3.0, 30.0, 48
    cam = T.Camera.perspective((0.0, 0.0, distance), (0, 0, 0), fov, (n, n))
    mask = np.asarray(_silhouette(bodies, slot, cam, 0.02))
    expect = math.tan(math.asin(0.5 / distance)) / (2 * math.tan(math.radians(fov / 2)) / n)
    assert abs(math.sqrt(mask.sum() / math.pi) - expect) < 0.5
    assert mask[n // 2, n // 2] > 0.99 and mask[0, 0] < 1e-9


def test_2d_silhouette_of_disc_through_frame():
    frame = Frame.make(2, translation=(0.3, -0.1), rotation=0.7, scale=0.8)
    bodies, slot = _disc_body(frame)
    centre = np.asarray(frame.to_world(jnp.asarray(C2)))
    cam = T.Camera.orthographic(None, (-0.6, -0.7), (0.9, 0.6), (26, 30))
    mask = np.asarray(_silhouette(bodies, slot, cam, 0.02))
    x = cam.pixel_points()
    disc = (np.linalg.norm(x - centre, axis=-1) < 0.8 * R2).astype(np.float64)
    assert float(L.soft_iou(mask, disc)) >= 0.95
    # a second body in the stack: each slot's silhouette shows that body only
    other = _sphere_phi(SHAPE2, H2, O2, (0.4, 0.4), 0.2)
    both, second = B.add_body(bodies, other, H2, O2)
    assert second == 1
    np.testing.assert_allclose(np.asarray(_silhouette(both, slot, cam, 0.02)), mask, atol=1e-12)
    far = np.asarray(_silhouette(both, second, cam, 0.02))
    assert float(L.soft_iou(far, mask)) < 0.05 and far.sum() > 10


def test_soft_iou():
    a = _disc_mask(10, 10, (4, 4), 3)
    assert float(L.soft_iou(a, a)) == 1.0
    soft = np.array([1.0, 0.5, 0.5, 0.0])
    assert float(L.soft_iou(soft, soft)) == 1.0
    assert float(L.soft_iou(a, 1 - a)) == 0.0
    assert float(L.soft_iou(np.zeros(4), np.zeros(4))) == 1.0
    np.testing.assert_allclose(float(L.soft_iou(np.array([0.5, 1.0]), np.array([1.0, 0.0]))), 0.5 / 2.0)


# ---------------------------------------------------------------------------------------------
# Gradients against finite differences.


def test_silhouette_gradient_shift_and_scale():
    bodies, slot = _sphere_body()
    cam, disc, _ = _ortho_view()
    base = bodies.phi

    @jax.jit
    def loss(s):
        b = _with(bodies, phi=base - s)
        return jnp.sum(L.silhouette_residual(L.silhouette(b, slot, cam, 0.1), disc) ** 2)

    @jax.jit
    def loss_scale(k):
        b = _with(bodies, scale=bodies.frame.scale.at[slot].set(k))
        return jnp.sum(L.silhouette_residual(L.silhouette(b, slot, cam, 0.1), disc) ** 2)

    _fd_check(loss, jnp.asarray(0.03))
    # the frame moves the sample points: a piecewise-linear interpolant, so a looser tolerance
    _fd_check(loss_scale, jnp.asarray(1.45), eps=1e-6, rtol=1e-3)


def _with(bodies, phi=None, scale=None):
    import equinox as eqx

    if phi is not None:
        bodies = eqx.tree_at(lambda b: b.phi, bodies, phi)
    if scale is not None:
        bodies = eqx.tree_at(lambda b: b.frame.scale, bodies, scale)
    return bodies


def test_sdf_and_occupancy_residual_gradients():
    base = jnp.asarray(_sphere_phi(SHAPE2, H2, O2, C2, R2))
    target = jnp.asarray(_sphere_phi(SHAPE2, H2, O2, C2 + 0.02, R2 - 0.04))
    sdf = jax.jit(lambda s: jnp.sum(L.sdf_residual(base - s, target, 3 * H2) ** 2))
    occ = jax.jit(lambda s: jnp.sum(L.occupancy_residual(base - s, target, 2 * H2) ** 2))
    _fd_check(sdf, jnp.asarray(0.013))
    _fd_check(occ, jnp.asarray(0.013))
    r = L.sdf_residual(base, target, 3 * H2)
    assert r.shape == (32 * 32,)
    far = (np.abs(np.asarray(base)) > 3 * H2) & (np.abs(np.asarray(target)) > 3 * H2)
    assert np.all(np.asarray(r)[far.ravel()] == 0) and far.sum() > 100
    on = np.abs(np.asarray(target)) < 1e-3
    diff = (np.asarray(base) - np.asarray(target))[on]
    np.testing.assert_allclose(np.asarray(r)[on.ravel()], diff, rtol=1e-3)


def test_surface_residual_values_and_gradient():
    bodies, slot = _disc_body()
    target = _sphere_phi(SHAPE2, H2, O2, C2, R2)
    points, areas = L.target_surface_points(target, bodies, slot, with_areas=True)
    assert abs(areas.sum() / (2 * math.pi * R2) - 1) < 0.01
    # linear interpolation along cell edges cuts the curved distance's zero by ~h^2 / 8R
    np.testing.assert_allclose(np.linalg.norm(points - C2, axis=-1), R2, atol=0.02 * H2)
    base = jnp.asarray(target)
    shift = 0.02  # the simulated disc grows by s: both halves measure s over the two circles

    def res(s):
        return L.surface_residual(base - s, bodies, slot, points, target, 2 * H2, point_areas=areas)

    r = np.asarray(res(shift))
    assert r.shape == (len(points) + 32 * 32,)
    a, b = r[: len(points)], r[len(points) :]
    np.testing.assert_allclose(np.sum(a**2), shift**2 * 2 * math.pi * R2, rtol=0.01)
    np.testing.assert_allclose(np.sum(b**2), shift**2 * 2 * math.pi * (R2 + shift), rtol=0.01)
    loss = jax.jit(lambda s: jnp.sum(res(s) ** 2))
    _fd_check(loss, jnp.asarray(shift))


def test_outline_distance_and_the_two_sided_points_target():
    """A disc's outline (400 world vertices, seen through a rotated, scaled frame) gives the disc's
    signed distance on the body grid to within the polygon's sagitta; with that distance a
    "points" target also sees a piece of the simulated body that the target lacks (an island
    away from the outline), which the simulated level set at the outline's points cannot."""
    frame = Frame.make(2, translation=(0.3, -0.1), rotation=0.7, scale=1.5)
    bodies, slot = _disc_body(frame)
    angle = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    local = C2 + R2 * np.stack([np.cos(angle), np.sin(angle)], -1)
    world = np.asarray(frame.to_world(jnp.asarray(local)))
    d = T.outline_to_sdf([(world, True)], bodies, slot)
    exact = _sphere_phi(SHAPE2, H2, O2, C2, R2)
    sagitta = R2 * (1 - np.cos(np.pi / 400))
    np.testing.assert_allclose(d, exact, atol=1.01 * sagitta)
    # a hole (a second, inner ring) is outside by the even-odd rule
    hole = np.asarray(frame.to_world(jnp.asarray(C2 + 0.2 * (local - C2))))
    d2 = T.outline_to_sdf([(world, True), (hole, True)], bodies, slot)
    np.testing.assert_allclose(d2, np.maximum(exact, 0.2 * R2 - (exact + R2)), atol=1.01 * sagitta)
    with pytest.raises(ValueError, match="no outline is closed"):
        T.outline_to_sdf([(world, False)], bodies, slot)
    # the simulated body: the disc and an island in the corner (a second disc of 0.1 radius)
    sim = jnp.asarray(np.minimum(exact, _sphere_phi(SHAPE2, H2, O2, np.array([-0.6, -0.6]), 0.1)))
    shares = T.outline_shares(world, closed=True)
    one = L.points_residual(sim, bodies, slot, world, shares)
    assert float(jnp.max(jnp.abs(one))) < 1e-3 * H2  # blind to the island
    two = L.surface_residual(sim, bodies, slot, world, d, 1.5 * 2 * H2, shares)
    clean = L.surface_residual(jnp.asarray(exact), bodies, slot, world, d, 1.5 * 2 * H2, shares)
    island = float(jnp.sum(two**2) - jnp.sum(clean**2))
    # about the island's circumference (world 1.5 * 2 pi 0.1) times its centre's squared
    # distance to the disc (its near and far sides average out to within a few per cent)
    gap = 1.5 * (np.linalg.norm(np.array([-0.6, -0.6]) - C2) - R2)
    assert 0.9 < island / (1.5 * 2 * np.pi * 0.1 * gap**2) < 1.25
    assert float(jnp.sum(clean**2)) < 1e-4 * island


def test_target_surface_points_3d_through_frame():
    bodies, slot = _sphere_body()
    target = _sphere_phi(SHAPE3, H3, O3, C3, R3)
    points, areas = L.target_surface_points(target, bodies, slot, with_areas=True)
    centre = np.asarray(FRAME3.to_world(jnp.asarray(C3)))
    np.testing.assert_allclose(np.linalg.norm(points - centre, axis=-1), 1.5 * R3, atol=0.1 * 1.5 * H3)
    assert abs(areas.sum() / (4 * math.pi * (1.5 * R3) ** 2) - 1) < 0.02


# ---------------------------------------------------------------------------------------------
# Regularisers.


def test_regularisers():
    x = _local_centres((6, 5), np.array([0.1, 0.2]), (0.0, 0.0))
    field = 3.0 * x[..., 0] - 2.0 * x[..., 1] + 1.0
    r = np.asarray(L.smoothness_residual(field, (0.1, 0.2)))
    assert r.shape == (5 * 5 + 6 * 4,)
    np.testing.assert_allclose(r[:25], 3.0)
    np.testing.assert_allclose(r[25:], -2.0)
    out = L.range_residual(jnp.array([-1.0, 0.5, 3.0]), 0.0, 2.0)
    np.testing.assert_allclose(np.asarray(out), [1.0, 0.0, 1.0])


def test_target_validation():
    cam = T.Camera.orthographic(None, (0, 0), (1, 1), (4, 5))
    ok = T.Target(0.5, 0, "silhouette", np.zeros((4, 5)), cam, weight=2.0)
    assert ok.weight == 2.0 and ok.data.dtype == np.float64
    for kwargs, message in [
        (dict(time=-1.0), "time"),
        (dict(time=float("nan")), "time"),
        (dict(weight=-0.1), "weight"),
        (dict(kind="mask"), "kind"),
        (dict(data=np.zeros((4, 4))), r"\(4, 4\).*\(4, 5\)"),
        (dict(camera=None), "camera"),
    ]:
        args = dict(time=0.5, slot=0, kind="silhouette", data=np.zeros((4, 5)), camera=cam)
        args.update(kwargs)
        with pytest.raises(ValueError, match=message):
            T.Target(**args)
    with pytest.raises(ValueError, match="slot"):
        T.load_field("x.npy", _disc_body()[0], 3)
