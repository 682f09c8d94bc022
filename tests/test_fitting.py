"""fitting: recovery of erosion, Arrhenius and settling constants from synthetic targets made by the
simulator at known values, gradients of every loss against float64 central differences in both
modes, art direction by a silhouette, and the ways a fit stops."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from fitting import losses, scenes, solve
from fitting.problem import Joint, Problem, simulate_at
from fitting.targets import Camera, Target
from jaxerode import timestep


@functools.cache
def _flume():
    return scenes.parse(scenes.flume(steps=20))


@functools.cache
def _tank():
    return scenes.parse(scenes.tank(steps=30))


def _synthetic(scene, free_truth, time, kind="sdf", camera=None):
    """The body's shape at ``time`` simulated at the true values: an SDF target (or a silhouette)."""
    bodies = simulate_at(scene, free_truth, time)
    if kind == "sdf":
        return Target(time, 0, "sdf", np.asarray(bodies.phi[0]))
    mask = losses.silhouette(bodies, 0, camera, float(np.min(np.asarray(scene.state.bodies.spacing[0]))))
    return Target(time, 0, "silhouette", (np.asarray(mask) > 0.5).astype(float), camera)


def _rel_err(values, truth):
    return max(abs(values[k] / v - 1) for k, v in truth.items())


@pytest.mark.slow
def test_erosion_k_and_tau_c_recovered():
    """Erosion k and tau_c from one eroded shape, started from twice and half of them: within 1%
    in at most 30 Levenberg-Marquardt iterations (forward mode). (By default the far starts of
    ``test_fitting_far.py`` cover erosion recovery, at another truth.)"""
    scene = _flume()
    truth = {"erosion.k": 0.02, "erosion.tau_c": 1.5}
    target = _synthetic(scene, truth, 0.2)
    problem = Problem(scene, {"erosion.k": 0.04, "erosion.tau_c": 0.75}, [target])
    result = solve.fit(problem, "levenberg_marquardt", max_steps=30)
    assert _rel_err(result.values, truth) < 0.01, result.values
    assert result.iterations <= 30 and result.converged, result.reason
    assert result.history[-1] < 1e-6 * result.history[0]
    assert set(result.standard_errors) == set(truth)


@pytest.mark.slow
def test_arrhenius_A_and_B_recovered_from_two_temperatures():
    """A and B from corroded shapes at 300 K and 360 K, started from twice A and half B: within 2%
    in at most 30 iterations."""
    truth = {"acid.A": 60.0, "acid.B": 2000.0}
    problems = []
    for temperature in (300.0, 360.0):
        scene = scenes.parse(scenes.bath(temperature))
        target = _synthetic(scene, truth, 0.4)
        problems.append(Problem(scene, {"acid.A": 120.0, "acid.B": 1000.0}, [target]))
    result = solve.fit(Joint(problems), "levenberg_marquardt", max_steps=30)
    assert _rel_err(result.values, truth) < 0.02, result.values
    assert result.iterations <= 30 and result.converged, result.reason


@pytest.mark.slow
def test_settling_radius_recovered_from_a_deposited_bed():
    """The particle radius from the bed deposited after 1.5 s, started from half of it: within 2%
    in at most 30 iterations (the alias settling.radius)."""
    scene = _tank()
    truth = {"sediment.radius": 1.0e-4}
    target = _synthetic(scene, truth, 1.5)
    grown = float(np.max(np.asarray(scene.state.bodies.phi[0]) - target.data))
    assert grown > 0.5 * float(scene.state.bodies.spacing[0, 0])  # the bed grew by over half a cell
    problem = Problem(scene, {"settling.radius": 0.5e-4}, [target])
    result = solve.fit(problem, "levenberg_marquardt", max_steps=30)
    assert _rel_err(result.values, truth) < 0.02, result.values
    assert result.iterations <= 30


