"""jaxerode: a differentiable simulator of liquids reshaping solids, in JAX.

After Wojtan, Carlson, Mucha and Turk, "Animating Corrosion and Erosion" (2007); equation numbers
in docstrings refer to that paper.

The public API is what this module exports (``__all__``) and the submodules it names: ``bodies``,
``laws`` (surface laws), ``levelset``, ``timestep`` (stability bounds and substep plans),
``outputs`` (what a run writes), ``simulate`` (the outer loop), ``scene`` (the scene format) and
``meshes`` (imported on first use: it needs scikit-image and trimesh). Other modules are internal and may change without notice.
"""

from . import bodies, laws, levelset, outputs, scene, simulate, timestep
from .bodies import Bodies, BodySettings, add_body, mass_properties
from .boundary import Side, closed_box, periodic_box
from .cache import use_compile_cache
from .fluid.pressure import PressureConfig
from .frame import Frame
from .grid import Grid
from .outputs import OutputError, OutputFolder, colormap, preview_image
from .phenomena.acid import AcidConfig, Reaction
from .phenomena.bubbles import BubbleConfig
from .phenomena.erosion import ErosionConfig
from .phenomena.sediment import SedimentConfig
from .scene import Scene, SceneError, load_scene
from .shapes import Obstacle
from .simulate import SimulationError, run
from .timestep import Plan, Schedule, plan
from .world import Config, Params, ScalarField, State, make_params, make_state, make_step, rollout, step

__all__ = [
    "AcidConfig",
    "Bodies",
    "BodySettings",
    "BubbleConfig",
    "Config",
    "ErosionConfig",
    "Frame",
    "Grid",
    "Obstacle",
    "OutputError",
    "OutputFolder",
    "Params",
    "Plan",
    "PressureConfig",
    "Reaction",
    "ScalarField",
    "Scene",
    "SceneError",
    "Schedule",
    "SedimentConfig",
    "Side",
    "SimulationError",
    "State",
    "add_body",
    "bodies",
    "closed_box",
    "colormap",
    "laws",
    "levelset",
    "load_scene",
    "make_params",
    "make_state",
    "make_step",
    "mass_properties",
    "meshes",
    "outputs",
    "periodic_box",
    "plan",
    "preview_image",
    "rollout",
    "run",
    "scene",
    "simulate",
    "step",
    "timestep",
    "use_compile_cache",
]
__version__ = "0.1.0"


def __getattr__(name: str):
    # ``jaxerode.meshes`` on first use: scikit-image and trimesh cost a second to import.
    if name == "meshes":
        import importlib

        return importlib.import_module(".meshes", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
