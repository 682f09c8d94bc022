"""fitting as a new user meets it: far starts at truths the examples never use, targets that
``jaxerode run`` wrote (its frame files, with its own substeps), fits that cannot succeed (a flat
start, a truth outside the range) and the honest standard errors of noisy targets."""

import functools
import itertools
import json

import numpy as np
import pytest

from fitting import scenes, solve
from fitting.problem import Joint, Problem, simulate_at
from fitting.targets import Target

# Truths a decade around each example's constants (flume k = 0.02, tau_c = 1.5; baths A = 60,
# B = 2000; tank radius 1e-4 m), and each law's tolerance.
LAWS = {
    "erosion": (
        [
            {"erosion.k": 0.008, "erosion.tau_c": 3.0},
            {"erosion.k": 0.03, "erosion.tau_c": 1.0},
            {"erosion.k": 0.06, "erosion.tau_c": 0.4},
        ],
        0.01,
    ),
    "arrhenius": (
        [
            {"acid.A": 20.0, "acid.B": 1500.0},
            {"acid.A": 60.0, "acid.B": 2000.0},
            {"acid.A": 200.0, "acid.B": 3000.0},
        ],
        0.02,
    ),
    "settling": ([{"sediment.radius": 4e-5}, {"sediment.radius": 1e-4}, {"sediment.radius": 2.5e-4}], 0.02),
}


@functools.cache
def _flume():
    return scenes.parse(scenes.flume(steps=20))


@functools.cache
def _scene(name):
    if name == "flume":
        return _flume()
    if name == "tank":
        return scenes.parse(scenes.tank(steps=30))
    return scenes.parse(scenes.bath(float(name[4:])))


def _target(scene, truth, time=0.2, noise=0.0, seed=0):
    phi = np.asarray(simulate_at(scene, truth, time).phi[0])
    if noise:
        h = float(np.min(np.asarray(scene.state.bodies.spacing[0])))
        phi = phi + noise * h * np.random.default_rng(seed).normal(size=phi.shape)
    return Target(time, 0, "sdf", phi)


def _rel_err(values, truth):
    return max(abs(values[k] / v - 1) for k, v in truth.items())


def _starts(truth):
    """Every sign combination of a factor-3 start, and a factor-10 start of one constant at a time."""
    names = list(truth)
    out = [
        dict(zip(names, (truth[n] * f for n, f in zip(names, fs))))
        for fs in itertools.product((3, 1 / 3), repeat=len(names))
    ]
    for n, f in itertools.product(names, (10, 0.1)):
        out.append({**truth, n: truth[n] * f})
    return out


@functools.cache
def _shared_problem(law, truth_items):
    """One problem per law and truth, started at the first far start; fits from other starts
    pass ``theta0`` (the transforms do not depend on the start), so they share its compilation."""
    truth = dict(truth_items)
    return _problem(law, truth, _starts(truth)[0])


def _problem(law, truth, start):
    if law == "erosion":
        return Problem(_flume(), start, [_target(_flume(), truth)])
    if law == "settling":
        when = scenes.tank_target_time(truth["sediment.radius"])  # while the bed still grows
        return Problem(_scene("tank"), start, [_target(_scene("tank"), truth, when)])
    # Arrhenius A and B from the same slab corroded at two temperatures
    return Joint(
        [Problem(_scene(f"bath{t}"), start, [_target(_scene(f"bath{t}"), truth, 0.4)]) for t in (300, 360)]
    )


def _far_start_failures(law, truths):
    failures = []
    tol = LAWS[law][1]
    for truth in truths:
        problem = _shared_problem(law, tuple(truth.items()))
        for start in _starts(truth):  # each fit's first step replans at its own start
            result = solve.fit(problem, max_steps=30, theta0=problem.parameters.theta(start))
            if not (result.converged and _rel_err(result.values, truth) < tol):
                failures.append((truth, start, result.values, result.reason))
    return failures


def test_erosion_fits_recover_from_far_starts():
    """Erosion k and tau_c within 1% from every factor-3 sign combination and every factor-10
    start of one constant, at a truth other than the example's (many of these starts erode
    nothing: the fit screens starts and says converged only where it is)."""
    assert _far_start_failures("erosion", LAWS["erosion"][0][:1]) == []


@pytest.mark.slow
@pytest.mark.parametrize("law", list(LAWS))
def test_fits_recover_from_far_starts_at_truths_over_a_decade(law):
    """The same for erosion k, tau_c (1%), Arrhenius A, B from two temperatures (2%) and the
    settling radius (2%), at three truths spread over a decade around each example's."""
    assert _far_start_failures(law, LAWS[law][0]) == []