@pytest.mark.slow
def test_joint_of_like_experiments_runs_one_batched_rollout():
    """A Joint of baths that differ only in temperature (a Param) runs them as one vmap-ed
    rollout, with the residuals and their forward-mode tangents of one rollout per problem; a
    problem with other steps makes the Joint fall back to one rollout each."""
    steps = 2
    problems = []
    for temperature in (300.0, 360.0):
        scene = scenes.parse(scenes.bath(temperature, steps=steps))
        target = np.asarray(scene.state.bodies.phi[0]) + 0.003
        problems.append(
            Problem(scene, {"acid.A": 120.0, "acid.B": 1000.0}, [Target(steps * 0.02, 0, "sdf", target)])
        )
    joint = Joint(problems)
    assert joint.batched
    theta = jnp.asarray(joint.theta0()) + jnp.array([0.1, -0.2])
    tangent = jnp.array([0.3, 0.7])
    batched = jax.jit(lambda t: jax.jvp(joint.residuals, (t,), (tangent,)))(theta)
    looped = jax.jit(lambda t: [jax.jvp(p.residuals, (t,), (tangent,)) for p in problems])(theta)
    for k in range(2):
        ref = np.concatenate([np.asarray(r[k]) for r in looped])
        assert np.max(np.abs(ref)) > 0
        np.testing.assert_allclose(np.asarray(batched[k]), ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))
    later = Problem(problems[1].scene, {"acid.A": 120.0, "acid.B": 1000.0}, [Target(0.02, 0, "sdf", target)])
    assert not Joint([problems[0], later]).batched
    # plans of other lengths in room for more: the steps only one takes are taken by it alone,
    # those no problem takes by none (skipped outside the vmap), in value and in reverse mode
    problems[1]._set_plan(timestep.Plan(steps * 0.02, (2 * steps,)))
    for p in problems:
        p._reserve((2 * steps + 2,))
    grads = jax.jit(jax.grad(joint.loss))(theta)
    looped = sum(jax.jit(jax.grad(p.loss))(theta) for p in problems)
    assert np.max(np.abs(np.asarray(looped))) > 0
    np.testing.assert_allclose(np.asarray(grads), np.asarray(looped), rtol=1e-12)


CONSTANTS = {
    "flume": (
        _flume,
        {"erosion.k": 0.02, "erosion.tau_c": 1.0, "erosion.K": 1.0, "erosion.m": 0.5, "erosion.a": 1.0},
    ),
    "tank": (
        _tank,
        {
            "sediment.radius": 1e-4,
            "sediment.particle_density": 2650.0,
            "sediment.fluid_density": 1000.0,
            "sediment.viscosity": 1e-3,
            "sediment.c_max": 0.7,
            "sediment.n": 5.0,
        },
    ),
    "bath": (
        functools.cache(lambda: scenes.parse(scenes.bath(330.0, heat=50.0))),
        {
            "acid.A": 60.0,
            "acid.B": 2000.0,
            "acid.molar_mass": 1.0,
            "acid.etch": 0.2,
            "acid.heat": 50.0,
            "acid.heat_capacity": 1.0,
        },
    ),
}


def _all_losses(scene, free):
    """theta -> the four losses (SDF band, occupancy, two-sided surface, silhouette) of the shape
    after 20+ steps against a target a little off the start shape."""
    phi0 = np.asarray(scene.state.bodies.phi[0])
    h = float(np.min(np.asarray(scene.state.bodies.spacing[0])))
    target = phi0 + 0.7 * h  # the start shape shrunk by 0.7 cells
    lo = np.asarray(scene.state.bodies.world_points()[0]).reshape(-1, 2).min(0)
    hi = np.asarray(scene.state.bodies.world_points()[0]).reshape(-1, 2).max(0)
    camera = Camera.orthographic(None, lo, hi, (20, 20))
    time = scene.dt * 20 if scene.config.sediment is None else scene.dt * 30
    mask = np.asarray(losses.silhouette(_with_phi(scene.state.bodies, jnp.asarray(target)), 0, camera, h))
    problems = [
        Problem(scene, free, [Target(time, 0, "sdf", target)], residual=r)
        for r in ("sdf", "occupancy", "surface")
    ] + [Problem(scene, free, [Target(time, 0, "silhouette", mask, camera)])]

    def f(theta):
        bodies = problems[0].simulate(theta)  # one rollout for the four losses
        return jnp.stack([0.5 * jnp.sum(p.residuals_of(bodies, theta) ** 2) for p in problems])

    return problems[0], f


