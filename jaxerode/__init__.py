"""jaxerode: a differentiable simulator of liquids reshaping solids, in JAX.

After Wojtan, Carlson, Mucha and Turk, "Animating Corrosion and Erosion" (2007); equation numbers
in docstrings refer to that paper.
"""

from . import bodies, levelset, simulate
from .bodies import Bodies, BodySettings, add_body, mass_properties
from .boundary import Side, closed_box, periodic_box
from .cache import use_compile_cache
from .frame import Frame
from .fluid.pressure import PressureConfig
from .grid import Grid
from .phenomena.erosion import ErosionConfig
from .phenomena.sediment import SedimentConfig
from .scene import Scene, SceneError, load_scene
from .shapes import Obstacle
from .world import Config, Params, ScalarField, State, make_params, make_state, make_step, rollout, step

__all__ = [
    "Bodies",
    "BodySettings",
    "Config",
    "ErosionConfig",
    "Frame",
    "Grid",
    "Obstacle",
    "Params",
    "PressureConfig",
    "ScalarField",
    "Scene",
    "SceneError",
    "SedimentConfig",
    "Side",
    "State",
    "add_body",
    "bodies",
    "closed_box",
    "levelset",
    "load_scene",
    "make_params",
    "mass_properties",
    "make_state",
    "make_step",
    "periodic_box",
    "rollout",
    "simulate",
    "step",
    "use_compile_cache",
]
__version__ = "0.1.0"
