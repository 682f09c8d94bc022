"""jaxerode: a differentiable simulator of liquids reshaping solids, in JAX.

After Wojtan, Carlson, Mucha and Turk, "Animating Corrosion and Erosion" (2007); equation numbers
in docstrings refer to that paper.

The public API is what this module exports (``__all__``) and the submodules it names: ``bodies``,
``laws`` (surface laws), ``levelset``, ``rigid`` (rigid dynamics, contacts), ``timestep`` (stability bounds and substep plans),
``outputs`` (what a run writes), ``simulate`` (the outer loop), ``scene`` (the scene format) and
``meshes`` (imported on first use: it needs scikit-image and trimesh). The modules whose names
start with an underscore (``_world``, ``_grid``, ``_fluid``, ``_phenomena``, ...) are internal, as
in the JAX libraries: what they hold that users need is exported here, and the rest may change
without notice.
"""

from . import bodies, laws, levelset, outputs, rigid, scene, simulate, timestep
from .bodies import Bodies, BodySettings, add_body, mass_properties
from ._boundary import Side, closed_box, periodic_box
from ._cache import cacheable_gradients, use_compile_cache
from ._fluid.pressure import PressureConfig
from ._frame import Frame
from ._grid import Grid
from .outputs import OutputError, OutputFolder, colormap, preview_image
from .rigid import RigidConfig, RigidParams, SplitConfig
from ._phenomena.acid import AcidConfig, Reaction
from ._phenomena.bubbles import BubbleConfig
from ._phenomena.erosion import ErosionConfig
from ._phenomena.sediment import SedimentConfig
from .scene import Scene, SceneError, load_scene
from ._shapes import Obstacle
from .simulate import SimulationError, run
from .timestep import Plan, Schedule, plan
from ._world import (
    Config,
    Params,
    ScalarField,
    State,
    checkpoint_plan,
    make_params,
    make_state,
    make_step,
    rollout,
    step,
)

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
    "RigidConfig",
    "RigidParams",
    "ScalarField",
    "Scene",
    "SceneError",
    "Schedule",
    "SedimentConfig",
    "Side",
    "SimulationError",
    "SplitConfig",
    "State",
    "add_body",
    "bodies",
    "cacheable_gradients",
    "checkpoint_plan",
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
    "rigid",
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