def _with_phi(bodies, phi):
    return eqx.tree_at(lambda b: b.phi, bodies, bodies.phi.at[0].set(phi))


@pytest.mark.parametrize(
    "case",
    ["flume", pytest.param("tank", marks=pytest.mark.slow), pytest.param("bath", marks=pytest.mark.slow)],
)
def test_every_constant_gradient_matches_central_differences(case):
    """For every fit-able constant of the law (erosion, settling, acid): the gradient of each loss
    through 20 or more coupled steps matches float64 central differences to a relative 1e-4, and
    forward mode (a JVP per constant) matches reverse mode (jacrev)."""
    make, free = CONSTANTS[case]
    problem, f = _all_losses(make(), free)
    theta = jnp.asarray(problem.theta0())
    rev = np.asarray(jax.jit(jax.jacrev(f))(theta))
    # One program gives the losses and their forward-mode derivative; the differences take their
    # values from it, which spares a compilation (this test is bound by compile time). Its primal
    # is the forward's: test_levelset and test_grid check that for the derivative rules.
    jvp = jax.jit(lambda th, v: jax.jvp(f, (th,), (v,)))
    eps = 1e-5
    for i, name in enumerate(problem.parameters.names):
        unit = jnp.zeros_like(theta).at[i].set(1.0)
        fd = (np.asarray(jvp(theta + eps * unit, unit)[0]) - np.asarray(jvp(theta - eps * unit, unit)[0])) / (
            2 * eps
        )
        value, fwd = (np.asarray(x) for x in jvp(theta, unit))
        for j, loss in enumerate(("sdf", "occupancy", "surface", "silhouette")):
            scale = max(abs(fd[j]), 1e-8 * abs(float(value[j])), 1e-12)
            assert abs(rev[j, i] - fd[j]) <= 1e-4 * scale, (name, loss, rev[j, i], fd[j])
            assert abs(fwd[j] - rev[j, i]) <= 1e-6 * max(abs(rev[j, i]), 1e-12), (name, loss)
        assert np.any(np.abs(fd) > 0), name  # the constant matters to at least one loss


@pytest.mark.slow
def test_tau_c_map_directional_derivative_and_long_rollout_stays_finite():
    """The whole tau_c map (with the smoothed kink, as for fitting): the reverse-mode gradient
    along a random direction matches central differences (1e-4) and forward mode; and a gradient
    through 500 steps stays finite."""
    scene = scenes.parse(scenes.flume(steps=20), erosion={"smooth": 0.2})
    shape = tuple(np.asarray(scene.state.bodies.phi[0]).shape)
    free = {"erosion.tau_c_map": np.full(shape, 1.0), "erosion.k": 0.02}
    problem, f = _all_losses(scene, free)
    theta = jnp.asarray(problem.theta0())
    v = np.random.default_rng(0).normal(size=theta.shape)
    v = jnp.asarray(v / np.linalg.norm(v))
    loss = lambda t: f(t)[0] + f(t)[3]  # noqa: E731  (the SDF and the silhouette losses)
    fj = jax.jit(loss)
    g = jax.jit(jax.grad(loss))(theta)
    eps = 1e-5
    fd = (float(fj(theta + eps * v)) - float(fj(theta - eps * v))) / (2 * eps)
    assert abs(float(g @ v) - fd) <= 1e-4 * abs(fd), (float(g @ v), fd)
    assert abs(float(jax.jvp(fj, (theta,), (v,))[1]) - fd) <= 1e-4 * abs(fd)
    long = scenes.parse(scenes.flume(steps=500, dt=0.002))
    shrunk = np.asarray(long.state.bodies.phi[0]) + 0.01
    p = Problem(long, ["erosion.k", "erosion.tau_c"], [Target(1.0, 0, "sdf", shrunk)])
    grad = np.asarray(jax.jit(jax.grad(p.loss))(jnp.asarray(p.theta0())))
    assert np.all(np.isfinite(grad)) and np.any(grad != 0)


