"""Strong acid (paper 5.3, equations 13-17): corrosion of a slab against the rate law with acid
depletion, the Arrhenius temperature dependence, stoichiometry, and gradients."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxerode as je
from gradcheck import assert_matches_central_differences
from jaxerode import bodies as B
from jaxerode._phenomena import acid as A

H = 1.0 / 64
# fluid: x in [0, 0.25] (periodic), y in [0, 2]: a tall bath, because implicit diffusion counts a
# cell cut by the surface as a whole cell of bath, which at y in [0, 1] made the bath 2% too large
SHAPE = (16, 128)
NB = (16, 32)  # body grid: the same x range, y in [0, 0.5]
YS = 19.5 * H  # slab surface, through the centre of fluid cell row 19
WIDTH = 0.25
V0 = WIDTH * (2.0 - YS)
MOLAR, RHO = 1.0, 4.5
NU = 2.0
B_ACT = 2000.0


@functools.cache
def _bath(fixed_temperature=True, steps=50, shape=SHAPE):
    g = je.Grid(shape, H, periodic=(True, False))
    sides = ((je.Side("periodic"), je.Side("periodic")), (je.Side(), je.Side()))
    reaction = A.Reaction(
        acid="acid",
        acid_per_metal=NU,
        products=(("gas", 1.0),),
        temperature=None if fixed_temperature else "temperature",
    )
    fields = (je.ScalarField("acid"), je.ScalarField("gas"), je.ScalarField("temperature"))
    cfg = je.Config(
        g,
        sides,
        scalars=fields,
        bodies=B.BodySettings(capacity=1, shape=NB, reinit_every=10),
        acid=A.AcidConfig(reaction=reaction),
        advection="semi_lagrangian",
        diffusion_rtol=1e-10,
    )
    c = [(np.arange(n) + 0.5) * H for n in NB]
    x = np.stack(np.meshgrid(*c, indexing="ij"), -1)
    bodies, _ = B.add_body(B.empty(1, NB), x[..., 1] - YS, H, density=RHO)
    y = np.asarray(g.cell_centres()[..., 1])
    acid0 = np.where(y > YS + 0.5 * H, 1.0, 0.0) + np.where(np.abs(y - YS) < 1e-9, 0.5, 0.0)
    state = je.make_state(cfg, scalars={"acid": acid0, "temperature": 300.0}, dt=0.02, bodies=bodies)
    run = jax.jit(lambda s, p: je.rollout(s, p, cfg, steps))
    return cfg, state, run


def _analytic(k, t_end, steps=20000):
    """The rate law with depletion in a well-mixed bath: dN/dt = -nu k C S, dd/dt = (M / rho) k C,
    C = N / (V0 + S d). Returns the depth corroded and the moles of acid left (RK4)."""

    def f(y):
        n, d = y
        c = n / (V0 + WIDTH * d)
        return np.array([-NU * k * c * WIDTH, MOLAR / RHO * k * c])

    y = np.array([V0, 0.0])
    dt = t_end / steps
    for _ in range(steps):
        k1 = f(y)
        k2 = f(y + 0.5 * dt * k1)
        k3 = f(y + 0.5 * dt * k2)
        k4 = f(y + dt * k3)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y[1], y[0]


def _depth(bodies):
    phi = np.asarray(bodies.phi[0, 8])
    j = int(np.argmax(phi > 0))
    return YS - (j - 1 + 0.5 + phi[j - 1] / (phi[j - 1] - phi[j])) * H


def _params(cfg, temperature, a=90.0, heat=0.0):
    return je.make_params(
        cfg,
        kappa={"acid": 200.0, "gas": 0.0, "temperature": 0.0},  # well stirred
        acid=dict(A=a, B=B_ACT, molar_mass=MOLAR, heat=heat, heat_capacity=1.0, temperature=temperature),
    )


def test_slab_corrodes_as_the_rate_law_with_depletion():
    """A flat metal slab in a still, well-stirred (fast-diffusing) acid bath at a fixed temperature:
    the depth corroded after t = 1 matches the rate law with acid depletion within 2%, with about
    30% of the acid used up; acid consumed and metal removed keep the 2:1 ratio within 1%, and the
    gas produced is one mole per mole of metal."""
    cfg, state, run = _bath()
    params = _params(cfg, 350.0)
    out = run(state, params)
    k = 90.0 * np.exp(-B_ACT / 350.0)
    depth, acid_left = _analytic(k, 1.0)
    assert 0.2 < 1 - acid_left / V0 < 0.4  # depletion matters
    assert _depth(out.bodies) == pytest.approx(depth, rel=0.02)
    cell = H * H
    acid_used = float(jnp.sum(state.scalars["acid"] - out.scalars["acid"])) * cell
    metal = (
        float(B.mass_properties(state.bodies).mass[0]) - float(B.mass_properties(out.bodies).mass[0])
    ) / MOLAR
    assert acid_used / metal == pytest.approx(NU, rel=0.01)
    assert float(jnp.sum(out.scalars["gas"])) * cell == pytest.approx(metal, rel=0.01)
    assert acid_used == pytest.approx(V0 - acid_left, rel=0.02)


def test_etched_slab_keeps_the_rate_law():
    """With a share e = 0.3 of the metal taken from the surface layer's density (paper: "modify the
    density at the surface"): the acid used still follows the rate law with depletion within 2% and
    the 2:1 ratio within 1%, the density drops only near the surface, and the body lost exactly
    what was exchanged (mass properties against moles given to the fluid, within 1%)."""
    cfg, state, run = _bath()
    params = je.make_params(
        cfg,
        kappa={"acid": 200.0, "gas": 0.0, "temperature": 0.0},
        acid=dict(A=90.0, B=B_ACT, molar_mass=MOLAR, etch=0.3, temperature=350.0),
    )
    out = run(state, params)
    _, acid_left = _analytic(90.0 * np.exp(-B_ACT / 350.0), 1.0)
    cell = H * H
    acid_used = float(jnp.sum(state.scalars["acid"] - out.scalars["acid"])) * cell
    assert acid_used == pytest.approx(V0 - acid_left, rel=0.02)
    metal = (
        float(B.mass_properties(state.bodies).mass[0]) - float(B.mass_properties(out.bodies).mass[0])
    ) / MOLAR
    assert acid_used / metal == pytest.approx(NU, rel=0.01)
    rho = np.asarray(out.bodies.density[0])
    phi = np.asarray(out.bodies.phi[0])
    assert np.all(rho[phi < -2 * H] == RHO)  # deep inside: untouched
    assert np.min(rho[np.abs(phi) < H]) < 0.85 * RHO  # the surface layer: etched


def test_etched_front_reaches_the_travelling_wave():
    """The surface only (acid fixed at 1, no fluid step) over 10 cells of recession with e = 0.3:
    the mass lost is R M S t within 1.5%; the front settles to the speed R M / rho_0 (within 2% over
    the second half); behind it the density follows the steady profile rho_0 (1 - 2 e (1 - H(phi)))
    of d rho / d phi = -2 e rho_0 delta(phi), so (1 - e) rho_0 at the surface, within 3% of rho_0."""
    cfg, state, _ = _bath()
    e, dt, steps = 0.3, 0.02, 120
    params = je.make_params(cfg, acid=dict(A=90.0, B=B_ACT, molar_mass=MOLAR, etch=e, temperature=350.0))
    scalars = dict(state.scalars, acid=jnp.ones_like(state.scalars["acid"]))

    @jax.jit
    def advance(bodies):
        def one(b, i):
            b, speed = A.react(b, scalars, cfg.grid, params.acid, cfg.acid, dt)
            b, _ = B.advance_surfaces(b, speed, dt, cfg.bodies)
            b = jax.lax.cond((i + 1) % 10 == 0, lambda b: B.reinitialise(b, 20), lambda b: b, b)
            return b, None

        return jax.lax.scan(one, bodies, jnp.arange(steps // 2))[0]

    flux = 90.0 * np.exp(-B_ACT / 350.0) * MOLAR  # R M with [acid] = 1
    m0 = float(B.mass_properties(state.bodies).mass[0])
    half = advance(state.bodies)
    end = advance(half)
    lost = m0 - float(B.mass_properties(end).mass[0])
    assert lost == pytest.approx(flux * WIDTH * dt * steps, rel=0.015)
    speed = (_depth(end) - _depth(half)) / (dt * steps / 2)
    assert speed == pytest.approx(flux / RHO, rel=0.02)
    rho, phi = np.asarray(end.density[0, 8]), np.asarray(end.phi[0, 8])
    w = cfg.acid.etch_width * H
    x = np.clip(phi / w, -1, 1)
    steady = RHO * (1 - 2 * e * (1 - 0.5 * (1 - x - np.sin(np.pi * x) / np.pi)))
    passed = (phi > -3 * H) & (phi < 4 * H)  # the front started 10 cells further out
    assert np.max(np.abs(rho - steady)[passed]) < 0.03 * RHO
    at_surface = np.interp(0.0, phi, rho)
    assert at_surface == pytest.approx((1 - e) * RHO, rel=0.03)


def test_arrhenius_temperature_dependence():
    """Only T changes: the metal removed over a short run (depletion under 2%) changes by
    exp(-B/T2 + B/T1) within 1%."""
    cfg, state, _ = _bath()
    short = jax.jit(lambda s, p: je.rollout(s, p, cfg, 5))
    removed = []
    for temperature in (300.0, 350.0):
        out = short(state, _params(cfg, temperature))
        removed.append(float(jnp.sum(out.scalars["gas"])))
    assert removed[1] / removed[0] == pytest.approx(np.exp(-B_ACT / 350.0 + B_ACT / 300.0), rel=0.01)


def test_heat_of_reaction_warms_the_acid():
    """With heat release on (temperature field, no thermal diffusion): the heat added is q per mole
    of metal over the heat capacity, exactly (equation 17)."""
    cfg, state, _ = _bath(fixed_temperature=False, steps=10)
    out = jax.jit(lambda s, p: je.rollout(s, p, cfg, 10))(state, _params(cfg, 300.0, a=200.0, heat=5.0))
    cell = H * H
    heat = float(jnp.sum(out.scalars["temperature"] - state.scalars["temperature"])) * cell
    moles = float(jnp.sum(out.scalars["gas"])) * cell
    assert moles > 0
    assert heat == pytest.approx(5.0 * moles, rel=1e-9)


def test_gradients_wrt_arrhenius_constants():
    """d(loss)/d(A, B, etch) through 10 coupled steps with heat release and thermal feedback:
    reverse and forward mode against float64 central differences (relative 1e-4)."""
    cfg, state, _ = _bath(fixed_temperature=False, steps=10, shape=(16, 32))  # a shallow bath: fast
    weight = jnp.asarray(np.linspace(1.0, 2.0, NB[1]))

    def loss(theta):
        a, b, etch = theta
        p = je.make_params(
            cfg,
            kappa={"acid": 1.0, "gas": 0.0, "temperature": 0.1},
            acid=dict(A=a, B=b, molar_mass=MOLAR, etch=etch, heat=3.0, heat_capacity=1.0, temperature=300.0),
        )
        # No checkpoints: a third less to compile than chunks of 5, and this mode's gradient meets
        # central differences (test_erosion checkpoints every step, test_sediment chunks).
        out = je.rollout(state, p, cfg, 10, checkpoint="none")
        return (
            jnp.sum(out.bodies.phi[0] * weight)
            + jnp.sum(out.scalars["acid"] ** 2)
            + jnp.sum(out.bodies.density[0] * weight)
        )

    theta0 = jnp.array([200.0, 1500.0, 0.2])
    assert_matches_central_differences(loss, theta0, 1e-6 * theta0)


def test_acid_config_checks():
    g = je.Grid((8, 8), 1.0 / 8)
    with pytest.raises(ValueError, match="Config.acid needs Config.bodies"):
        je.Config(g, scalars=(je.ScalarField("acid"),), acid=A.AcidConfig())
    with pytest.raises(ValueError, match="field 'gas'"):
        je.Config(
            g,
            scalars=(je.ScalarField("acid"), je.ScalarField("temperature")),
            bodies=B.BodySettings(capacity=1, shape=(8, 8)),
            acid=A.AcidConfig(),
        )
    with pytest.raises(ValueError, match="acid.A"):
        A.make_params(2, A=[1.0, 2.0, 3.0])


def test_thermal_feedback_roughens_a_bumpy_surface():
    """Large B, heat released, little thermal diffusion: heat gathers in the pits, the reaction runs
    faster there, and a bumpy 2D surface gets rougher (its perimeter grows); with fast thermal
    diffusion the same surface does not (paper Figure 6's pitting)."""
    from skimage import measure

    n = 32
    g = je.Grid((n, n), 1.0 / n, periodic=(True, False))
    sides = ((je.Side("periodic"), je.Side("periodic")), (je.Side(), je.Side()))
    fields = (je.ScalarField("acid"), je.ScalarField("gas", diffuse=False), je.ScalarField("temperature"))
    nb = (32, 24)
    cfg = je.Config(
        g,
        sides,
        scalars=fields,
        bodies=B.BodySettings(capacity=1, shape=nb, reinit_every=5, reinit_iterations=8),
        acid=A.AcidConfig(),
        advection="semi_lagrangian",
    )
    c = [(np.arange(m) + 0.5) / n for m in nb]
    x = np.stack(np.meshgrid(*c, indexing="ij"), -1)
    surface = 0.35 + 0.03 * np.sin(6 * np.pi * x[..., 0]) + 0.015 * np.sin(10 * np.pi * x[..., 0] + 1)
    bodies, _ = B.add_body(B.empty(1, nb), x[..., 1] - surface, 1.0 / n)
    bodies = B.reinitialise(bodies, 20)
    state = je.make_state(cfg, scalars={"acid": 1.0, "temperature": 300.0}, dt=0.01, bodies=bodies)
    run = jax.jit(lambda s, p: je.rollout(s, p, cfg, 100))

    def perimeter(b):
        curves = measure.find_contours(np.asarray(b.phi[0]), 0.0)
        return sum(np.sum(np.linalg.norm(np.diff(k, axis=0), axis=1)) for k in curves) / n

    p0 = perimeter(state.bodies)
    grown = {}
    for kappa_t in (1e-4, 1.0):
        params = je.make_params(
            cfg,
            kappa={"acid": 20.0, "temperature": kappa_t},
            acid=dict(A=0.2 * np.exp(10.0), B=3000.0, molar_mass=0.5, heat=20.0, heat_capacity=1.0),
        )
        grown[kappa_t] = perimeter(run(state, params).bodies) / p0 - 1
    assert grown[1e-4] > 0.03, grown
    assert grown[1e-4] > grown[1.0] + 0.03, grown


def test_bubbles_born_in_proportion_to_gas_and_rise():
    """Bubbles (paper 7): one per gas_per_bubble moles produced (the remainder kept for later), born
    one fluid cell outside the surface, rising at the rise speed through still fluid, and gone once
    they leave the domain; the State carries them without touching the differentiable fields."""
    from jaxerode._phenomena import bubbles as bub

    g = je.Grid((16, 32), 1.0 / 32, periodic=(True, False))
    sides = ((je.Side("periodic"), je.Side("periodic")), (je.Side(), je.Side("open")))
    nb = (16, 16)
    fields = (je.ScalarField("acid"), je.ScalarField("gas", diffuse=False))
    cfg = je.Config(
        g,
        sides,
        scalars=fields,
        bodies=B.BodySettings(capacity=1, shape=nb, reinit_every=0),
        acid=A.AcidConfig(reaction=A.Reaction(temperature=None)),
        bubbles=bub.BubbleConfig(capacity=512, gas_per_bubble=2e-4, births_per_step=64),
        advection="semi_lagrangian",
    )
    c = [(np.arange(m) + 0.5) / 32 for m in nb]
    x = np.stack(np.meshgrid(*c, indexing="ij"), -1)
    bodies, _ = B.add_body(B.empty(1, nb), x[..., 1] - 0.2, 1.0 / 32)
    state = je.make_state(cfg, scalars={"acid": 1.0}, dt=0.01, bodies=bodies)
    params = je.make_params(
        cfg, gravity=[0.0, -9.81], kappa={"acid": 1.0}, acid=dict(A=0.5, B=0.0), bubble_rise_speed=2.0
    )
    roll = jax.jit(lambda s, p: je.rollout(s, p, cfg, 20))  # compiled once, for both parameter sets
    out = roll(state, params)
    b = out.bubbles
    produced = float(jnp.sum(out.scalars["gas"])) / 32**2
    assert int(b.born) == int(np.floor(produced / 2e-4 + 1e-9))
    assert float(b.pending) == pytest.approx(produced - int(b.born) * 2e-4, abs=1e-12)
    alive = np.asarray(b.alive)
    assert alive.sum() > 0 and int(b.dropped) == 0
    # the newest bubbles sit about one fluid cell above the current surface (jittered by half a cell)
    surface = float(np.mean(_zero_crossing(out.bodies)))
    newest = np.asarray(b.age) == np.min(np.asarray(b.age)[alive])
    y_new = np.asarray(b.x[alive & newest, 1])
    assert np.all(np.abs(y_new - (surface + 1.0 / 32)) < 0.6 / 32 + 2.0 * 0.01)
    # with the reaction off, each bubble rises by rise_speed * dt per step through the still fluid
    off = params.__class__(**{**vars(params), "acid": eqx_acid_off(params)})
    step = jax.jit(lambda s: je.step(s, off, cfg))
    after = step(out)
    moved = np.asarray(after.bubbles.x[alive, 1] - b.x[alive, 1])
    np.testing.assert_allclose(moved, 2.0 * 0.01, atol=1e-9)
    # and they leave through the open top
    later = roll(roll(roll(after, off), off), off)  # 60 steps
    assert int(np.asarray(later.bubbles.alive).sum()) == 0


def _zero_crossing(bodies):
    phi = np.asarray(bodies.phi[0])
    heights = []
    for col in phi:
        j = int(np.argmax(col > 0))
        heights.append((j - 1 + 0.5 + col[j - 1] / (col[j - 1] - col[j])) / 32)
    return np.asarray(heights)


def eqx_acid_off(params):
    """The same constants with the reaction switched off (A = 0)."""
    return A.AcidParams(**{**vars(params.acid), "A": jnp.zeros_like(params.acid.A)})
