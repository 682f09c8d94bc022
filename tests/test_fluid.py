"""Validation of the incompressible fluid core against analytic solutions and published data."""

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxerode as je
from jaxerode._boundary import fix_normal_velocity
from jaxerode._fluid.pressure import fluid_fractions, flux_divergence, project
from jaxerode._world import obstacle_fields

DATA = os.path.join(os.path.dirname(__file__), "data")


# --------------------------------------------------------------------------------------------
# Taylor-Green vortex: u = sin x cos y, v = -cos x sin y on [0, 2 pi]^2, periodic, decaying as
# exp(-2 nu t) (kinetic energy exp(-4 nu t)).

NU = 0.1
T_EFOLD = 1.0 / (4.0 * NU)  # one e-folding of the kinetic energy


@functools.cache
def taylor_green(n, cfl=0.5):
    g = je.Grid((n, n), 2 * np.pi / n, periodic=(True, True))
    cfg = je.Config(g, viscosity=True, viscosity_theta=0.5, advection="maccormack")
    xu, xv = g.face_centres(0), g.face_centres(1)
    u0 = jnp.sin(xu[..., 0]) * jnp.cos(xu[..., 1])
    v0 = -jnp.cos(xv[..., 0]) * jnp.sin(xv[..., 1])
    steps = int(np.ceil(T_EFOLD / (cfl * g.spacing[0])))
    state = je.make_state(cfg, (u0, v0), dt=T_EFOLD / steps)
    params = je.make_params(cfg, viscosity=NU)
    out = jax.jit(lambda s: je.rollout(s, params, cfg, steps))(state)
    decay = np.exp(-2 * NU * T_EFOLD)
    err = max(float(jnp.max(jnp.abs(out.u[0] - decay * u0))), float(jnp.max(jnp.abs(out.u[1] - decay * v0))))
    ke = lambda s: 0.5 * sum(float(jnp.mean(c**2)) for c in s.u)
    return ke(out) / ke(state), err


def test_taylor_green_energy_decay():
    ratio, _ = taylor_green(64)
    exact = np.exp(-4 * NU * T_EFOLD)
    assert abs(ratio / exact - 1) < 0.02, ratio / exact


def test_taylor_green_convergence_order():
    errs = [taylor_green(n)[1] for n in (32, 64, 128)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders >= 1.0), (errs, orders)


# --------------------------------------------------------------------------------------------
# Projection: the discrete divergence of the face fluxes vanishes.


def _random_velocity(grid, bcs, seed=0):
    key = jax.random.PRNGKey(seed)
    u = tuple(jax.random.normal(jax.random.fold_in(key, a), grid.face_shape(a)) for a in range(grid.ndim))
    return fix_normal_velocity(u, grid, bcs)


def _divergence_ratio(cfg, t=0.3, seed=0, preconditioner="multigrid"):
    g, bcs = cfg.grid, cfg.boundaries
    dtype = jnp.float64
    phi, u_solid = obstacle_fields(cfg, t, dtype)
    fr = fluid_fractions(g, bcs, phi, dtype)
    u = _random_velocity(g, bcs, seed)
    pc = je.PressureConfig(rtol=1e-8, preconditioner=preconditioner, max_iterations=2000)
    un, _, stats = jax.jit(lambda u: project(u, g, bcs, fr, u_solid, jnp.zeros(g.shape), pc))(u)
    div = flux_divergence(un, g, fr, u_solid)
    umax = max(float(jnp.max(jnp.abs(c))) for c in un)
    assert float(stats["residual"]) <= 1e-8
    return float(jnp.max(jnp.abs(div))) / (umax / g.min_spacing), int(stats["num_steps"])


PROJECTION_CASES = {
    "closed_2d": dict(shape=(32, 32)),
    "still_obstacle_2d": dict(shape=(32, 32), obstacles=(je.Obstacle("sphere", (0.5, 0.5), (0.2,)),)),
    "moving_obstacles_2d": dict(
        shape=(32, 32),
        obstacles=(
            # apart at t = 0.3: overlapping solids with different motions have no rigid union
            je.Obstacle("sphere", (0.25, 0.5), (0.15,), velocity=(0.3, -0.2)),
            je.Obstacle("box", (0.75, 0.5), (0.08, 0.15), angular_velocity=3.0),
        ),
    ),
    "moving_lid_2d": dict(shape=(32, 32), lid=True),
    "channel_2d": dict(
        shape=(48, 16), channel=True, obstacles=(je.Obstacle("sphere", (0.5, 0.17), (0.08,)),)
    ),
    "moving_obstacle_3d": dict(
        shape=(16, 16, 16),
        obstacles=(je.Obstacle("cylinder", (0.5, 0.5, 0.5), (0.2, 0.3), angular_velocity=(1.0, 0.0, 2.0)),),
    ),
}