def _block_camera(pixels=(36, 48)):
    """A 2D camera over the flume's block (0.24 m x 0.18 m around it), 5 mm pixels."""
    return Camera.orthographic(None, (0.28, 0.01), (0.52, 0.19), pixels)


@pytest.mark.slow
def test_art_direction_reaches_the_target_silhouette():
    """Fit the critical shear-stress map (one value per body cell, L-BFGS, reverse mode) so that the
    block's silhouette matches a target made with a map that protects its top-left: the silhouette
    IoU goes from 0.8 or less to 0.95 or more."""
    scene = scenes.parse(scenes.flume(steps=40, k=0.025, tau_c=0.5), erosion={"smooth": 0.5})
    shape = tuple(np.asarray(scene.state.bodies.phi[0]).shape)
    x = np.asarray(scene.state.bodies.local_points()[0])
    wanted = np.where((x[..., 0] < 0.0) & (x[..., 1] > 0.0), 30.0, 0.5)
    camera = _block_camera()
    target = _synthetic(scene, {"erosion.tau_c_map": wanted}, 0.4, "silhouette", camera)
    # silhouettes half a body cell soft, so that the soft masks stay close to the binary target
    problem = Problem(scene, {"erosion.tau_c_map": np.full(shape, 0.5)}, [target], width=0.5)
    start = problem.iou(problem.theta0())[0]
    assert start <= 0.8
    result = solve.fit(problem, "lbfgs", max_steps=60)
    assert result.iou[0] >= 0.95, (start, result.iou, result.soft_iou, result.reason)


def test_least_squares_jacobian_rule_matches_autodiff():
    """The residuals' JVP rule that least-squares fits linearise (the Jacobian built once by
    jacfwd, applied as a matrix): its values, its linear map and that map's transpose equal
    autodiff of the plain function; the linear map is one matrix product; and Levenberg-Marquardt,
    Gauss-Newton and dogleg (which transposes the map) reach Rosenbrock's minimum through it."""

    def f(t):
        return jnp.stack([t[0] ** 2 * t[1], jnp.sin(t[1]), t[0] * jnp.exp(t[1]), t[0]])

    theta, v, w = jnp.array([0.3, -1.2]), jnp.array([0.7, 0.4]), jnp.array([1.0, -2.0, 0.5, 3.0])
    y, lin = jax.linearize(lambda t: solve._materialised(lambda t, _: f(t))(t, None), theta)
    y0, lin0 = jax.linearize(f, theta)
    np.testing.assert_allclose(y, y0, rtol=1e-15)
    np.testing.assert_allclose(lin(v), lin0(v), rtol=1e-14)
    np.testing.assert_allclose(
        jax.linear_transpose(lin, theta)(w)[0], jax.linear_transpose(lin0, theta)(w)[0], rtol=1e-14
    )
    assert [e.primitive.name for e in jax.make_jaxpr(lin)(v).eqns] == ["dot_general"]

    rosenbrock = solve._materialised(lambda t, _: jnp.stack([10 * (t[1] - t[0] ** 2), 1 - t[0]]))
    for name in solve.LEAST_SQUARES:
        opt = solve.make_solver(name, rtol=1e-10, atol=1e-12)
        sol = optx.least_squares(rosenbrock, opt, jnp.array([-1.2, 1.0]), max_steps=100)
        np.testing.assert_allclose(sol.value, [1.0, 1.0], atol=1e-8, err_msg=name)


