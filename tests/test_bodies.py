"""Solid bodies: stacked storage, frames, sampling between grids, and mass properties (equations
3-5) against trimesh's mass_properties and the analytic values."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxerode import bodies as B
from jaxerode._frame import Frame

N = 64
H = 2.0 / N
ORIGIN = np.array([-1.0, -1.0, -1.0])


@functools.cache
def _points():
    c = (np.arange(N) + 0.5) * H - 1.0
    return np.stack(np.meshgrid(c, c, c, indexing="ij"), -1)


def _box(x, half):
    d = np.abs(x) - half
    return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)


def _torus(x, major, minor):
    q = np.stack([np.linalg.norm(x[..., :2], axis=-1) - major, x[..., 2]], -1)
    return np.linalg.norm(q, axis=-1) - minor


# signed distance on the body grid, the same shape as a trimesh mesh, and its analytic properties
# (volume, principal moments per unit density)
def _sphere():
    r = 0.7
    v = 4 / 3 * math.pi * r**3
    return np.linalg.norm(_points(), axis=-1) - r, trimesh.creation.icosphere(6, r), v, [0.4 * v * r**2] * 3


def _box_case():
    a, b, c = 1.2, 0.8, 0.6
    v = a * b * c
    moments = sorted([v / 12 * (b * b + c * c), v / 12 * (a * a + c * c), v / 12 * (a * a + b * b)])
    return _box(_points(), np.array([a, b, c]) / 2), trimesh.creation.box((a, b, c)), v, moments


def _torus_case():
    big, small = 0.55, 0.25
    v = 2 * math.pi**2 * big * small**2
    axial = v * (big**2 + 0.75 * small**2)
    side = v * (0.5 * big**2 + 0.625 * small**2)
    mesh = trimesh.creation.torus(big, small, major_sections=256, minor_sections=128)
    return _torus(_points(), big, small), mesh, v, sorted([side, side, axial])


CASES = {"sphere": _sphere, "box": _box_case, "torus": _torus_case}
FRAME = {"translation": [0.3, -0.2, 1.0], "rotation": [0.3, 0.5, -0.2], "scale": 1.5}


@functools.cache
def _properties(method):
    return jax.jit(lambda b: B.mass_properties(b, method))


@pytest.mark.parametrize("moved", [False, True], ids=["at-rest", "rotated-translated-scaled"])
@pytest.mark.parametrize("name", sorted(CASES))
def test_mass_properties_match_trimesh_and_analytic(name, moved):
    """Smoothed variant: volume and principal moments within 1% of trimesh and of the analytic
    values, centre of mass within a tenth of a cell; through a rotated, translated, scaled frame."""
    phi, mesh, volume, moments = CASES[name]()
    rho = 2.0
    frame = Frame.make(3, **FRAME) if moved else None
    s = FRAME["scale"] if moved else 1.0
    bodies, i = B.add_body(B.empty(2, (N, N, N)), phi, H, ORIGIN, frame=frame, density=rho)
    mesh = mesh.copy()
    if moved:
        t = np.eye(4)
        t[:3, :3] = np.asarray(frame.rotation) * s
        t[:3, 3] = np.asarray(frame.translation)
        mesh.apply_transform(t)
    mesh.density = rho
    ref = mesh.mass_properties
    p = _properties("smooth")(bodies)
    assert abs(float(p.volume[i]) / ref["volume"] - 1) < 0.01
    assert abs(float(p.volume[i]) / (volume * s**3) - 1) < 0.01
    assert abs(float(p.mass[i]) / (rho * volume * s**3) - 1) < 0.01
    ours = np.sort(np.linalg.eigvalsh(np.asarray(p.inertia[i])))
    np.testing.assert_allclose(ours, np.sort(np.linalg.eigvalsh(ref["inertia"])), rtol=0.01)
    np.testing.assert_allclose(ours, rho * np.asarray(moments) * s**5, rtol=0.01)
    assert np.linalg.norm(np.asarray(p.centre[i]) - ref["center_mass"]) < 0.1 * H * s
    # the empty slot reports nothing
    assert float(p.mass[1 - i]) == 0.0


def test_count_variant_is_the_papers_cell_count():
    """method='count' is the paper's sum over cells with phi < 0: exactly the cell count times the
    cell volume, and within a few percent of the true volume at 64^3."""
    phi, _, volume, _ = _sphere()
    bodies, i = B.add_body(B.empty(1, (N, N, N)), phi, H, ORIGIN)
    p = _properties("count")(bodies)
    assert float(p.volume[i]) == pytest.approx(np.sum(phi < 0) * H**3, rel=1e-12)
    assert abs(float(p.volume[i]) / volume - 1) < 0.02


def test_inhomogeneous_density_shifts_centre_of_mass():
    """A box, denser in its upper half: the centre of mass moves up by the analytic amount."""
    phi, _, _, _ = _box_case()
    x = _points()
    rho = np.where(x[..., 2] > 0, 3.0, 1.0)
    bodies, i = B.add_body(B.empty(1, (N, N, N)), phi, H, ORIGIN, density=rho)
    p = _properties("smooth")(bodies)
    c = 0.3  # half height; halves at z = +c/2 (mass 3) and -c/2 (mass 1)
    expected = (3 * c / 2 - c / 2) / 4
    assert float(p.centre[i, 2]) == pytest.approx(expected, abs=0.1 * H)
    assert float(p.mass[i]) == pytest.approx(1.2 * 0.8 * 0.6 * 2.0, rel=0.01)


def test_mass_properties_2d_disc():
    """2D: area and polar moment of a disc, pi r^2 and pi r^4 / 2 per unit density."""
    n, h, r = 64, 2.0 / 64, 0.6
    c = (np.arange(n) + 0.5) * h - 1.0
    x = np.stack(np.meshgrid(c, c, indexing="ij"), -1)
    phi = np.linalg.norm(x - [0.05, -0.1], axis=-1) - r
    bodies, i = B.add_body(B.empty(1, (n, n)), phi, h, [-1.0, -1.0], frame=Frame.make(2, [2.0, 1.0], 0.7))
    p = B.mass_properties(bodies)
    assert float(p.volume[i]) == pytest.approx(math.pi * r * r, rel=0.005)
    assert float(p.inertia[i, 0, 0]) == pytest.approx(math.pi * r**4 / 2, rel=0.01)
    rot = np.array([[math.cos(0.7), -math.sin(0.7)], [math.sin(0.7), math.cos(0.7)]])
    np.testing.assert_allclose(p.centre[i], rot @ [0.05, -0.1] + [2.0, 1.0], atol=0.1 * h)


def test_smooth_mass_properties_are_differentiable():
    """d volume / d (uniform outward shift of phi) is minus the surface area (float64 FD check)."""
    phi, _, _, _ = _sphere()
    bodies, _ = B.add_body(B.empty(1, (N, N, N)), phi, H, ORIGIN)

    def volume(shift):
        b = B.Bodies(**{**vars(bodies), "phi": bodies.phi - shift})
        return B.mass_properties(b).volume[0]

    g = jax.grad(volume)(0.0)
    fd = (volume(1e-5) - volume(-1e-5)) / 2e-5
    assert float(g) == pytest.approx(float(fd), rel=1e-6)
    assert float(g) == pytest.approx(4 * math.pi * 0.7**2, rel=0.01)


def test_sampling_through_frames():
    """A body field sampled at world points equals the analytic field there (linear data are
    interpolated exactly), phi is extended past the grid as a distance, and a fluid field sampled at
    body cells is the field at their world positions."""
    n, h = 16, 0.1
    c = (np.arange(n) + 0.5) * h
    x = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1)
    a = np.array([0.3, -0.2, 0.5])
    linear = x @ a + 1.0
    frame = Frame.make(3, [1.0, 2.0, -1.0], [0.2, -0.4, 0.3], 2.0)
    bodies, i = B.add_body(B.empty(3, (n, n, n)), x[..., 0] - 0.8, h, frame=frame, density=linear)
    local = np.random.default_rng(0).uniform(0.1, 1.5, (50, 3))
    world = frame.to_world(jnp.asarray(local))
    rho = B.sample(bodies, world, "density")
    np.testing.assert_allclose(rho[i], local @ a + 1.0, atol=1e-12)
    phi = B.sample(bodies, world, "phi")
    np.testing.assert_allclose(phi[i], 2.0 * (local[:, 0] - 0.8), atol=1e-12)  # world units
    assert np.all(np.asarray(phi[1:]) == B.FAR)  # empty slots
    # beyond the grid's upper x end the distance keeps growing
    far = frame.to_world(jnp.array([[3.0, 0.8, 0.8]]))
    assert float(B.sample(bodies, far)[i, 0]) == pytest.approx(2.0 * (3.0 - 0.8), rel=1e-9)
    # a fluid field that is linear in world coordinates, sampled at the body cells
    fluid_h, fluid_o = np.array([0.25, 0.25, 0.25]), np.array([-2.0, -1.0, -4.0])
    fc = [fluid_o[k] + (np.arange(40) + 0.5) * fluid_h[k] for k in range(3)]
    fx = np.stack(np.meshgrid(*fc, indexing="ij"), -1)
    b = np.array([0.1, 0.2, -0.3])
    got = B.sample_fluid(jnp.asarray(fx @ b), fluid_o, fluid_h, bodies)
    np.testing.assert_allclose(got[i], np.asarray(bodies.world_points()[i]) @ b, atol=1e-12)


def test_rigid_velocity_is_equation_6():
    bodies, i = B.add_body(
        B.empty(1, (8, 8, 8)),
        np.ones((8, 8, 8)),
        0.1,
        frame=Frame.make(3, [1.0, 0.0, 0.0]),
        velocity=[0.5, 0.0, 0.0],
        angular_velocity=[0.0, 0.0, 2.0],
    )
    v = B.rigid_velocity(bodies, jnp.array([[1.0, 1.0, 0.0]]))
    np.testing.assert_allclose(v[i, 0], [0.5 - 2.0, 0.0, 0.0])


def test_capacity_grows_and_slots_are_reused():
    """Adding past capacity doubles it (existing bodies kept); removing frees a slot for reuse."""
    phi = np.linalg.norm(_points()[::8, ::8, ::8], axis=-1) - 0.5
    b = B.empty(1, phi.shape)
    b, i0 = B.add_body(b, phi, 0.25)
    b, i1 = B.add_body(b, phi + 0.1, 0.25)
    assert (i0, i1, b.capacity) == (0, 1, 2)
    np.testing.assert_allclose(b.phi[0], phi)
    b = B.remove_body(b, 0)
    b, i2 = B.add_body(b, phi - 0.1, 0.25)
    assert i2 == 0 and b.capacity == 2 and bool(b.active.all())


def test_smaller_body_is_padded_as_a_distance():
    phi = np.linalg.norm(_points()[::8, ::8, ::8], axis=-1) - 0.5  # 8^3
    b, i = B.add_body(B.empty(1, (10, 8, 8)), phi, 0.25)
    np.testing.assert_allclose(b.phi[i, 8:, 3, 3], phi[7, 3, 3] + 0.25 * np.arange(1, 3))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"spacing": -1.0}, "spacing"),
        ({"phi": np.full((4, 4, 4), np.nan)}, "NaN"),
        ({"density": -2.0}, "density"),
        ({"phi": np.zeros((12, 4, 4))}, "does not fit"),
        ({"velocity": [1.0, 2.0]}, "velocity"),
    ],
)
def test_add_body_rejects_bad_input(kwargs, match):
    args = {"phi": np.ones((4, 4, 4)), "spacing": 0.1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        B.add_body(B.empty(1, (8, 8, 8)), **args)


def test_mass_properties_of_a_loaded_mesh(tmp_path):
    """A mesh written to STL, loaded back, turned into a signed distance on a 64^3 body grid:
    volume and principal moments within 1% of trimesh's, centre of mass within a tenth of a cell."""
    from jaxerode import meshes
    from jaxerode._grid import Grid

    mesh = trimesh.creation.capsule(height=0.8, radius=0.35, count=[64, 64])
    mesh.apply_transform(trimesh.transformations.rotation_matrix(0.4, [1.0, 1.0, 0.0]))
    mesh.apply_translation([0.05, -0.03, 0.02])
    path = tmp_path / "capsule.stl"
    mesh.export(path)
    loaded = meshes.load_mesh(str(path))
    phi = meshes.mesh_to_sdf(loaded, Grid((N, N, N), H, tuple(ORIGIN)))
    bodies, i = B.add_body(B.empty(1, (N, N, N)), phi, H, ORIGIN)
    p = _properties("smooth")(bodies)
    ref = loaded.mass_properties
    assert abs(float(p.volume[i]) / ref["volume"] - 1) < 0.01
    ours = np.sort(np.linalg.eigvalsh(np.asarray(p.inertia[i])))
    np.testing.assert_allclose(ours, np.sort(np.linalg.eigvalsh(ref["inertia"])), rtol=0.01)
    assert np.linalg.norm(np.asarray(p.centre[i]) - ref["center_mass"]) < 0.1 * H
