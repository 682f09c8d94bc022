"""A 3D mesh target that ``jaxerode run`` wrote (``meshes/BODY_NNNN.obj``), compared where it is
exact (the simulated level set sampled at the mesh's vertices), recovered from a start 3x away.
The 2D outline SVG of a run: ``test_fitting_far.py``."""

import pytest

from fitting import report, scenes, solve
from fitting.problem import Problem
from fitting.targets import Target
from jaxerode import _cli as cli
from jaxerode import scene as sc


def _run(folder, raw):
    path = folder / "scene.toml"
    path.write_text(report.dumps_toml(raw))
    assert cli.main(["run", str(path), "--out", str(folder / "run")]) == 0
    return sc.load_scene(str(path)), folder / "run"


def _rel_err(values, truth):
    return max(abs(values[k] / v - 1) for k, v in truth.items())


@pytest.mark.slow
def test_3d_obj_mesh_of_a_run_is_a_target(tmp_path):
    """A tablet corroding in acid at A = 25 (the example's is 60), run by ``jaxerode run``; its
    OBJ at t = 0.2 s is a points target: the loss at the truth is round-off, and A is recovered
    within 2% from 3x above. Two-sided (the simulated surface against the mesh's distance too)
    the loss at the truth is within a hundredth of a cell (RMS) and A recovered the same."""
    raw = scenes.bath3d(steps=10, A=25.0)
    raw["time"] = {"frames": 2, "frame_dt": 0.1, "dt": 0.02}
    scene, run = _run(tmp_path, raw)
    mesh = run / "meshes" / "metal_00002.obj"
    truth = {"acid.A": 25.0}
    for mesh_as, at_truth_loss in (("points", 1e-9), ("surface", 5e-5)):
        target = Target.from_file(mesh, 0.2, scene.state.bodies, 0, mesh_as=mesh_as)
        assert target.kind == "points" and len(target.data) > 500
        problem = Problem(scene, {"acid.A": 75.0}, [target])
        at_truth = problem.parameters.theta(truth)
        assert float(problem.jitted_loss(at_truth)) < at_truth_loss, mesh_as
        result = solve.fit(problem, max_steps=30)
        assert result.converged and _rel_err(result.values, truth) < 0.02, (
            mesh_as,
            result.values,
            result.reason,
        )
