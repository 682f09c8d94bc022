"""Sedimentation (paper 5.2, equations 10-11): settling speed, deposition onto a ground body, mass
conservation with erosion, and gradients with respect to the particle radius."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxerode as je
from gradcheck import assert_matches_central_differences
from jaxerode import bodies as B
from jaxerode._phenomena import sediment as S

N = 32
RHO_S = 2.0
# Stokes speed (2/9) r^2 (rho_s - rho_f) g / mu = 0.1 with rho_f = 1, mu = 1, g = 9
RADIUS = float(np.sqrt(0.05))
FAST = float(np.sqrt(0.5))  # Stokes speed 1
SED = dict(radius=RADIUS, particle_density=RHO_S, fluid_density=1.0, viscosity=1.0, c_max=0.7, n=5.0)
GRAVITY = [0.0, -9.0]


def _grid():
    return je.Grid((N, N), 1.0 / N, periodic=(True, False))


def _sides():
    return ((je.Side("periodic"), je.Side("periodic")), (je.Side(), je.Side()))


@functools.cache
def _falling(hindered):
    cfg = je.Config(
        _grid(),
        _sides(),
        scalars=(je.ScalarField("sediment", diffuse=False),),
        sediment=S.SedimentConfig(hindered=hindered),
        advection="semi_lagrangian",
    )
    return cfg, jax.jit(lambda s, p: je.rollout(s, p, cfg, 60))


@pytest.mark.parametrize(
    "hindered, c",
    # Richardson-Zaki's flux c f(c) is concave only below c = c_max / 3: beyond it the upper edge is
    # not a single shock (Kynch), so its concentrations stay below that
    [("paper", 0.1), ("paper", 0.4), ("richardson_zaki", 0.05), ("richardson_zaki", 0.15)],
)
def test_blob_falls_at_hindered_stokes_speed(c, hindered):
    """A uniform band of suspension in still water falls at (2/9) r^2 (rho_s - rho_f) g / mu f(c)
    within 2%, for two concentrations and both hindered-settling laws. The band's upper edge is
    measured by the mass above a level inside the band (``level + mass / S``), which does not depend
    on how the edge is smeared; settling conserves the mass exactly."""
    cfg, run = _falling(hindered)
    g = cfg.grid
    y = g.cell_centres()[..., 1]
    band = ((y > 0.4) & (y < 0.9)).astype(float)
    s0 = c * RHO_S
    state = je.make_state(cfg, scalars={"sediment": s0 * band}, dt=0.005)
    params = je.make_params(cfg, gravity=GRAVITY, sediment={**SED, "radius": FAST})
    out = run(state, params)
    h = g.spacing[1]
    level = 14  # face at y = 0.4375: under the falling edge, above the bottom edge's fan, for t <= 0.3
    m0 = float(jnp.sum(state.scalars["sediment"]))
    assert float(jnp.sum(out.scalars["sediment"])) == pytest.approx(m0, rel=1e-12)

    def edge(s):
        return level * h + float(jnp.sum(s[0, level:])) * h / s0

    speed = (edge(state.scalars["sediment"]) - edge(out.scalars["sediment"])) / (60 * 0.005)
    x = c / 0.7
    f = 1 - x**5 if hindered == "paper" else (1 - x) ** 5
    assert speed == pytest.approx(1.0 * f, rel=0.02)
    # and the edge is a front at that place (first-order upwinding smears it over a few cells)
    top = 0.90625 - speed * 0.3
    profile = np.asarray(out.scalars["sediment"][0]) / s0
    yc = np.asarray(y[0])
    above, below = profile[yc > top + 6 * h], profile[(yc < top - 6 * h) & (yc > level * h)]
    assert np.all(above < 0.01) and np.all(below > 0.95), (above, below)


@functools.cache
def _bed():
    nb = (40, 24)
    hb = 1.25 / nb[0]
    settings = B.BodySettings(capacity=2, shape=nb, reinit_every=0)
    cfg = je.Config(
        _grid(),
        _sides(),
        scalars=(je.ScalarField("sediment", diffuse=False),),
        bodies=settings,
        sediment=S.SedimentConfig(ground=(0,)),
        advection="semi_lagrangian",
    )
    c = [(np.arange(n) + 0.5) * hb for n in nb]
    x = np.stack(np.meshgrid(*c, indexing="ij"), -1)
    ground = x[..., 1] - 0.25  # the bed: y < 0.25 (local frame shifted by -0.125 in x)
    bodies, _ = B.add_body(B.empty(2, nb), ground, hb, [-0.125, 0.0], density=3.0)
    # a second, eroding body (a disc) that feeds the suspension through its prescribed speed
    disc = np.linalg.norm(x - [0.875, 0.5], axis=-1) - 0.1  # at world (0.75, 0.5)
    bodies, _ = B.add_body(bodies, disc, hb, [-0.125, 0.0], density=2.5)
    xc = cfg.grid.cell_centres()
    blob = 0.2 * RHO_S * ((xc[..., 1] > 0.75) & (xc[..., 1] < 0.9) & (xc[..., 0] < 0.4)).astype(float)
    state = je.make_state(cfg, scalars={"sediment": blob}, dt=0.02, bodies=bodies)
    run = jax.jit(lambda s, p: je.rollout(s, p, cfg, 100))
    return cfg, state, run, hb


def _masses(state, cfg):
    p = B.mass_properties(state.bodies)
    suspended = float(jnp.sum(state.scalars["sediment"])) * cfg.grid.cell_volume
    return float(p.mass[0]), float(p.mass[1]), suspended


def test_deposition_builds_a_bed_and_conserves_mass():
    """Sediment falls onto a ground body, which grows by the deposited mass (equation 11), while a
    shrinking body feeds the suspension: ground + body + suspended mass stays within 1% of its
    start, the ground gains what reached it, and its surface rises."""
    cfg, state, run, hb = _bed()
    params = je.make_params(cfg, gravity=GRAVITY, sediment=SED, body_speed=[0.0, -0.02])
    g0, b0, s0 = _masses(state, cfg)
    out = state
    for _ in range(4):  # 400 steps, t = 8: everything has settled
        out = run(out, params)
    g1, b1, s1 = _masses(out, cfg)
    assert b1 < b0 - 0.01  # the disc shrank and its mass went into suspension
    total0, total1 = g0 + b0 + s0, g1 + b1 + s1
    assert total1 == pytest.approx(total0, rel=0.01)
    # the ground holds what left the suspension: all of the blob and part of what the disc shed
    # (the rest rests on the disc, which is not a ground body)
    assert g1 - g0 == pytest.approx(s0 + (b0 - b1) - s1, rel=0.01)
    assert g1 - g0 > s0
    # the bed rose under the blob (x < 0.4): about its mass / (rho_ground * 0.4) there
    phi = np.asarray(out.bodies.phi[0, 8])  # body column 8: world x = 0.14
    j = int(np.argmax(phi > 0))
    top = (j - 1 + 0.5 + phi[j - 1] / (phi[j - 1] - phi[j])) * hb
    assert 0.5 < (top - 0.25) / (s0 / (3.0 * 0.4)) < 1.5
    assert np.all(np.asarray(out.nan_step) == -1)


def test_gradient_wrt_particle_radius():
    """d(loss)/d(radius) through 12 coupled steps of settling and deposition: reverse and forward
    mode against float64 central differences (relative 1e-4)."""
    cfg, state, _, hb = _bed()
    w = jnp.asarray(np.linspace(1.0, 2.0, state.bodies.phi.shape[2]))

    def loss(r):
        p = je.make_params(cfg, gravity=GRAVITY, sediment={**SED, "radius": r}, body_speed=[0.0, -0.02])
        s = eqx_state(state)
        out = je.rollout(s, p, cfg, 12, chunk=4, checkpoint="chunk")
        y = cfg.grid.cell_centres()[..., 1]
        return jnp.sum(out.scalars["sediment"] * y) + 100.0 * jnp.sum(
            B.heaviside(out.bodies.phi[0], 2 * hb) * w
        )

    assert_matches_central_differences(lambda r: loss(r[0]), jnp.asarray([RADIUS]), [1e-6])


def eqx_state(state):
    """Start the gradient run with the blob already near the bed, so deposition happens in 12 steps."""
    y = jnp.asarray(np.asarray(state.scalars["sediment"]))
    shifted = jnp.roll(y, -18, axis=1)
    return je.State(**{**vars(state), "scalars": {"sediment": shifted}})


def test_sediment_config_checks():
    with pytest.raises(ValueError, match="SedimentConfig.hindered"):
        S.SedimentConfig(hindered="stokes")
    with pytest.raises(ValueError, match="Config.sediment.field"):
        je.Config(_grid(), _sides(), sediment=S.SedimentConfig())
    with pytest.raises(ValueError, match="body slot 3"):
        je.Config(
            _grid(),
            _sides(),
            scalars=(je.ScalarField("sediment"),),
            bodies=B.BodySettings(capacity=1, shape=(8, 8)),
            sediment=S.SedimentConfig(ground=(3,)),
        )


def test_erosion_and_sedimentation_in_a_flow_conserve_mass():
    """A stream erodes a disc (equations 7-9) and carries the sand, which settles onto the bed:
    disc + bed + suspended mass stays within 1% of its start (the suspension is carried in flux
    form, and exchange is exact)."""
    from jaxerode._phenomena import erosion as E

    nb = (40, 24)
    hb = 1.25 / nb[0]
    g = _grid()
    sides = ((je.Side("periodic"), je.Side("periodic")), (je.Side(slip=True), je.Side(slip=True)))
    cfg = je.Config(
        g,
        sides,
        scalars=(je.ScalarField("sediment", diffuse=False),),
        bodies=B.BodySettings(capacity=2, shape=nb, reinit_every=10),
        erosion=E.ErosionConfig(),
        sediment=S.SedimentConfig(ground=(0,)),
        advection="semi_lagrangian",
    )
    c = [(np.arange(n) + 0.5) * hb for n in nb]
    x = np.stack(np.meshgrid(*c, indexing="ij"), -1)
    bodies, _ = B.add_body(B.empty(2, nb), x[..., 1] - 0.15, hb, [-0.125, 0.0], density=3.0)
    disc = np.linalg.norm(x - [0.625, 0.45], axis=-1) - 0.1
    bodies, _ = B.add_body(bodies, disc, hb, [-0.125, 0.0], density=2.5)
    u = (jnp.full(g.face_shape(0), 0.5), jnp.zeros(g.face_shape(1)))
    state = je.make_state(cfg, u=u, dt=0.01, bodies=bodies)
    params = je.make_params(
        cfg,
        gravity=GRAVITY,
        sediment=SED,
        erosion=dict(k=[0.0, 0.02], tau_c=[1e30, 0.5], K=0.4),
    )
    out = jax.jit(lambda s: je.rollout(s, params, cfg, 150))(state)
    g0, b0, s0 = _masses(state, cfg)
    g1, b1, s1 = _masses(out, cfg)
    assert b0 - b1 > 0.01 * b0  # the disc lost mass to the stream
    assert s1 > 0 and g1 > g0  # some is in suspension, some on the bed
    assert g1 + b1 + s1 == pytest.approx(g0 + b0 + s0, rel=0.01)
    assert np.all(np.asarray(out.nan_step) == -1)
