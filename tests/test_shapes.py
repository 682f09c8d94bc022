"""Signed-distance primitives, CSG, and density fields of solid bodies, against analytic answers and
brute-force distances to sampled surfaces."""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

import jaxerode._density
import jaxerode._shapes
from jaxerode import _density as density, _frame as frame, _shapes as shapes
from jaxerode._grid import Grid

RNG = np.random.default_rng(0)


def _pts(rows):
    return jnp.asarray(np.asarray(rows, np.float64))


# ---------------------------------------------------------------------------------------------
# Primitives at hand-computed points: inside, outside, on the surface.


@pytest.mark.parametrize(
    "fn, args, points, expected",
    [
        (shapes.sphere, ((1.0, 2.0, 3.0), 2.0), [[1, 2, 3], [4, 2, 3], [1, 4, 3], [1, 2, 2]], [-2, 1, 0, -1]),
        (shapes.sphere, ((0.0, 0.0), 1.0), [[0, 0], [3, 4], [0.6, 0.8]], [-1, 4, 0]),
        (
            shapes.box,
            ((0.0, 0.0, 0.0), (1.0, 2.0, 3.0)),
            [[0, 0, 0], [2, 0, 0], [2, 3, 0], [2, 3, 4], [0.5, 0, 0], [1, 0.5, 0], [0, -1.5, 0]],
            [-1, 1, np.sqrt(2), np.sqrt(3), -0.5, 0, -0.5],
        ),
        (
            shapes.box,
            ((1.0, 1.0), (1.0, 0.5)),
            [[1, 1], [3, 1], [3, 2.5], [1.5, 1.25]],
            [-0.5, 1, np.sqrt(2), -0.25],
        ),
        (
            shapes.capsule,
            ((0.0, 0.0, 0.0), (2.0, 0.0, 0.0), 0.5),
            [[1, 0, 0], [1, 1, 0], [-1, 0, 0], [3, 0, 1], [0, 0, 0], [2, 0.5, 0]],
            [-0.5, 0.5, 0.5, np.sqrt(2) - 0.5, -0.5, 0],
        ),
        (
            shapes.capsule,
            ((0.0, 0.0), (0.0, 2.0), 0.25),
            [[0, 1], [1, 1], [0, 3], [0.25, 0.5]],
            [-0.25, 0.75, 0.75, 0],
        ),
        (shapes.capsule, ((1.0, 1.0), (1.0, 1.0), 0.5), [[1, 1], [1, 3]], [-0.5, 1.5]),
        (
            shapes.torus,
            ((0.0, 0.0, 0.0), 2.0, 0.5),
            [[2, 0, 0], [0, 0, 0], [3, 0, 0], [0, 0, 1], [0, 2, 0.5], [0, -2.5, 0]],
            [-0.5, 1.5, 0.5, np.sqrt(5) - 0.5, 0, 0],
        ),
        (
            shapes.cylinder,
            ((0.0, 0.0, 0.0), 1.0, 2.0),
            [[0, 0, 0], [0, 0, 3], [2, 0, 3], [0.5, 0, 1.9], [1, 0, 0]],
            [-1, 1, np.sqrt(2), -0.1, 0],
        ),
        (shapes.plane, ((0.0, 1.0, 0.0), (0.0, 2.0, 0.0)), [[3, 4, 5], [0, 1, 7], [1, -1, 0]], [3, 0, -2]),
        (shapes.plane, ((0.0, 0.0), (1.0, 1.0)), [[1, 1], [1, -1], [-1, -1]], [np.sqrt(2), 0, -np.sqrt(2)]),
        (shapes.ground, (0.3,), [[0.5, 0.1], [7.0, 0.3], [0.0, 1.3]], [-0.2, 0, 1.0]),
        (shapes.ground, (-1.0, 2), [[0.0, 5.0, -3.0], [0.0, -5.0, 1.0]], [-2.0, 2.0]),
    ],
)
def test_primitive_distances_at_known_points(fn, args, points, expected):
    np.testing.assert_allclose(fn(_pts(points), *args), expected, atol=1e-12)