def _case_config(shape, obstacles=(), lid=False, channel=False):
    g = je.Grid(shape, 1.0 / shape[0])
    sides = [[je.Side(), je.Side()] for _ in shape]
    if lid:
        sides[1][1] = je.Side(velocity=(1.0, 0.0))
    if channel:
        sides[0] = [je.Side("inflow", speed=1.0, profile="parabolic"), je.Side("open")]
    return je.Config(g, tuple(tuple(s) for s in sides), obstacles=obstacles)


@pytest.mark.parametrize("case", sorted(PROJECTION_CASES))
def test_projection_divergence_free(case):
    ratio, _ = _divergence_ratio(_case_config(**PROJECTION_CASES[case]))
    assert ratio < 1e-5, ratio


def test_multigrid_needs_far_fewer_iterations_than_jacobi():
    cfg = _case_config(**PROJECTION_CASES["still_obstacle_2d"])
    _, it_mg = _divergence_ratio(cfg, preconditioner="multigrid")
    _, it_j = _divergence_ratio(cfg, preconditioner="jacobi")
    assert it_mg * 4 < it_j, (it_mg, it_j)


VCYCLE_CASES = {
    "channel_2d": PROJECTION_CASES["channel_2d"],
    "obstacle_3d": dict(
        shape=(8, 8, 8),
        obstacles=(je.Obstacle("cylinder", (0.5, 0.5, 0.5), (0.2, 0.3), angular_velocity=(1.0, 0.0, 2.0)),),
    ),
}


