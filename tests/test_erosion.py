"""Erosion (paper 5.1, equations 7-9) coupled to the fluid step."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxerode as je
from gradcheck import assert_matches_central_differences
from jaxerode import bodies as B
from jaxerode._phenomena import erosion as E

N = 32  # fluid cells per axis on the unit square
NBX, NBY = 48, 24  # body grid: x in [-0.25, 1.25], y in [0, 0.75]
HB = 1.5 / NBX
Y0 = 0.3  # initial surface height of the slab
U = 0.5  # uniform flow speed


@functools.cache
def _slab_problem(shear="tangential", smooth=0.0):
    g = je.Grid((N, N), 1.0 / N, periodic=(True, False))
    sides = ((je.Side("periodic"), je.Side("periodic")), (je.Side(slip=True), je.Side(slip=True)))
    cfg = je.Config(
        g,
        sides,
        bodies=B.BodySettings(capacity=1, shape=(NBX, NBY), reinit_every=0),
        erosion=E.ErosionConfig(shear=shear, smooth=smooth),
        advection="semi_lagrangian",
    )
    c = [(np.arange(n) + 0.5) * HB for n in (NBX, NBY)]
    x = np.stack(np.meshgrid(*c, indexing="ij"), -1)
    phi = x[..., 1] - Y0
    bodies, _ = B.add_body(B.empty(1, (NBX, NBY)), phi, HB, [-0.25, 0.0])
    u = (jnp.full(g.face_shape(0), U), jnp.zeros(g.face_shape(1)))
    state = je.make_state(cfg, u=u, dt=0.02, bodies=bodies)
    local_x = x[..., 0] - 0.25
    run = jax.jit(lambda s, p: je.rollout(s, p, cfg, 25))
    return cfg, state, local_x, run


def _surface_height(bodies, column):
    """Zero crossing of phi along y in body column ``column`` (linear interpolation)."""
    phi = np.asarray(bodies.phi[0, column])
    j = int(np.argmax(phi > 0))
    return (j - 1 + 0.5 + phi[j - 1] / (phi[j - 1] - phi[j])) * HB


@pytest.mark.parametrize("tau_c", [0.0, 1.0])
def test_recession_speed_matches_partheniades(tau_c):
    """A flat slab under a uniform flow U: the shear rate of equation (9) is U / l with l one fluid
    cell, so the surface recedes at k (K (U / l)^m - tau_c)^a (7-8) everywhere, within 3%; a region
    whose critical stress is above the stress (a protected part of the map) does not move at all."""
    cfg, state, local_x, run = _slab_problem()
    K, m, a = 0.4, 0.5, 1.0
    tau = K * (U / cfg.grid.min_spacing) ** m  # 1.6
    # recede about 0.4 body cells, well under half a fluid cell, so that the flow sampled at l above
    # the surface is still the undisturbed uniform flow
    k = 0.024 / (tau - tau_c)
    tc = np.where(local_x < 0.4, 100.0, tau_c)  # protected strip x < 0.4
    params = je.make_params(cfg, erosion={"k": k, "tau_c": tc[None], "K": K, "m": m, "a": a})
    out = run(state, params)
    t = 25 * 0.02
    expected = k * max(tau - tau_c, 0.0) ** a
    for column in (30, 36, 42):  # x = 0.69, 0.94, 1.19 (world, past the protected strip)
        receded = Y0 - _surface_height(out.bodies, column)
        assert receded == pytest.approx(expected * t, rel=0.03)
    for column in (5, 15):  # inside the protected strip
        assert abs(Y0 - _surface_height(out.bodies, column)) < 1e-9
    assert np.all(np.asarray(out.nan_step) == -1)


def test_no_erosion_below_critical_stress():
    """tau < tau_c everywhere: the level set does not change at all."""
    cfg, state, _, run = _slab_problem()
    params = je.make_params(cfg, erosion={"k": 0.02, "tau_c": 5.0, "K": 0.4})
    out = run(state, params)
    np.testing.assert_array_equal(out.bodies.phi, state.bodies.phi)


def test_full_relative_velocity_sees_the_normal_part():
    """shear='full' adds the normal part of v_rel, 'tangential' ignores it (a flow into the wall)."""
    g = je.Grid((N, N), 1.0 / N, periodic=(True, False))
    bodies = _slab_problem()[1].bodies
    u = (jnp.zeros(g.face_shape(0)), jnp.full(g.face_shape(1), -0.3))
    bcs = ((je.Side("periodic"), je.Side("periodic")), (je.Side("open"), je.Side("open")))
    p = E.make_params(1, (NBX, NBY), k=1.0, K=1.0, m=1.0)
    tau_t = E.shear_stress(bodies, u, g, bcs, p, E.ErosionConfig("tangential"))
    tau_f = E.shear_stress(bodies, u, g, bcs, p, E.ErosionConfig("full"))
    near = np.abs(np.asarray(bodies.phi[0])) < HB
    assert float(jnp.max(tau_t[0][near])) < 1e-6
    np.testing.assert_allclose(tau_f[0][near], 0.3 * N, rtol=1e-6)


def test_gradients_wrt_erosion_constants():
    """d(loss)/d(k, tau_c, K, body_speed) through 10 coupled steps of flow, erosion (smoothed kink)
    and surface motion, reverse and forward mode against float64 central differences (relative
    1e-4)."""
    cfg, state, local_x, _ = _slab_problem(smooth=0.05)
    weight = jnp.asarray(np.sin(3.0 * local_x) + 2.0)

    def loss(theta):
        k, tau_c, K, speed = theta
        p = je.make_params(cfg, erosion={"k": k, "tau_c": tau_c, "K": K}, body_speed=speed[None])
        # A checkpoint around every step as well (the large-grid memory mode), so that this mode's
        # gradient meets central differences too (test_sediment's rollout checkpoints chunks).
        out = je.rollout(state, p, cfg, 10, chunk=5, checkpoint="step")
        return jnp.sum(weight * B.heaviside(out.bodies.phi[0], 2 * HB))

    theta0 = jnp.array([0.02, 0.8, 0.4, -0.01])
    assert_matches_central_differences(loss, theta0, 1e-6 * theta0)

    with pytest.raises(ValueError, match="checkpoint must be 'auto', 'chunk', 'step' or 'none'"):
        je.rollout(state, je.make_params(cfg), cfg, 2, checkpoint="all")


def test_erosion_config_checks():
    with pytest.raises(ValueError, match="ErosionConfig.shear"):
        E.ErosionConfig(shear="normal")
    g = je.Grid((8, 8), 1.0 / 8)
    with pytest.raises(ValueError, match="Config.erosion needs Config.bodies"):
        je.Config(g, erosion=E.ErosionConfig())
    with pytest.raises(ValueError, match="erosion.tau_c"):
        E.make_params(2, (8, 8), tau_c=np.zeros((3, 8, 8)))


@pytest.mark.parametrize("n", [32, 64])
def test_shear_distance_in_metres_is_resolution_independent(n):
    """A wall-bounded shear flow ``u_x = G d - C d^2`` (``d`` the height above the slab): the shear
    rate at ``l`` is ``theta = G - C l`` (equation 9). With ``distance_m`` the sampled point, and so
    the stress, is the same on a 32- and a 64-cell fluid grid (within the linear interpolation's
    ``C h^2 / 4``); with the paper's one fluid cell ``l = h``, so refining the grid raises the stress."""
    G, C, ell = 2.0, 4.0, 0.05
    g = je.Grid((n, n), 1.0 / n, periodic=(True, False))
    bcs = ((je.Side("periodic"), je.Side("periodic")), (je.Side(slip=True), je.Side(slip=True)))
    d = np.asarray(g.face_centres(0))[..., 1] - Y0
    u = (jnp.asarray(G * d - C * d**2), jnp.zeros(g.face_shape(1)))
    bodies = _slab_problem()[1].bodies
    p = E.make_params(1, (NBX, NBY), k=1.0, K=1.0, m=1.0)
    near = np.abs(np.asarray(bodies.phi[0])) < HB
    metres = E.shear_stress(bodies, u, g, bcs, p, E.ErosionConfig(distance_m=ell))[0][near]
    np.testing.assert_allclose(metres, G - C * ell, rtol=C / n**2 / 4 / (G * ell - C * ell**2) + 1e-6)
    cells = E.shear_stress(bodies, u, g, bcs, p, E.ErosionConfig(distance=1.0))[0][near]
    np.testing.assert_allclose(cells, G - C / n, rtol=C / n**2 / 4 / (G / n - C / n**2) + 1e-6)
    assert abs(G - C / n - (G - C * ell)) > 0.05  # the two settings differ by more than the tolerance


def test_distance_m_config_checks():
    with pytest.raises(ValueError, match="ErosionConfig.distance_m must be positive"):
        E.ErosionConfig(distance_m=0.0)