def _nearest_sample_distance(x, samples):
    """Distance from each point to its nearest surface sample (an upper bound, close for dense samples)."""
    return cKDTree(samples).query(x)[0]


def _torus_samples(rr, r, n=400, m=200):
    u, v = np.meshgrid(
        np.linspace(0, 2 * np.pi, n, endpoint=False), np.linspace(0, 2 * np.pi, m, endpoint=False)
    )
    u, v = u.ravel(), v.ravel()
    return np.stack([(rr + r * np.cos(v)) * np.cos(u), (rr + r * np.cos(v)) * np.sin(u), r * np.sin(v)], -1)


def _capsule_samples(a, b, r, n=60000):
    # the side: circles of radius r about the segment; the ends: outward hemispheres about a and b
    ab = b - a
    e1 = np.cross(ab, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(ab, e1) / np.linalg.norm(ab)
    t, th = RNG.uniform(0, 1, n), RNG.uniform(0, 2 * np.pi, n)
    side = a + t[:, None] * ab + r * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2)
    d = RNG.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ends = np.concatenate([a + r * d[d @ ab <= 0], b + r * d[d @ ab >= 0]])
    return np.concatenate([side, ends])


def _box_samples(h, n=60):
    faces = []
    g = np.linspace(-1, 1, n)
    u, v = np.meshgrid(g, g)
    u, v = u.ravel(), v.ravel()
    for a in range(3):
        b, c = [k for k in range(3) if k != a]
        for s in (-1, 1):
            p = np.zeros((u.size, 3))
            p[:, a] = s * h[a]
            p[:, b] = u * h[b]
            p[:, c] = v * h[c]
            faces.append(p)
    return np.concatenate(faces)


def _cylinder_samples(r, hh, n=300, m=80):
    u = np.linspace(0, 2 * np.pi, n, endpoint=False)
    z = np.linspace(-hh, hh, m)
    uu, zz = np.meshgrid(u, z)
    side = np.stack([r * np.cos(uu.ravel()), r * np.sin(uu.ravel()), zz.ravel()], -1)
    rho = np.sqrt(RNG.uniform(0, 1, 20000)) * r
    t = RNG.uniform(0, 2 * np.pi, 20000)
    caps = [np.stack([rho * np.cos(t), rho * np.sin(t), np.full_like(t, s * hh)], -1) for s in (-1, 1)]
    return np.concatenate([side, *caps])


@pytest.mark.parametrize("name", ["torus", "capsule", "box", "cylinder"])
def test_primitives_match_brute_force_distance_and_membership(name):
    """|phi| equals the distance to a dense sampling of the surface, and the sign follows the
    shape's definition as a set of points."""
    x = RNG.uniform(-2.5, 2.5, (400, 3))
    if name == "torus":
        phi = shapes.torus(jnp.asarray(x), (0.0, 0.0, 0.0), 1.4, 0.5)
        samples = _torus_samples(1.4, 0.5)
        # inside: within 0.5 of the core circle, itself sampled
        u = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
        core = np.stack([1.4 * np.cos(u), 1.4 * np.sin(u), 0 * u], -1)
        inside = _nearest_sample_distance(x, core) < 0.5
        tol = 0.02
    elif name == "capsule":
        a, b = np.array([-1.0, -0.5, 0.2]), np.array([1.2, 0.8, -0.3])
        phi = shapes.capsule(jnp.asarray(x), a, b, 0.6)
        samples = _capsule_samples(a, b, 0.6)
        seg = a + np.linspace(0, 1, 4000)[:, None] * (b - a)
        inside = _nearest_sample_distance(x, seg) < 0.6
        tol = 0.03
    elif name == "box":
        h = np.array([1.0, 0.6, 1.5])
        phi = shapes.box(jnp.asarray(x), (0.0, 0.0, 0.0), h)
        samples = _box_samples(h)
        inside = np.all(np.abs(x) < h, axis=1)
        tol = 0.03
    else:
        phi = shapes.cylinder(jnp.asarray(x), (0.0, 0.0, 0.0), 0.9, 1.2)
        samples = _cylinder_samples(0.9, 1.2)
        inside = (np.linalg.norm(x[:, :2], axis=1) < 0.9) & (np.abs(x[:, 2]) < 1.2)
        tol = 0.04
    phi = np.asarray(phi)
    brute = _nearest_sample_distance(x, samples)
    assert np.all(np.abs(phi) <= brute + 1e-9)  # samples lie on the surface: never nearer than phi says
    np.testing.assert_allclose(np.abs(phi), brute, atol=tol)
    clear = np.abs(phi) > 0.05  # away from the surface the sign is not in doubt
    np.testing.assert_array_equal((phi < 0)[clear], inside[clear])