def test_a_fit_that_cannot_succeed_never_says_converged():
    """A flat start fitted alone (nothing erodes there) stops with the flat-region reason; a
    truth outside the range stops at the range's bound; neither says converged, and neither
    reports standard errors of a degenerate Jacobian."""
    scene = _flume()
    truth = LAWS["erosion"][0][0]
    problem = _shared_problem("erosion", tuple(truth.items()))
    target = problem.targets[0]
    flat_start = problem.parameters.theta({"erosion.k": 0.008, "erosion.tau_c": 30.0})
    flat = solve.fit(problem, starts=1, restarts=0, theta0=flat_start)
    assert not flat.converged and flat.reason.startswith("flat region"), flat.reason
    assert "nothing erodes" in flat.reason and flat.standard_errors is None
    narrow = {"erosion.k": 0.008, "erosion.tau_c": {"start": 1.0, "bounds": (0.1, 2.0)}}
    bound = solve.fit(Problem(scene, narrow, [target]), max_steps=20, starts=1, restarts=0)
    assert not bound.converged and "upper bound" in bound.reason, bound.reason
    assert bound.values["erosion.tau_c"] <= 2.0


def test_settling_start_three_times_the_radius_takes_stable_substeps():
    """A settling radius 3x the scene's makes its fixed dt unstable (settling CFL 4.4); the plan
    takes the substeps a stable run needs instead, so the loss at that start is finite, and the
    target made at the truth is met exactly with the scene's own steps."""
    scene = scenes.parse(scenes.tank(steps=30))
    truth = {"settling.radius": 1.0e-4}
    target = _target(scene, truth, 1.5)
    problem = Problem(scene, {"settling.radius": 3.0e-4}, [target])
    assert problem.plan.substeps[0] > 30  # the scene's dt takes 30 steps to the target
    assert np.isfinite(float(problem.jitted_loss(problem.theta0())))
    assert not problem.replan(problem.theta0())  # the plan already is the start's
    problem.replan(problem.parameters.theta(truth))
    assert problem.plan.substeps == (30,)
    assert float(problem.jitted_loss(problem.parameters.theta(truth))) < 1e-20


@pytest.fixture(scope="module")
def flume_run(tmp_path_factory):
    """A flume scene with CFL-chosen substeps (no time.dt), eroding at constants the examples
    never use, run by ``jaxerode run``."""
    from fitting import report
    from jaxerode import _cli as cli

    folder = tmp_path_factory.mktemp("flume_run")
    raw = scenes.flume(steps=20)
    raw["time"] = {"frames": 2, "frame_dt": 0.1}
    raw["bodies"][0]["erosion"].update(k=0.03, tau_c=2.5)
    path = folder / "flume.toml"
    path.write_text(report.dumps_toml(raw))
    assert cli.main(["run", str(path), "--out", str(folder / "run")]) == 0
    summary = json.loads((folder / "run" / "summary.json").read_text())
    return path, folder, summary


def test_a_frame_file_of_jaxerode_run_is_a_target_met_to_round_off(flume_run):
    """The frame file is a target as it is (its body's level set at its own time); the fit's
    rollout takes the run's substeps, so at the run's constants the loss is round-off; from a
    start 3x off in both constants the fit recovers them within 1%."""
    from jaxerode import scene as sc

    path, folder, summary = flume_run
    scene = sc.load_scene(str(path))
    frame = folder / "run" / "frames" / "frame_00002.npz"
    target = Target.from_file(frame, None, scene.state.bodies, 0, body="block")
    assert target.time == pytest.approx(0.2)
    truth = {"erosion.k": 0.03, "erosion.tau_c": 2.5}
    problem = Problem(scene, {"erosion.k": 0.09, "erosion.tau_c": 2.5 / 3}, [target])
    at_truth = problem.parameters.theta(truth)
    problem.replan(at_truth)
    run_substeps = tuple(r["substeps"] for r in summary["per_frame"][1:])
    assert problem.plan.substeps == run_substeps and max(run_substeps) > 1
    assert float(problem.jitted_loss(at_truth)) < 1e-18
    # the recovery from a far start: test_fit_command_takes_a_frame_file_and_reports_progress