def test_stops_and_errors():
    """Unknown names list what the scene has; a constant that cannot change the loss stops with a
    reason; a NaN in the loss names the parameter values."""
    scene = _flume()
    target = Target(0.2, 0, "sdf", np.asarray(scene.state.bodies.phi[0]) + 0.01)
    with pytest.raises(ValueError, match=r"no such constant.*it has: erosion\.k, erosion\.K"):
        Problem(scene, ["erosion.kk"], [target])
    with pytest.raises(ValueError, match="log transform needs a positive start"):
        Problem(scene, {"erosion.k": -1.0}, [target])
    with pytest.raises(ValueError, match="checkpoint must be 'auto', 'chunk', 'step' or 'none', got 'all'"):
        Problem(scene, ["erosion.k"], [target], checkpoint="all")
    # the small flume keeps every step's intermediates; a 3D flume at 64^3 checkpoints every step
    assert Problem(scene, ["erosion.k"], [target])._mode(5) == "none"
    # 200 steps of it pass the budget (3 MB a step), a chunk of them does not
    long = Problem(scene, ["erosion.k"], [Target(2.0, 0, "sdf", target.data)])
    assert [mode for _, _, mode in long._plan] == ["chunk"]
    kept = Problem(scene, ["erosion.k"], [target], checkpoint="none", chunk=7)
    assert [(mode, chunk) for _, chunk, mode in kept._plan] == [("none", 0)]
    big = scenes.parse(scenes.flume3d(1000))
    big_target = Target(big.dt, 0, "sdf", np.asarray(big.state.bodies.phi[0]))
    assert Problem(big, ["erosion.k"], [big_target])._mode(25) == "step"
    # no smoke or heat in the flume: buoyancy cannot change the shape
    flat = Problem(scene, {"fluid.buoyancy_density": {"start": 0.0, "transform": "linear"}}, [target])
    result = solve.fit(flat, "levenberg_marquardt", max_steps=10)
    assert not result.converged and result.reason.startswith("flat region: the targets do not change")
    assert result.standard_errors is None and "unavailable" in result.errors_note
    # an absurd erosion constant sends the level set to infinity
    blowup = Problem(scene, {"erosion.k": {"start": 1e300, "transform": "linear"}}, [target])
    with pytest.raises(solve.FitError, match=r"NaN or infinite at erosion\.k = 1e\+300"):
        solve.fit(blowup, max_steps=3)


def test_fit_command_writes_the_fitted_scene_report_and_pictures(tmp_path):
    """``jaxerode fit`` on a scene file and an .npy target: progress per iteration, a fitted scene
    file that parses and holds the recovered constant (1%), the JSON report and the pictures; a
    free name the scene lacks is a one-line error listing the names it has (status 2)."""
    from fitting import report
    from jaxerode import _cli as cli
    from jaxerode import scene as sc

    raw = scenes.flume(steps=20)
    path = tmp_path / "flume.toml"
    path.write_text(report.dumps_toml(raw))
    scene = sc.load_scene(str(path))
    target = _synthetic(scene, {"erosion.k": 0.02}, 0.2)
    np.save(tmp_path / "target.npy", target.data)
    out = tmp_path / "out"
    args = ["fit", str(path), "--target", f"{tmp_path / 'target.npy'}@0.2", "--free", "erosion.k"]
    status = cli.main(args + ["--start", "erosion.k=0.01", "--out", str(out), "--max-steps", "20"])
    assert status == 0
    fitted = sc.load_scene(str(out / "fitted.toml"))
    assert float(fitted.params.erosion.k[0]) == pytest.approx(0.02, rel=0.01)
    rep = __import__("json").loads((out / "report.json").read_text())
    assert rep["values"]["erosion.k"] == pytest.approx(0.02, rel=0.01) and rep["iterations"] >= 1
    for name in ("loss.png", "compare_0.png", "fitted_block.svg"):
        assert (out / name).stat().st_size > 0
    status = cli.main(
        [
            "fit",
            str(path),
            "--target",
            str(tmp_path / "target.npy"),
            "--free",
            "erosion.kk",
            "--out",
            str(out),
        ]
    )
    assert status == 2