@pytest.mark.parametrize(
    "fn, args, ndim",
    [
        (shapes.sphere, ((0.1, -0.2, 0.3), 1.1), 3),
        (shapes.box, ((0.0, 0.0, 0.0), (1.0, 0.7, 1.3)), 3),
        (shapes.box, ((0.0, 0.0), (1.0, 0.7)), 2),
        (shapes.capsule, ((-1.0, 0.0, 0.5), (1.0, 0.3, -0.5), 0.4), 3),
        (shapes.capsule, ((-1.0, 0.0), (1.0, 0.3), 0.4), 2),
        (shapes.torus, ((0.0, 0.0, 0.1), 1.2, 0.4), 3),
        (shapes.cylinder, ((0.0, 0.0, 0.0), 0.8, 1.0), 3),
        (shapes.plane, ((0.0, 0.3, 0.0), (0.2, 1.0, -0.4)), 3),
    ],
)
def test_exact_distances_have_unit_gradient_and_are_jittable(fn, args, ndim):
    x = jnp.asarray(RNG.uniform(-2, 2, (300, ndim)))
    f = jax.jit(lambda p: fn(p, *args))
    grad = jax.vmap(jax.grad(lambda p: f(p[None])[0]))(x)
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0, atol=1e-10)
    # and by central differences, away from the medial axis (where the two would differ)
    eps = 1e-6
    fd = np.stack(
        [(f(x + eps * jnp.eye(ndim)[a]) - f(x - eps * jnp.eye(ndim)[a])) / (2 * eps) for a in range(ndim)], -1
    )
    smooth = np.linalg.norm(fd - grad, axis=1) < 1e-4
    assert smooth.mean() > 0.9
    np.testing.assert_allclose(np.linalg.norm(fd[smooth], axis=1), 1.0, atol=1e-6)


def test_gradients_are_finite_where_a_distance_to_a_point_or_axis_vanishes():
    centre = jnp.zeros(3)
    g_sphere = jax.grad(lambda p: shapes.sphere(p[None], (0.0, 0.0, 0.0), 1.0)[0])(centre)
    g_box = jax.grad(lambda p: shapes.box(p[None], (0.0, 0.0, 0.0), (1.0, 1.0, 2.0))[0])(
        jnp.array([0.0, 0.3, 0.0])
    )
    g_cyl = jax.grad(lambda p: shapes.cylinder(p[None], (0.0, 0.0, 0.0), 1.0, 5.0)[0])(centre)
    g_torus = jax.grad(lambda p: shapes.torus(p[None], (0.0, 0.0, 0.0), 1.0, 0.3)[0])(
        jnp.array([1.0, 0.0, 0.0])
    )
    g_radius = jax.grad(lambda r: shapes.sphere(jnp.ones((1, 3)), (0.0, 0.0, 0.0), r)[0])(1.0)
    for g in (g_sphere, g_box, g_cyl, g_torus):
        assert np.all(np.isfinite(g))
    assert g_radius == -1.0