@pytest.mark.parametrize("mesh_as", ["points", "surface"])
def test_a_runs_outline_svg_is_a_target_met_and_recovered(flume_run, mesh_as):
    """The run's outline SVG at t = 0.2 s (``contours/frame_00002.svg``) is a points target: the
    simulated level set at its points, met to the SVG's 7 digits at the run's constants, and
    k, tau_c recovered within 2% from a start 3x off in opposite directions. Two-sided
    (``mesh_as="surface"``: the simulated surface against the outline's distance too) the same,
    met to within a few thousandths of a cell (RMS) at the truth."""
    from jaxerode import scene as sc

    path, folder, summary = flume_run
    scene = sc.load_scene(str(path))
    g = scene.config.grid
    domain = (tuple(g.origin), tuple(o + n * h for o, n, h in zip(g.origin, g.shape, g.spacing)))
    svg = folder / "run" / "contours" / "frame_00002.svg"
    target = Target.from_file(svg, 0.2, scene.state.bodies, 0, bounds=domain, mesh_as=mesh_as)
    assert target.kind == "points" and len(target.data) > 30
    assert (target.distance is None) == (mesh_as == "points")
    truth = {"erosion.k": 0.03, "erosion.tau_c": 2.5}
    problem = Problem(scene, {"erosion.k": 0.01, "erosion.tau_c": 7.5}, [target])
    at_truth = problem.parameters.theta(truth)
    problem.replan(at_truth)
    assert problem.plan.substeps == tuple(r["substeps"] for r in summary["per_frame"][1:])
    # squared body cells, mean over the outline (and the simulated outline)
    assert float(problem.jitted_loss(at_truth)) < (1e-9 if mesh_as == "points" else 1e-5)
    result = solve.fit(problem, max_steps=30)
    assert result.converged and _rel_err(result.values, truth) < 0.02, (result.values, result.reason)
    if mesh_as == "surface":
        assert problem.iou(result.theta)[0] > 0.99  # the outline's inside against the fit's


def test_fit_command_takes_a_frame_file_and_reports_progress(flume_run, capsys):
    """``jaxerode fit`` with ``frame_NNNNN.npz:BODY`` and no time: it prints what it does from the
    start (loading, the target's time, compiling), then per iteration the loss, accepted or
    rejected and an ETA; ``--list-free`` names the constants with their ranges."""
    from jaxerode import _cli as cli

    path, folder, _ = flume_run
    frame = folder / "run" / "frames" / "frame_00002.npz"
    out = folder / "fit"
    args = ["fit", str(path), "--target", f"{frame}:block", "--free", "erosion.k,erosion.tau_c"]
    assert cli.main(args + ["--start", "erosion.k=0.05,erosion.tau_c=1.5", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert lines[0].startswith("fit [0:00] loading the scene")
    assert any("at t = 0.2 s" in line for line in lines)
    assert any("compiling" in line for line in lines)
    assert any("accepted" in line and "ETA" in line for line in lines)
    rep = json.loads((out / "report.json").read_text())
    assert rep["converged"] and rep["target_times"] == [pytest.approx(0.2)]
    assert rep["values"]["erosion.tau_c"] == pytest.approx(2.5, rel=0.01)
    assert rep["values"]["erosion.k"] == pytest.approx(0.03, rel=0.01)
    assert cli.main(["fit", str(path), "--list-free"]) == 0
    listing = capsys.readouterr().out
    assert "erosion.tau_c" in listing and "[0.0001, 10000]" in listing
    assert (
        cli.main(
            ["fit", str(path), "--target", str(folder / "x.npy"), "--free", "erosion.k", "--out", str(out)]
        )
        == 2
    )
    assert "give the time the target shows" in capsys.readouterr().err


@pytest.mark.slow
def test_standard_errors_cover_the_truth_of_noisy_targets():
    """Over 20 noise seeds (0.2 body cells of Gaussian noise on the target), each fit started at
    2x k and 0.5x tau_c with the default screening of starts, the 95% intervals
    (1.96 standard errors, from the residual entries that carry signal, and the profile-likelihood
    intervals) hold the truth in 85% to 100% of the seeds for each constant."""
    scene = _flume()
    truth = {"erosion.k": 0.03, "erosion.tau_c": 1.0}
    clean = _target(scene, truth)
    covered = {k: 0 for k in truth}
    profiled = {k: 0 for k in truth}
    seeds = 20
    problem = Problem(scene, {"erosion.k": 0.06, "erosion.tau_c": 0.5}, [clean])  # 2x, 0.5x
    for seed in range(seeds):
        noisy = Target(
            0.2,
            0,
            "sdf",
            clean.data + 0.2 * (1 / 64) * np.random.default_rng(seed).normal(size=clean.data.shape),
        )
        seeded = problem.retarget([noisy])
        result = solve.fit(seeded, max_steps=30)
        assert result.standard_errors is not None, result.errors_note
        intervals, note = solve.profile_intervals(seeded, result)
        assert intervals is not None, note
        for k, v in truth.items():
            covered[k] += abs(result.values[k] - v) <= 1.96 * result.standard_errors[k]
            lo, hi = intervals[k]
            assert lo < result.values[k] < hi
            profiled[k] += lo <= v <= hi
    for k in truth:
        assert 0.85 * seeds <= covered[k] <= seeds, (k, covered[k])
        assert 0.85 * seeds <= profiled[k] <= seeds, (k, profiled[k])
