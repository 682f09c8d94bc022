"""Equation (1): advection and diffusion of named scalar fields."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxerode as je


def _moments(S, grid):
    x = np.asarray(grid.cell_centres())
    w = np.asarray(S)
    m = w.sum()
    mean = (x * w[..., None]).reshape(-1, grid.ndim).sum(0) / m
    var = (((x - mean) ** 2) * w[..., None]).reshape(-1, grid.ndim).sum(0) / m
    return m, mean, var


@pytest.mark.parametrize("theta", [1.0, 0.5])
def test_gaussian_blob_variance_grows_as_2_kappa_t(theta):
    g = je.Grid((64, 64), 1.0 / 64)
    cfg = je.Config(g, scalars=(je.ScalarField("dye"),), diffusion_theta=theta, diffusion_rtol=1e-12)
    kappa, t_end, steps = 2e-3, 1.0, 20
    x = g.cell_centres()
    blob = jnp.exp(-jnp.sum((x - 0.5) ** 2, -1) / (2 * 0.05**2))
    state = je.make_state(cfg, scalars={"dye": blob}, dt=t_end / steps)
    params = je.make_params(cfg, kappa={"dye": kappa})
    out = jax.jit(lambda s: je.rollout(s, params, cfg, steps))(state)
    m0, _, var0 = _moments(blob, g)
    m1, _, var1 = _moments(out.scalars["dye"], g)
    np.testing.assert_allclose(var1 - var0, 2 * kappa * t_end, rtol=0.01)
    np.testing.assert_allclose(m1, m0, rtol=1e-10)  # closed walls: no flux out


@pytest.mark.parametrize("scheme", ["maccormack", "semi_lagrangian"])
def test_uniform_flow_carries_a_scalar_to_where_it_should_be(scheme):
    n = 64
    g = je.Grid((n, n), 1.0 / n, periodic=(True, True))
    cfg = je.Config(g, scalars=(je.ScalarField("dye", diffuse=False),), advection=scheme)
    vel = (0.8, -0.5)
    u = tuple(jnp.full(g.face_shape(a), vel[a]) for a in range(2))
    x = g.cell_centres()
    start = jnp.array([0.3, 0.6])
    blob = jnp.exp(-jnp.sum((x - start) ** 2, -1) / (2 * 0.06**2))
    t_end, steps = 0.5, 40
    state = je.make_state(cfg, u, scalars={"dye": blob}, dt=t_end / steps)
    out = jax.jit(lambda s: je.rollout(s, je.make_params(cfg), cfg, steps))(state)
    _, centroid, _ = _moments(out.scalars["dye"], g)
    expected = np.asarray(start) + t_end * np.asarray(vel)
    assert np.all(np.abs(centroid - expected) < 0.5 * g.spacing[0]), (centroid, expected)


def test_no_flux_into_solids_and_sources_add_mass():
    n = 32
    g = je.Grid((n, n), 1.0 / n)
    ob = je.Obstacle("box", (0.5, 0.5), (0.15, 0.15))
    cfg = je.Config(g, scalars=(je.ScalarField("dye"),), obstacles=(ob,), diffusion_rtol=1e-12)
    x = g.cell_centres()
    solid = np.asarray(ob.signed_distance(x, 0.0)) < -g.spacing[0]
    blob = jnp.where(jnp.asarray(solid), 0.0, jnp.exp(-jnp.sum((x - 0.25) ** 2, -1) / 0.01))
    rate = 0.3
    src = jnp.where(jnp.asarray(solid), 0.0, rate)
    state = je.make_state(cfg, scalars={"dye": blob}, dt=0.05)
    params = je.make_params(cfg, kappa={"dye": 0.05}, sources={"dye": src})
    out = jax.jit(lambda s: je.rollout(s, params, cfg, 20))(state)
    dye = np.asarray(out.scalars["dye"])
    assert np.abs(dye[solid]).max() < 1e-12
    added = rate * (~solid).sum() * g.cell_volume * 1.0
    np.testing.assert_allclose(
        dye.sum() * g.cell_volume, float(blob.sum()) * g.cell_volume + added, rtol=1e-9
    )


def test_inflow_carries_its_scalar_value_in():
    g = je.Grid((32, 8), 1.0 / 8)
    bcs = (
        (je.Side("inflow", speed=1.0, values=(("smoke", 1.0),)), je.Side("open")),
        (je.Side(slip=True), je.Side(slip=True)),
    )
    cfg = je.Config(g, bcs, scalars=(je.ScalarField("smoke", diffuse=False),))
    state = je.make_state(cfg, dt=0.5 / 8)
    out = jax.jit(lambda s: je.rollout(s, je.make_params(cfg), cfg, 96))(state)  # t = 6: 1.5 flow-throughs
    smoke = np.asarray(out.scalars["smoke"])
    np.testing.assert_allclose(smoke[: 3 * 32 // 4], 1.0, atol=1e-6)