def test_3d_only_primitives_reject_2d_points():
    with pytest.raises(ValueError, match="torus is 3D only"):
        shapes.torus(jnp.zeros((4, 2)), (0.0, 0.0), 1.0, 0.5)
    with pytest.raises(ValueError, match="cylinder is 3D only"):
        shapes.cylinder(jnp.zeros((4, 2)), (0.0, 0.0), 1.0, 0.5)
    with pytest.raises(ValueError, match="up_axis"):
        shapes.ground(jnp.zeros((4, 2)), 0.0, up_axis=2)


# ---------------------------------------------------------------------------------------------
# CSG.


def test_csg_pointwise_identities():
    x = jnp.asarray(RNG.uniform(-2, 2, (500, 3)))
    a = shapes.sphere(x, (0.3, 0.0, 0.0), 1.0)
    b = shapes.box(x, (-0.4, 0.2, 0.0), (0.8, 0.5, 0.6))
    c = shapes.torus(x, (0.0, 0.0, 0.0), 1.2, 0.3)
    np.testing.assert_array_equal(shapes.union(a, b), np.minimum(a, b))
    np.testing.assert_array_equal(shapes.intersection(a, b), np.maximum(a, b))
    np.testing.assert_array_equal(shapes.union(a, b, c), np.minimum(np.minimum(a, b), c))
    np.testing.assert_array_equal(shapes.intersection(a, b, c), np.maximum(np.maximum(a, b), c))
    np.testing.assert_array_equal(shapes.difference(a, b), shapes.intersection(a, -b))
    np.testing.assert_array_equal(-shapes.union(a, b), shapes.intersection(-a, -b))  # De Morgan
    # membership: a point is in a - b iff it is in a and not in b
    d = np.asarray(shapes.difference(a, b))
    clear = (np.abs(a) > 1e-9) & (np.abs(b) > 1e-9)
    np.testing.assert_array_equal((d < 0)[clear], ((a < 0) & ~(b < 0))[clear])
    # union of exact distances is exact outside: equal to the distance to the nearer solid
    assert np.all(np.asarray(shapes.union(a, b)) == np.minimum(a, b))


def test_smooth_union_equals_union_away_from_the_blend_and_lies_below_it_within():
    k = 0.3
    x = jnp.asarray(RNG.uniform(-2, 2, (4000, 2)))
    a = shapes.sphere(x, (-0.5, 0.0), 0.6)
    b = shapes.sphere(x, (0.5, 0.1), 0.5)
    s = np.asarray(shapes.smooth_union(a, b, k))
    m = np.minimum(a, b)
    away = np.abs(a - b) >= k
    within = ~away
    assert away.any() and within.any()
    np.testing.assert_allclose(s[away], m[away], atol=1e-15)
    assert np.all(s[within] <= m[within])
    assert np.all(s[within] >= m[within] - k / 4 - 1e-15)
    # the deepest point of the blend, a == b, sits a quarter of the radius below
    np.testing.assert_allclose(shapes.smooth_union(jnp.array(0.2), jnp.array(0.2), k), 0.2 - k / 4)
    # C1: the derivative in a falls continuously from 1 (a wins) to 0 (b wins) across the blend
    da = jax.vmap(jax.grad(lambda t: shapes.smooth_union(t, jnp.array(0.0), k)))(jnp.linspace(-0.5, 0.5, 101))
    assert np.all(np.diff(np.asarray(da)) <= 1e-12) and da[0] == 1.0 and da[-1] == 0.0
    assert np.max(np.abs(np.diff(np.asarray(da)))) < 0.05


# ---------------------------------------------------------------------------------------------
# Obstacles keep working on the shared rotation.


