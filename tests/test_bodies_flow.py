"""Bodies inside the step: solid obstacles for the fluid (still, translating, rotating), surface
motion by Params.body_speed, and gradients through both."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxerode as je
from jaxerode import bodies as B
from jaxerode._fluid.pressure import fluid_fractions, flux_divergence, project
from jaxerode._frame import Frame
from jaxerode._world import obstacle_fields

NB = 24
HB = 0.4 / NB


def _disc_body(capacity=2, radius=0.12, **kw):
    c = (np.arange(NB) + 0.5) * HB - 0.2
    x = np.stack(np.meshgrid(c, c, indexing="ij"), -1)
    phi = np.linalg.norm(x, axis=-1) - radius
    return B.add_body(B.empty(capacity, (NB, NB)), phi, HB, [-0.2, -0.2], **kw)


@pytest.mark.parametrize(
    "motion",
    [{}, {"velocity": [0.3, -0.2]}, {"angular_velocity": [3.0]}],
    ids=["still", "translating", "rotating"],
)
def test_projection_divergence_free_around_a_body(motion):
    """A body's level set is a solid for the projection: divergence of the face fluxes under
    1e-5 |u| / dx (float64), with the body still, translating or rotating (equation 6)."""
    n = 32
    g = je.Grid((n, n), 1.0 / n)
    cfg = je.Config(g, bodies=B.BodySettings(capacity=2, shape=(NB, NB)))
    bodies, _ = _disc_body(frame=Frame.make(2, [0.45, 0.55], 0.3), **motion)
    phi, u_solid = obstacle_fields(cfg, 0.0, jnp.float64, bodies)
    fr = fluid_fractions(g, cfg.boundaries, phi, jnp.float64)
    key = jax.random.PRNGKey(1)
    u = tuple(jax.random.normal(jax.random.fold_in(key, a), g.face_shape(a)) for a in range(2))
    u = je._boundary.fix_normal_velocity(u, g, cfg.boundaries)
    pc = je.PressureConfig(rtol=1e-9, max_iterations=2000)
    un, _, _stats = project(u, g, cfg.boundaries, fr, u_solid, jnp.zeros(g.shape), pc)
    div = flux_divergence(un, g, fr, u_solid)
    umax = max(float(jnp.max(jnp.abs(c))) for c in un)
    assert float(jnp.max(jnp.abs(div))) / (umax / g.min_spacing) < 1e-5
    # the solid's own velocity is what the flux carries through the fully solid faces
    x = g.face_centres(0)
    inside = fr[0] == 0
    expected = B.rigid_velocity(bodies, x)[0, ..., 0]
    np.testing.assert_allclose(un[0][inside], expected[inside], atol=1e-12)


@functools.cache
def _shrinking():
    n = 32
    g = je.Grid((n, n), 1.0 / n)
    settings = B.BodySettings(
        capacity=2, shape=(NB, NB), move_surfaces=True, reinit_every=5, reinit_iterations=5
    )
    cfg = je.Config(g, scalars=(je.ScalarField("smoke"),), bodies=settings, advection="semi_lagrangian")
    bodies, _ = _disc_body(frame=Frame.make(2, [0.5, 0.5]), angular_velocity=[1.0])
    state = je.make_state(cfg, dt=0.01, bodies=bodies)
    return cfg, state


def test_body_speed_moves_the_surface_inside_the_step():
    """Params.body_speed < 0 shrinks a rotating disc at the prescribed rate: after 20 steps of 0.01
    the area is pi (r0 + s t)^2 within 1% (smoothed mass properties), and the frame has turned."""
    cfg, state = _shrinking()
    params = je.make_params(cfg, body_speed=[-0.2, 0.0])
    out = je.rollout(state, params, cfg, 20)
    area = float(B.mass_properties(out.bodies).volume[0])
    assert area == pytest.approx(np.pi * (0.12 - 0.2 * 0.2) ** 2, rel=0.01)
    np.testing.assert_allclose(out.bodies.frame.rotation[0], Frame.make(2, None, 0.2).rotation, atol=1e-12)
    assert 0 < float(out.levelset_cfl) <= 0.5
    assert np.all(np.asarray(out.nan_step) == -1)
    # the empty slot is untouched
    np.testing.assert_array_equal(out.bodies.phi[1], state.bodies.phi[1])


def test_config_and_state_check_the_bodies():
    g = je.Grid((16, 16), 1.0 / 16)
    with pytest.raises(ValueError, match="Config.bodies.shape"):
        je.Config(g, bodies=B.BodySettings(capacity=1, shape=(8, 8, 8)))
    cfg = je.Config(g, bodies=B.BodySettings(capacity=2, shape=(8, 8)))
    with pytest.raises(ValueError, match="capacity 1"):
        je.make_state(cfg, bodies=B.empty(1, (8, 8)))
    with pytest.raises(ValueError, match="BodySettings.scheme"):
        B.BodySettings(capacity=1, shape=(8, 8), scheme="weno3")
    with pytest.raises(ValueError, match="body_speed needs Config.bodies"):
        je.make_params(je.Config(g), body_speed=[0.1])


def test_adding_a_body_does_not_recompile_until_capacity_grows():
    """The jitted step is traced once for a stack; adding a body into a free slot reuses it. Past
    the capacity, add_body doubles it (new array shapes, so a new Config capacity and a new trace)."""
    n = 16
    g = je.Grid((n, n), 1.0 / n)
    settings = B.BodySettings(capacity=2, shape=(NB, NB), move_surfaces=True)
    cfg = je.Config(g, bodies=settings, advection="semi_lagrangian")
    traces = []

    def counted(state, params):
        traces.append(1)
        return je.step(state, params, cfg)

    step = jax.jit(counted)
    bodies, _ = _disc_body(capacity=2)
    params = je.make_params(cfg, body_speed=[-0.1, -0.1])
    state = step(je.make_state(cfg, dt=0.01, bodies=bodies), params)
    c = (np.arange(NB) + 0.5) * HB - 0.2
    x = np.stack(np.meshgrid(c, c, indexing="ij"), -1)
    bodies2, slot = B.add_body(state.bodies, np.linalg.norm(x, axis=-1) - 0.05, HB, [-0.2, -0.2])
    assert slot == 1 and bodies2.capacity == 2
    state = step(je.State(**{**vars(state), "bodies": bodies2}), params)
    assert len(traces) == 1
    bodies3, slot = B.add_body(state.bodies, np.linalg.norm(x, axis=-1) - 0.05, HB, [-0.2, -0.2])
    assert slot == 2 and bodies3.capacity == 4
    assert bool(state.bodies.active[1])
