"""Art direction (issue 30, part 7): the critical shear-stress map of the flume's block fitted so
that the block erodes into a drawn silhouette, on the target shipped with the example and on the
targets shipped with the tests (``tests/data/art_*.png``, drawn by
``examples/fitting/make_target.py``), at the example's resolution and at twice it."""

import os
import sys

import numpy as np
import pytest

from fitting import scenes, solve
from fitting.problem import Problem
from fitting.targets import Camera, Target

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SHIPPED = os.path.join(ROOT, "examples", "fitting", "target_silhouette.png")
# the 1x body grid's box of cell centres (examples/fitting/make_target.py), 30 x 36 pixels
LO, HI, PIXELS = (0.2203125, -0.0484375), (0.5796875, 0.2484375), (30, 36)
# Pa: the map's range (a bounded log transform), as examples/fitting/art_direct.py gives it
BOUNDS = (0.01, 1000.0)


def _art_fit(path, scale=1, max_steps=60):
    """The example's fit (k = 0.06, 0.4 s, softplus 0.5 Pa, uniform start 6 Pa, L-BFGS): returns
    the start's and the fit's IoU of the thresholded silhouettes and the fitted map."""
    raw = scenes.flume(steps=40 * scale, k=0.06, tau_c=6.0, dt=0.01 / scale, scale=scale)
    scene = scenes.parse(raw, **{"erosion.smooth": 0.5})
    camera = Camera.orthographic(None, LO, HI, PIXELS)
    target = Target.from_file(path, 0.4, scene.state.bodies, 0, camera)
    shape = tuple(np.asarray(scene.state.bodies.phi[0]).shape)
    free = {"erosion.tau_c_map": {"start": np.full(shape, 6.0), "bounds": BOUNDS}}
    problem = Problem(scene, free, [target], width=0.5)
    start = problem.iou(problem.theta0())[0]
    result = solve.fit(problem, "lbfgs", mode="bwd", max_steps=max_steps)
    return start, result.iou[0], np.asarray(result.values["erosion.tau_c_map"]), result


def _check(start, end, tau, result):
    assert start <= 0.8, start
    assert end >= 0.95, (start, end, result.reason)
    assert BOUNDS[0] <= tau.min() and tau.max() <= BOUNDS[1], (tau.min(), tau.max())
    assert np.all(np.isfinite(tau))


def test_art_direction_reaches_the_shipped_silhouette():
    """The example's target (a round bite out of the upstream top corner): IoU from 0.8 or less to
    0.95 or more in 60 L-BFGS steps, the map within its range."""
    _check(*_art_fit(SHIPPED))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["art_bite_downstream", "art_groove"])
def test_art_direction_reaches_other_drawn_silhouettes(name):
    """A bite out of the downstream corner (in the block's wake) and a groove in the top face."""
    _check(*_art_fit(os.path.join(HERE, "data", name + ".png")))


@pytest.mark.slow
def test_art_direction_at_twice_the_resolution():
    """The shipped target with both grids twice as fine (fluid 64x32, body 48x40 cells, 80 steps
    of 5 ms; the shear sampled 1/32 m off the surface as at 1x)."""
    _check(*_art_fit(SHIPPED, scale=2))


@pytest.mark.slow
def test_art_direction_in_3d_from_two_cameras():
    """``examples/fitting/art_direct3d.py``: a 3D map (11,520 values) fitted to a block's
    silhouettes from the side and from upstream at once, with their visual hull: each camera's
    IoU from 0.8 or less to 0.95 or more in 60 L-BFGS steps, the map within its range."""
    sys.path.insert(0, os.path.join(ROOT, "examples", "fitting"))
    try:
        import art_direct3d
    finally:
        sys.path.pop(0)
    problem, _ = art_direct3d.build(log=lambda text: None)
    start = problem.iou(problem.theta0())[:2]
    result = solve.fit(problem, "lbfgs", mode="bwd", max_steps=60)
    tau = np.asarray(result.values["erosion.tau_c_map"])
    lo, hi = art_direct3d.BOUNDS
    assert max(start) <= 0.8, start
    assert min(result.iou[:2]) >= 0.95, (start, result.iou, result.reason)
    assert lo <= tau.min() and tau.max() <= hi and np.all(np.isfinite(tau))