def test_shapes_rotation_matrix_is_the_frames_and_obstacles_rotate_with_it():
    assert shapes.rotation_matrix is frame.rotation_matrix
    r = np.asarray(shapes.rotation_matrix(jnp.array([0.3, -0.2, 0.5]), 3))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    ob = shapes.Obstacle("box", (1.0, 2.0, 0.0), (1.0, 0.5, 0.5), angular_velocity=(0.0, 0.0, np.pi / 2))
    # after t = 1 the box has turned a quarter about z: its long axis lies along y
    x = jnp.array([[1.0, 3.0, 0.0], [2.0, 2.0, 0.0]])
    np.testing.assert_allclose(ob.signed_distance(x, 1.0), [0.0, 0.5], atol=1e-12)
    ob2 = shapes.Obstacle("sphere", (0.0, 0.0), (0.5,), velocity=(1.0, 0.0), angular_velocity=1.0)
    np.testing.assert_allclose(ob2.signed_distance(jnp.array([[2.0, 0.0]]), 1.0), [0.5], atol=1e-12)


def test_still_obstacles_do_not_depend_on_time_and_match_a_full_turn():
    """A still obstacle takes the time-free path (so a rollout can hoist its fields); it must agree
    with the general path, here a box that has turned a whole revolution about z at t = 1."""
    still = shapes.Obstacle("box", (0.2, -0.1, 0.3), (0.5, 0.3, 0.2))
    turned = shapes.Obstacle("box", (0.2, -0.1, 0.3), (0.5, 0.3, 0.2), angular_velocity=(0.0, 0.0, 2 * np.pi))
    assert not still.moving and turned.moving
    x = jax.random.uniform(jax.random.PRNGKey(3), (50, 3), minval=-1.0, maxval=1.0)
    d0 = still.signed_distance(x, 0.0)
    np.testing.assert_array_equal(still.signed_distance(x, 7.5), d0)
    np.testing.assert_allclose(turned.signed_distance(x, 1.0), d0, atol=1e-12)
    np.testing.assert_allclose(d0, shapes.box(x - jnp.array([0.2, -0.1, 0.3]), jnp.zeros(3), (0.5, 0.3, 0.2)))
    np.testing.assert_array_equal(still.velocity_at(x, 2.0), np.zeros((50, 3)))
    # nothing the jaxpr computes reads t
    jaxpr = jax.make_jaxpr(lambda t: still.signed_distance(x, t))(1.0).jaxpr
    assert not any(jaxpr.invars[0] in e.invars for e in jaxpr.eqns)


# ---------------------------------------------------------------------------------------------
# Density fields.


def test_constant_and_function_densities():
    g = Grid((4, 6, 5), 0.5, origin=(1.0, 0.0, -1.0))
    np.testing.assert_array_equal(density.constant(g, 2500.0), np.full(g.shape, 2500.0))
    rho = density.from_function(g, lambda x: 1000.0 + 10.0 * x[..., 2])
    z = -1.0 + (np.arange(5) + 0.5) * 0.5
    np.testing.assert_allclose(rho, np.broadcast_to(1000.0 + 10.0 * z, g.shape))
    np.testing.assert_array_equal(density.from_function(g, lambda x: 3.0), np.full(g.shape, 3.0))
    with pytest.raises(ValueError, match=r"fn returned shape \(3,\)"):
        density.from_function(g, lambda x: jnp.ones(3))
    with pytest.raises(ValueError, match="rho must be finite and non-negative"):
        density.constant(g, -1.0)


