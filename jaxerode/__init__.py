"""jaxerode: a differentiable simulator of liquids reshaping solids, in JAX.

After Wojtan, Carlson, Mucha and Turk, "Animating Corrosion and Erosion" (2007); equation numbers
in docstrings refer to that paper.
"""

from . import simulate
from .boundary import Side, closed_box, periodic_box
from .fluid.pressure import PressureConfig
from .grid import Grid
from .scene import Scene, SceneError, load_scene
from .shapes import Obstacle
from .world import Config, Params, ScalarField, State, make_params, make_state, make_step, rollout, step

__all__ = [
    "Config",
    "Grid",
    "Obstacle",
    "Params",
    "PressureConfig",
    "ScalarField",
    "Scene",
    "SceneError",
    "Side",
    "State",
    "closed_box",
    "load_scene",
    "make_params",
    "make_state",
    "make_step",
    "periodic_box",
    "rollout",
    "simulate",
    "step",
]
__version__ = "0.1.0"