@pytest.mark.parametrize("case", sorted(VCYCLE_CASES))
def test_split_gauss_seidel_vcycle_is_the_masked_one_and_symmetric(case):
    """The sub-lattice Gauss-Seidel V-cycle equals the whole-grid one under colour masks (the same
    updates, half the work) and, assembled column by column in float64, is symmetric positive
    definite as PCG requires."""
    from jaxerode._fluid import multigrid
    from jaxerode._fluid.pressure import face_weights

    cfg = _case_config(**VCYCLE_CASES[case])
    g, bcs = cfg.grid, cfg.boundaries
    phi, _ = obstacle_fields(cfg, 0.3, jnp.float64)
    weights = face_weights(g, bcs, fluid_fractions(g, bcs, phi, jnp.float64))
    _, _, fluid = multigrid.stencil_operator(g, weights)
    assert 0 < float(jnp.sum(fluid)) < fluid.size  # an obstacle is in the box

    @functools.partial(jax.jit, static_argnums=(0, 1))
    def assemble(smoother, smoothing, weights, fluid):
        vcycle = multigrid.vcycle_preconditioner(g, weights, fluid, smoothing, smoother=smoother, min_cells=2)
        eye = jnp.eye(fluid.size, dtype=jnp.float64).reshape((fluid.size, *g.shape))
        return jax.vmap(vcycle)(eye).reshape(fluid.size, -1)

    # Every smoothing count: the split smoother's loop runs pairs of half-sweeps, one pair per sweep.
    for smoothing in (1, 2, 3):
        m_split = np.asarray(assemble("rbgs", smoothing, weights, fluid))
        m_masked = np.asarray(assemble("rbgs_masked", smoothing, weights, fluid))
        scale = np.abs(m_masked).max()
        np.testing.assert_allclose(m_split, m_masked, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(m_split, m_split.T, rtol=0, atol=1e-12 * scale)
        assert np.linalg.eigvalsh(0.5 * (m_split + m_split.T)).min() > 0


def test_projection_keeps_solid_velocity_inside_obstacles():
    cfg = _case_config(**PROJECTION_CASES["moving_obstacles_2d"])
    g, bcs = cfg.grid, cfg.boundaries
    phi, u_solid = obstacle_fields(cfg, 0.3, jnp.float64)
    fr = fluid_fractions(g, bcs, phi, jnp.float64)
    un, _, _ = project(_random_velocity(g, bcs), g, bcs, fr, u_solid, jnp.zeros(g.shape), je.PressureConfig())
    for a in range(2):
        inside = fr[a] == 0
        assert int(inside.sum()) > 10
        np.testing.assert_allclose(np.asarray(un[a])[inside], np.asarray(u_solid[a])[inside])


# --------------------------------------------------------------------------------------------
# Lid-driven cavity at Re = 100 against Ghia, Ghia and Shin (1982), Tables I and II.


def test_lid_driven_cavity_matches_ghia():
    n = 128
    g = je.Grid((n, n), 1.0 / n)
    bcs = ((je.Side(), je.Side()), (je.Side(), je.Side(velocity=(1.0, 0.0))))
    cfg = je.Config(g, bcs, viscosity=True, advection="maccormack")
    params = je.make_params(cfg, viscosity=0.01)  # Re = U L / nu = 100
    dt = 0.9 / n
    state = je.make_state(cfg, dt=dt)
    advance = jax.jit(lambda s: je.rollout(s, params, cfg, int(round(2.0 / dt))))
    for _ in range(8):  # t = 16: the flow is steady to 1e-4 per two time units
        previous, state = state, advance(state)
    change = float(jnp.max(jnp.abs(state.u[0] - previous.u[0])))
    assert change < 1e-3, change

    ref = np.loadtxt(os.path.join(DATA, "ghia1982_re100_re1000.csv"), delimiter=",", comments="#")
    centres = np.concatenate([[0.0], (np.arange(n) + 0.5) / n, [1.0]])
    u_line = np.concatenate([[0.0], np.asarray(state.u[0])[n // 2, :], [1.0]])  # faces on x = 0.5
    v_line = np.concatenate([[0.0], np.asarray(state.u[1])[:, n // 2], [0.0]])  # faces on y = 0.5
    err_u = np.abs(np.interp(ref[:, 0], centres, u_line) - ref[:, 1])
    err_v = np.abs(np.interp(ref[:, 3], centres, v_line) - ref[:, 4])
    assert err_u.max() < 0.02, err_u
    assert err_v.max() < 0.02, err_v


# --------------------------------------------------------------------------------------------
# Channel (plane Poiseuille) flow: parabolic inflow, open outflow, no-slip walls.


def test_channel_flow_poiseuille():
    nx, ny, H = 64, 16, 1.0
    g = je.Grid((nx, ny), H / ny)
    umax, nu = 1.0, 0.1
    bcs = ((je.Side("inflow", speed=umax, profile="parabolic"), je.Side("open")), (je.Side(), je.Side()))
    cfg = je.Config(g, bcs, viscosity=True)
    params = je.make_params(cfg, viscosity=nu, density=1.0)
    dt = 0.5 * g.spacing[0] / umax
    state = je.make_state(cfg, dt=dt)
    state = jax.jit(lambda s: je.rollout(s, params, cfg, 1200))(state)
    y = (np.arange(ny) + 0.5) * g.spacing[1]
    # The discrete profile of the inflow: 4 s (1 - s) at the cell centres.
    exact = umax * 4 * (y / H) * (1 - y / H)
    u = np.asarray(state.u[0])
    for i in (nx // 2, 3 * nx // 4):
        np.testing.assert_allclose(u[i], exact, atol=0.02 * umax)
    # mass flux is the same through every cross-section
    flux = u.sum(axis=1) * g.spacing[1]
    np.testing.assert_allclose(flux, flux[0], rtol=1e-4)
    # pressure gradient: dp/dx = rho nu u'' = -8 rho nu umax / H^2, in the fully developed part
    p = np.asarray(state.pressure)
    dpdx = np.gradient(p.mean(axis=1), g.spacing[0])[nx // 4 : 3 * nx // 4]
    np.testing.assert_allclose(dpdx, -8 * nu * umax / H**2, rtol=0.03)


def test_inflow_faces_stay_open_next_to_a_solid_elsewhere():
    """Regression: the solid distance is padded with zero gradient at an inflow side, so the inflow
    faces keep their full fluid fraction when an obstacle sits elsewhere in the channel."""
    cfg = _case_config(**PROJECTION_CASES["channel_2d"])
    g = cfg.grid
    phi, _ = obstacle_fields(cfg, 0.0, jnp.float64)
    fr = fluid_fractions(g, cfg.boundaries, phi, jnp.float64)
    np.testing.assert_array_equal(np.asarray(fr[0][0]), 1.0)
    np.testing.assert_array_equal(np.asarray(fr[0][-1]), 1.0)


@pytest.mark.parametrize("smoothing", [0, 1.5])
def test_pressure_config_rejects_a_smoothing_count_below_one(smoothing):
    with pytest.raises(ValueError, match=r"PressureConfig\.smoothing must be an integer in \[1, 100\], got"):
        je.PressureConfig(smoothing=smoothing)


def test_vmapped_solves_equal_each_members_solve_and_jacfwd_equals_jvp():
    """A vmap of ``solve_spd`` (run one member after another on the CPU, ``vmap="auto"``:
    its compiled program nests the solve's loop in the map's) gives each member's own solve, for a
    batch of right-hand sides and for a batch of operators; ``jax.jacfwd`` through the solve (its
    tangent solves batched) equals one ``jax.jvp`` per tangent, and a vmap over operators of that
    ``jax.jacfwd`` (nested batches) each member's own. A Dirichlet-bounded Poisson operator with
    varying face weights, float64."""
    from jaxerode._fluid import multigrid
    from jaxerode._fluid.pcg import solve_spd

    g = je.Grid((12, 10), 0.1)
    open_box = jnp.zeros(g.shape, bool).at[0].set(True)  # q = 0 on the first column: nonsingular

    def weights_of(s):
        # smooth, positive face weights that change with s
        out = []
        for a in range(g.ndim):
            idx = jnp.indices(g.face_shape(a), dtype=jnp.float64)
            out.append(1.0 + 0.5 * jnp.sin(s + idx[0] + 2.0 * idx[1]))
        return tuple(out)

    def solve(s, b, vmap="auto"):
        apply, diag, keep = multigrid.stencil_operator(g, weights_of(s), open_box)
        y, stats = solve_spd(
            apply, b * keep, rtol=1e-12, max_steps=400, preconditioner=lambda r: r / diag, vmap=vmap
        )
        return y, stats["num_steps"]

    bs = jax.random.normal(jax.random.PRNGKey(3), (3,) + g.shape, jnp.float64)
    ss = jnp.asarray([0.0, 0.7, 1.9])
    one = jax.jit(solve)
    shared = jax.jit(jax.vmap(solve, in_axes=(None, 0)))(ss[1], bs)
    both = jax.jit(jax.vmap(solve))(ss, bs)
    loops = jax.jit(jax.vmap(solve)).lower(ss, bs).as_text().count("stablehlo.while")
    assert loops == (2 if jax.default_backend() == "cpu" else 1), loops  # the map's and the solve's
    # PressureConfig.vmap's two explicit modes: a map of solves, or one batched loop (same answer)
    for mode, want_loops in (("sequential", 2), ("batched", 1)):
        fn = jax.vmap(lambda s, b, mode=mode: solve(s, b, mode))
        assert jax.jit(fn).lower(ss, bs).as_text().count("stablehlo.while") == want_loops, mode
    batched = jax.jit(jax.vmap(lambda s, b: solve(s, b, "batched")))(ss, bs)
    np.testing.assert_allclose(batched[0], both[0], rtol=0, atol=1e-11 * float(jnp.abs(both[0]).max()))
    with pytest.raises(ValueError, match="vmap must be one of"):
        solve(ss[0], bs[0], "parallel")
    for i in range(3):
        y_shared, n_shared = one(ss[1], bs[i])
        y_both, n_both = one(ss[i], bs[i])
        assert int(n_both) > 3  # a real iteration, not a trivial solve
        np.testing.assert_allclose(
            shared[0][i], y_shared, rtol=0, atol=1e-12 * float(jnp.abs(y_shared).max())
        )
        np.testing.assert_allclose(both[0][i], y_both, rtol=0, atol=1e-12 * float(jnp.abs(y_both).max()))
        assert int(shared[1][i]) == int(n_shared) and int(both[1][i]) == int(n_both)

    # forward mode: the operator (through theta[0]) and the right-hand side (through theta[1])
    # carry tangents
    def f(theta, b=bs[0]):
        y, _ = solve(theta[0], b * (1.0 + theta[1]))
        return y

    theta = jnp.asarray([0.4, 0.2])
    jac = jax.jit(jax.jacfwd(f))(theta)
    for j in range(2):
        tangent = jnp.zeros(2).at[j].set(1.0)
        _, want = jax.jit(lambda t: jax.jvp(f, (theta,), (t,)))(tangent)
        np.testing.assert_allclose(jac[..., j], want, rtol=0, atol=1e-10 * float(jnp.abs(want).max()))
    thetas = jnp.stack([theta, 2.0 * theta, -theta])
    nested = jax.jit(jax.vmap(jax.jacfwd(f)))(thetas, bs)
    for i in range(3):
        want = jax.jit(jax.jacfwd(f))(thetas[i], bs[i])
        np.testing.assert_allclose(nested[i], want, rtol=0, atol=1e-10 * float(jnp.abs(want).max()))


def test_gradient_programs_have_no_host_callback_and_a_failed_tangent_solve_is_nan():
    """With ``EQX_ON_ERROR=nan`` (``jaxerode.cacheable_gradients``, set for the tests in
    conftest.py and by the ``jaxerode`` command), lineax's check of the tangent and adjoint solves
    is no host callback, so JAX's on-disk cache keeps the gradient programs; a tangent solve that
    stops at its cap gives NaN instead of raising (the primal one still returns its iterate)."""
    import os

    from jaxerode._fluid import multigrid
    from jaxerode._fluid.pcg import solve_spd

    assert os.environ.get("EQX_ON_ERROR") == "nan", "conftest.py sets it unless EQX_ON_ERROR is set"
    assert not je.cacheable_gradients()  # set already: the user's (here conftest's) choice stays
    g = je.Grid((12, 10), 0.1)
    open_box = jnp.zeros(g.shape, bool).at[0].set(True)
    b = jnp.sin(jnp.arange(g.shape[0] * g.shape[1], dtype=jnp.float64).reshape(g.shape))

    def solve(s, max_steps):
        w = tuple(jnp.full(g.face_shape(a), 1.0 + s) for a in range(g.ndim))
        apply, diag, keep = multigrid.stencil_operator(g, w, open_box)
        y, _ = solve_spd(apply, b * keep, rtol=1e-12, max_steps=max_steps, preconditioner=lambda r: r / diag)
        return jnp.sum(y**2)

    text = jax.jit(jax.grad(lambda s: solve(s, 400))).lower(0.3).as_text()
    assert "callback" not in text
    _, tangent = jax.jvp(lambda s: solve(s, 2), (0.3,), (1.0,))
    assert np.isnan(float(tangent))
    value, tangent = jax.jvp(lambda s: solve(s, 400), (0.3,), (1.0,))
    assert np.isfinite(float(value)) and np.isfinite(float(tangent)) and float(tangent) != 0


def test_cacheable_gradients_after_equinox_is_imported():
    """The ``jaxerode`` command calls ``cacheable_gradients`` after jaxerode (and so equinox) is
    imported, with ``EQX_ON_ERROR`` unset, before it traces anything: a gradient through a solve
    has no host callback then, and has one without the call (fresh processes, no conftest.py;
    equinox caches its traced check, so the two cannot share a process)."""
    import subprocess
    import sys

    code = """
import jax, jax.numpy as jnp
import jaxerode as je
from jaxerode._fluid.pcg import solve_spd

def loss(s):
    y, _ = solve_spd(lambda v: (2.0 + s) * v, jnp.ones(8), rtol=1e-10, max_steps=50)
    return jnp.sum(y)

changed = je.cacheable_gradients() if CALL else None
print(changed, "callback" in jax.jit(jax.grad(loss)).lower(0.5).as_text())
"""
    env = {k: v for k, v in os.environ.items() if k != "EQX_ON_ERROR"}
    for call, want in ((False, ["None", "True"]), (True, ["True", "False"])):
        run = [sys.executable, "-c", f"CALL = {call}\n" + code]
        out = subprocess.run(run, capture_output=True, text=True, env=env, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        assert out.stdout.split() == want, (call, out.stdout)