def test_strata_assign_each_layer_its_density():
    g = Grid((3, 10), (1.0, 0.1), origin=(0.0, -0.5))  # y centres -0.45, -0.35, ..., 0.45
    rho = np.asarray(density.strata(g, 1, [-0.2, 0.1, 0.3], [3000.0, 2500.0, 2000.0, 1500.0]))
    y = -0.5 + (np.arange(10) + 0.5) * 0.1
    expected = np.select([y < -0.2, y < 0.1, y < 0.3], [3000.0, 2500.0, 2000.0], 1500.0)
    for i in range(3):
        np.testing.assert_array_equal(rho[i], expected)
    assert set(expected) == {3000.0, 2500.0, 2000.0, 1500.0}  # every layer holds cells
    # one boundary on a cell centre: the centre joins the upper layer
    on = density.strata(g, 1, [0.05], [1.0, 2.0])
    assert on[0, 5] == 2.0 and on[0, 4] == 1.0
    # differentiable in the densities: d(total mass)/d(rho_k) is the layer's volume
    mass = jax.grad(lambda d: jnp.sum(density.strata(g, 1, [-0.2, 0.1, 0.3], d)) * g.cell_volume)
    counts = np.array([np.sum(expected == v) for v in (3000.0, 2500.0, 2000.0, 1500.0)]) * 3
    np.testing.assert_allclose(mass(jnp.array([3.0, 2.5, 2.0, 1.5])), counts * g.cell_volume)


def test_strata_reject_bad_layers():
    g = Grid((4, 4), 1.0)
    with pytest.raises(ValueError, match="need 3 densities"):
        density.strata(g, 0, [1.0, 2.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="increasing"):
        density.strata(g, 0, [2.0, 1.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="axis must be one of 0..1"):
        density.strata(g, 2, [1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="non-negative"):
        density.strata(g, 0, [1.0], [1.0, -2.0])


def test_density_from_files(tmp_path):
    g = Grid((3, 4, 2), 1.0)
    rho = RNG.uniform(1000, 3000, g.shape)
    np.save(tmp_path / "rho.npy", rho)
    np.testing.assert_array_equal(density.from_file(tmp_path / "rho.npy", g), rho)
    np.savez(tmp_path / "one.npz", anything=rho)
    np.testing.assert_array_equal(density.from_file(tmp_path / "one.npz", g), rho)
    np.savez(tmp_path / "named.npz", density=rho, porosity=rho * 0)
    np.testing.assert_array_equal(density.from_file(str(tmp_path / "named.npz"), g), rho)


def test_density_file_errors_name_the_file_and_shapes(tmp_path):
    g = Grid((3, 4, 2), 1.0)
    path = tmp_path / "wrong.npy"
    np.save(path, np.ones((4, 3, 2)))
    with pytest.raises(ValueError, match=r"wrong\.npy.*shape \(4, 3, 2\).*\(3, 4, 2\)"):
        density.from_file(path, g)
    bad = np.ones(g.shape)
    bad[0, 0, 0] = -1.0
    bad[1, 0, 0] = np.nan
    np.save(tmp_path / "bad.npy", bad)
    with pytest.raises(ValueError, match=r"bad\.npy.*1 non-finite and 1 negative"):
        density.from_file(tmp_path / "bad.npy", g)
    np.savez(tmp_path / "two.npz", a=bad, b=bad)
    with pytest.raises(ValueError, match=r"two\.npz.*'density'"):
        density.from_file(tmp_path / "two.npz", g)
    with pytest.raises(ValueError, match=r"no such file .*missing\.npy"):
        density.from_file(tmp_path / "missing.npy", g)
    (tmp_path / "junk.npy").write_bytes(b"not an array")
    with pytest.raises(ValueError, match=r"cannot read .*junk\.npy"):
        density.from_file(tmp_path / "junk.npy", g)
    with pytest.raises(ValueError, match=r"rho\.txt.*\.npy or \.npz"):
        density.from_file(tmp_path / "rho.txt", g)


def test_public_functions_have_docstrings():
    missing = []
    for mod in (jaxerode._shapes, jaxerode._density):
        for name, obj in vars(mod).items():
            if name.startswith("_") or not (inspect.isfunction(obj) or inspect.isclass(obj)):
                continue
            if obj.__module__ == mod.__name__ and not (obj.__doc__ or "").strip():
                missing.append(f"{mod.__name__}.{name}")
    assert not missing, missing
