"""Scene files: a TOML description of a simulation -> :class:`Scene` (Config, State, Params, run settings).

The schema is a set of tables of :class:`Key` entries (``GRID``, ``TIME``, ``FLUID``, ...), one per TOML
section. Reading a section checks every key against its table, so an unknown key, a wrong type, a
value out of range or a vector of the wrong length is reported before any simulation work, as a
:class:`SceneError` that names the file, the key path and the value::

    plume.toml: grid.spacing = -0.1: must be positive

A new capability adds a table (and a builder that turns the parsed table into Config/Params
entries); the checking comes with it. The format is documented in ``docs/scenes.md``.

Conventions: lengths in the scene's length unit (metres by default), times in seconds, y is up
(gravity defaults to -9.81 along y), vectors have one entry per grid axis.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import functools
import hashlib
import importlib.resources
import itertools
import json
import math
import os
import re
import tomllib
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import bodies as solid
from . import _boundary as bc
from . import _density as density_fields
from . import laws, levelset, rigid as rigid_mod, _settings as settings
from . import _shapes as prim
from ._fluid.pressure import PressureConfig
from ._frame import Frame, rotation_matrix
from ._grid import Grid
from ._phenomena import acid as acid_law
from ._phenomena import bubbles as bubble_law
from ._phenomena import erosion as erosion_law
from ._phenomena import sediment as sediment_law
from ._shapes import SHAPES, Obstacle
from ._errors import SceneError
from ._settings import check as check_settings
from ._settings import setting
from .timestep import check_fixed_dt
from ._world import (
    FIELD_CONSTANTS,
    FLUID_CONSTANTS,
    Config,
    Params,
    ScalarField,
    State,
    make_params,
    make_state,
)


# ---------------------------------------------------------------------------------------------
# Schema machinery.

_REQUIRED = object()


@dataclasses.dataclass
class _Ctx:
    """What a parser needs beyond the value: the file name for messages, the grid dimension and
    the field names once they are known."""

    source: str
    ndim: int | None = None
    fields: tuple[str, ...] = ()
    base_dir: str = "."  # where the files a scene names (meshes, densities) are looked up
    files: list = dataclasses.field(default_factory=list)  # the files read, for the fingerprint
    where: str = ""  # the key being read, for an error that no parser reports (RecursionError, ...)

    def fail(self, path: str, value: Any, message: str):
        raise SceneError(_one_line(f"{self.source}: {path} = {_fmt(value)}: {message}"))

    def fail_key(self, path: str, message: str):
        raise SceneError(_one_line(f"{self.source}: {path}: {message}"))


Parser = Callable[[Any, str, _Ctx], Any]


@dataclasses.dataclass(frozen=True)
class Key:
    """One key of a section: how to parse it and its default (``_REQUIRED`` when it must be given;
    ``None`` when it is optional without a fixed default)."""

    parse: Parser
    default: Any = None


def _fmt(value: Any, limit: int = 60) -> str:
    """A value as TOML would spell it, shortened for messages."""
    s = _spell(value, limit + 1, 0)
    return s if len(s) <= limit else s[: limit - 3] + "..."


# Containers deeper than this are spelled [...] in messages (a deeply nested value must not
# exhaust the recursion limit while its error is being written).
_FMT_DEPTH = 8


def _spell(value: Any, budget: int, depth: int) -> str:
    """``value`` as TOML spells it, stopping soon after ``budget`` characters (a huge array or
    string costs no more than a short one)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        # str() of an integer past 4300 digits raises ValueError; nobody reads such a number anyway.
        if value.bit_length() > 256:
            return f"<an integer of {int(value.bit_length() * math.log10(2)) + 1} digits>"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value[:budget])
    if isinstance(value, float):
        return repr(value)  # nan, inf and -inf are spelled as in TOML too
    if isinstance(value, (list, tuple, dict)):
        if depth >= _FMT_DEPTH:
            return "[...]" if not isinstance(value, dict) else "{...}"
        items = value.items() if isinstance(value, dict) else ((None, v) for v in value)
        parts, used = [], 2
        for k, v in items:
            if used > budget:
                parts.append("...")
                break
            text = _spell(v, budget - used, depth + 1)
            if k is not None:
                text = f"{_key_text(k)} = {text}"
            parts.append(text)
            used += len(text) + 2
        if isinstance(value, dict):
            return "{ " + ", ".join(parts) + " }"
        return "[" + ", ".join(parts) + "]"
    return repr(value)[:budget]


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
# Characters that end a line for str.splitlines (and the other control characters).
_LINE_BREAKS = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def _key_text(key: Any) -> str:
    """A key as TOML spells it: bare when it can be, else quoted (and shortened)."""
    key = str(key)
    if _BARE_KEY.match(key) and len(key) <= 60:
        return key
    return json.dumps(key if len(key) <= 60 else key[:57] + "...")


def _one_line(message: str) -> str:
    """``message`` with every character that would break the line escaped (the standard is one
    line per error, whatever the file holds)."""
    return _LINE_BREAKS.sub(lambda m: f"\\x{ord(m.group()):02x}", message)


def _suggest(word: str, options) -> str:
    options = list(options)
    close = difflib.get_close_matches(word, options, n=3, cutoff=0.6)
    # Abbreviations ("temp" for "temperature") score low on similarity but are the commonest slip.
    close += [o for o in options if word and o.lower().startswith(word.lower()) and o not in close]
    return f"; did you mean {' or '.join(repr(c) for c in close[:3])}?" if close else ""


def _join(path: str, key: str) -> str:
    key = _key_text(key)
    return f"{path}.{key}" if path else key


def _typename(value: Any) -> str:
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a float",
        str: "a string",
        list: "an array",
        dict: "a table",
    }.get(type(value), type(value).__name__)


FLOAT32_MAX = float(np.finfo(np.float32).max)
FLOAT32_TINY = float(np.finfo(np.float32).tiny)  # the smallest normal float32 (1.18e-38)


def number(*, low=None, high=None, low_open=False, high_open=False, finite=True) -> Parser:
    """A float (ints accepted, booleans rejected) in the given range; a finite one must also be
    within float32's range (magnitude at most 3.4e38), the precision ``jaxerode run`` uses."""

    def parse(v, path, ctx):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            ctx.fail(path, v, f"must be a number, got {_typename(v)}")
        try:
            v = float(v)
        except OverflowError:  # an integer past float64's range
            ctx.fail(path, v, f"is too large (must be at most {FLOAT32_MAX:.3g} in magnitude)")
        if finite and not math.isfinite(v):
            ctx.fail(path, v, "must be finite")
        if finite and abs(v) > FLOAT32_MAX:
            ctx.fail(
                path,
                v,
                f"is out of float32's range (at most {FLOAT32_MAX:.3g} in magnitude; jaxerode runs in float32)",
            )
        if low is not None and (v <= low if low_open else v < low):
            ctx.fail(
                path,
                v,
                "must be positive"
                if (low == 0 and low_open)
                else f"must be {'>' if low_open else '>='} {low:g}",
            )
        if high is not None and (v >= high if high_open else v > high):
            ctx.fail(path, v, f"must be {'<' if high_open else '<='} {high:g}")
        return v

    return parse


POSITIVE = number(low=0.0, low_open=True)
NONNEGATIVE = number(low=0.0)
ANY_NUMBER = number()


# The largest integer any key takes: the simulator counts steps, iterations and cells in int32.
INT32_MAX = 2**31 - 1


def integer(*, low=None, high=None) -> Parser:
    """An integer (floats and booleans rejected) in ``[low, high]``; ``high`` is at most
    ``INT32_MAX`` (2**31 - 1) whatever is asked, so that no integer key can overflow an int32."""
    high = INT32_MAX if high is None else min(high, INT32_MAX)

    def parse(v, path, ctx):
        if isinstance(v, bool) or not isinstance(v, int):
            ctx.fail(path, v, f"must be an integer, got {_typename(v)}")
        if low is not None and v < low:
            ctx.fail(path, v, f"must be >= {low}")
        if v > high:
            ctx.fail(path, v, f"must be <= {high}" + (" (int32)" if high == INT32_MAX else ""))
        if v < -INT32_MAX:
            ctx.fail(path, v, f"must be >= {-INT32_MAX} (int32)")
        return v

    return parse


def boolean() -> Parser:
    """A parser for a TOML boolean (numbers are not accepted)."""

    def parse(v, path, ctx):
        if not isinstance(v, bool):
            ctx.fail(path, v, f"must be true or false, got {_typename(v)}")
        return v

    return parse


def string(choices=None) -> Parser:
    """A string, one of ``choices`` when given (a callable ``ctx -> choices`` for the field names)."""

    def parse(v, path, ctx):
        if not isinstance(v, str):
            ctx.fail(path, v, f"must be a string, got {_typename(v)}")
        opts = choices(ctx) if callable(choices) else choices
        if opts is not None and v not in opts:
            ctx.fail(path, v, f"must be one of {', '.join(json.dumps(o) for o in opts)}{_suggest(v, opts)}")
        return v

    return parse


def vector(elem: Parser, length: int | str | None = "ndim") -> Parser:
    """An array of ``elem``; ``length="ndim"`` needs one entry per grid axis."""

    def parse(v, path, ctx):
        if not isinstance(v, list):
            ctx.fail(path, v, f"must be an array, got {_typename(v)}")
        n = ctx.ndim if length == "ndim" else length
        if n is not None and len(v) != n:
            what = f"one per axis of the {n}D grid" if length == "ndim" else f"{n} entries"
            ctx.fail(path, v, f"must have {n} entries ({what}), got {len(v)}")
        return tuple(elem(x, f"{path}[{i}]", ctx) for i, x in enumerate(v))

    return parse


def scalar_or_vector(elem: Parser) -> Parser:
    """A number for every axis alike, or one per axis."""
    vec = vector(elem)

    def parse(v, path, ctx):
        if isinstance(v, list):
            return vec(v, path, ctx)
        return (elem(v, path, ctx),) * ctx.ndim

    return parse


def mapping(value: Parser) -> Parser:
    """A table with free-form keys (e.g. field names), every value parsed by ``value``."""

    def parse(v, path, ctx):
        if not isinstance(v, dict):
            ctx.fail(path, v, f"must be a table, got {_typename(v)}")
        return {k: value(x, _join(path, k), ctx) for k, x in v.items()}

    return parse


def table(spec: dict[str, Key]) -> Parser:
    """A nested table checked against ``spec``."""

    def parse(v, path, ctx):
        return read_table(v, spec, path, ctx)

    return parse


def tables(spec: dict[str, Key]) -> Parser:
    """An array of tables (``[[name]]``), each checked against ``spec``."""

    def parse(v, path, ctx):
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            name = path.rsplit(".", 1)[-1]
            ctx.fail(path, v, f"must be an array of tables ([[{name}]]), got {_typename(v)}")
        return [read_table(x, spec, f"{path}[{i}]", ctx) for i, x in enumerate(v)]

    return parse


_INHERIT = object()


def range_parser(rng: settings.Range) -> Parser:
    """The parser of a value in ``rng`` (a :class:`jaxerode._settings.Range`)."""
    if rng.kind == "bool":
        return boolean()
    if rng.kind == "str":
        return string(rng.choices)
    if rng.kind == "int":
        return integer(low=rng.low, high=rng.high)
    return number(low=rng.low, high=rng.high, low_open=rng.low_open, high_open=rng.high_open)


def setting_key(cls, name: str, default: Any = _INHERIT) -> Key:
    """The scene key of setting ``name`` of the config dataclass ``cls``
    (:func:`jaxerode._settings.setting`): its range, and its default unless ``default`` is given
    (a field without a default is required)."""
    if default is _INHERIT:
        default = settings.default_of(cls, name)
        default = _REQUIRED if default is dataclasses.MISSING else default
    return Key(range_parser(settings.range_of(cls, name)), default)


def settings_keys(cls, *names: str) -> dict[str, Key]:
    """:func:`setting_key` of each of ``names`` (the scene key has the field's name)."""
    return {name: setting_key(cls, name) for name in names}


def constant_key(c: settings.Constant, default: Any = _INHERIT) -> Key:
    """The scene key of a declared constant: its range, and its default (none: required)."""
    if default is _INHERIT:
        default = _REQUIRED if c.default is None else c.default
    return Key(range_parser(c.range), default)


def constants_keys(constants: dict[str, settings.Constant], *names: str) -> dict[str, Key]:
    """:func:`constant_key` of each of ``names`` (all of ``constants`` when none are named)."""
    return {name: constant_key(constants[name]) for name in names or constants}


def read_table(raw: Any, spec: dict[str, Key], path: str, ctx: _Ctx) -> dict[str, Any]:
    """Check ``raw`` against ``spec``: unknown keys (with close names suggested), required keys,
    each value's type and range. Returns every key of ``spec``, defaults filled in."""
    if not isinstance(raw, dict):
        ctx.fail(path, raw, f"must be a table, got {_typename(raw)}")
    for k, v in raw.items():
        if k not in spec:
            ctx.fail(_join(path, k), v, f"unknown key{_suggest(k, spec)} (known: {', '.join(spec)})")
    out = {}
    for k, key in spec.items():
        if k in raw:
            ctx.where = _join(path, k)
            out[k] = key.parse(raw[k], ctx.where, ctx)
        elif key.default is _REQUIRED:
            _missing(raw, spec, path, k, ctx)
        else:
            out[k] = key.default
    return out


def _missing(raw: dict, known, path: str, key: str, ctx: _Ctx, what: str = "required"):
    """Fail for the required ``key`` absent from ``raw``, naming a given key that looks like a
    misspelling of it (``grid.shpe`` for ``grid.shape``)."""
    given = [str(k) for k in raw if k not in known]
    close = difflib.get_close_matches(key, given, n=1, cutoff=0.6)
    close += [k for k in given if k and key.lower().startswith(k.lower()) and not close]
    hint = f"; {_join(path, close[0])} is given: did you mean {key}?" if close else ""
    ctx.fail_key(_join(path, key), f"missing ({what}{hint})")


# ---------------------------------------------------------------------------------------------
# The schema, one table per section.

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

# Upper bounds of the integer keys (docs/scenes.md lists them). Each is far above any real use and
# low enough that a slip (an extra few zeros) is an error at once instead of a run that hangs,
# allocates the machine's memory or overflows the int32 counters of the compiled loops.
MAX_CELLS_PER_AXIS = 2**20  # fluid and body grids; the memory estimate bounds their product
MAX_FRAMES = 10**6  # time.frames and output.every
MAX_SUBSTEPS = 10**6  # time.max_substeps: fluid steps per frame
# The bounds of the keys that are settings of a config dataclass live on its fields
# (jaxerode._settings.setting): fluid.pressure.*, solids.*, bubbles.*.
MAX_PREVIEW_SIDE = 8192  # pixels per side of a preview drawn more than one pixel per cell
# Names the output files and the NaN report use for themselves.
RESERVED_NAMES = (
    "velocity",
    "pressure",
    "speed",
    "vorticity",
    "t",
    "step",
    "frame",
    "dt",
    "u_x",
    "u_y",
    "u_z",
    "face_x",
    "face_y",
    "face_z",
    "none",
    "bodies",
)
SCHEMES_BY_NAME = {"backward_euler": 1.0, "crank_nicolson": 0.5}
INTERPOLATION = {"linear": 1, "cubic": 3}
COLORMAPS = ("inferno", "viridis", "gray", "coolwarm")


def _field_name(v, path, ctx):
    v = string()(v, path, ctx)
    if not _NAME.match(v):
        ctx.fail(path, v, "must be an identifier (letters, digits, _; not starting with a digit)")
    if v in RESERVED_NAMES:
        ctx.fail(path, v, f"is reserved (reserved names: {', '.join(RESERVED_NAMES)})")
    return v


def _known_field(v, path, ctx):
    """The name of one of the scene's [[fields]]."""
    if not ctx.fields:
        ctx.fail(path, v, "unknown field: the scene has no [[fields]]")
    return string(lambda c: c.fields)(v, path, ctx)


SCENE = {
    "name": Key(string()),
    "description": Key(string(), ""),
}

GRID = {
    "shape": Key(vector(integer(low=2, high=MAX_CELLS_PER_AXIS), length=None), _REQUIRED),
    "size": Key(vector(POSITIVE)),
    "spacing": Key(scalar_or_vector(POSITIVE)),
    "origin": Key(vector(ANY_NUMBER)),
}

TIME = {
    "frames": Key(integer(low=1, high=MAX_FRAMES), _REQUIRED),
    "frame_dt": Key(POSITIVE, _REQUIRED),
    "dt": Key(POSITIVE),
    "cfl": setting_key(Config, "cfl"),
    "max_cfl": Key(POSITIVE, 4.0),
    "max_substeps": Key(integer(low=1, high=MAX_SUBSTEPS), 1000),
}

PRESSURE = settings_keys(PressureConfig, "rtol", "max_iterations", "preconditioner", "smoothing")

FLUID = {
    "advection": setting_key(Config, "advection"),
    "interpolation": Key(string(tuple(INTERPOLATION)), "linear"),
    "viscosity": constant_key(FLUID_CONSTANTS["viscosity"]),
    "viscosity_scheme": Key(string(tuple(SCHEMES_BY_NAME)), "backward_euler"),
    "diffusion_scheme": Key(string(tuple(SCHEMES_BY_NAME)), "backward_euler"),
    "diffusion_rtol": setting_key(Config, "diffusion_rtol"),
    "density": constant_key(FLUID_CONSTANTS["density"]),
    "gravity": Key(vector(ANY_NUMBER)),
    "pressure_predictor": setting_key(Config, "pressure_predictor"),
    "initial_velocity": Key(vector(ANY_NUMBER)),
    "pressure": Key(table(PRESSURE), {}),
}

SIDE = {
    **settings_keys(bc.Side, "kind"),
    "velocity": Key(vector(ANY_NUMBER)),
    **settings_keys(bc.Side, "slip", "speed", "profile"),
    "values": Key(mapping(ANY_NUMBER), {}),
}
# Keys of a side that only one kind uses; giving them to another kind is a mistake worth reporting.
SIDE_ONLY = {"velocity": "wall", "slip": "wall", "speed": "inflow", "profile": "inflow", "values": "inflow"}
SIDE_NAMES = tuple(f"{ax}_{where}" for ax in "xyz" for where in ("lower", "upper"))

BUOYANCY = {
    "density_field": Key(_known_field),
    "temperature_field": Key(_known_field),
    "alpha": Key(ANY_NUMBER),
    "beta": Key(ANY_NUMBER),
    "ambient_temperature": Key(ANY_NUMBER),
}

_GEOMETRY = {
    "shape": Key(string(SHAPES), _REQUIRED),
    "centre": Key(vector(ANY_NUMBER), _REQUIRED),
    "radius": Key(POSITIVE),
    "half_size": Key(vector(POSITIVE)),
    "half_height": Key(POSITIVE),
}
INITIAL_REGION = {**_GEOMETRY, "value": Key(ANY_NUMBER, _REQUIRED)}
SOURCE_REGION = {**_GEOMETRY, "rate": Key(ANY_NUMBER, _REQUIRED)}


def _initial(v, path, ctx):
    if isinstance(v, list) and all(isinstance(x, dict) for x in v):
        return tables(INITIAL_REGION)(v, path, ctx)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return ANY_NUMBER(v, path, ctx)
    ctx.fail(path, v, f"must be a number or an array of regions ([[fields.initial]]), got {_typename(v)}")


FIELD = {
    "name": Key(_field_name, _REQUIRED),
    "kappa": constant_key(FIELD_CONSTANTS["kappa"]),
    "diffuse": Key(boolean()),  # default: whether kappa > 0
    **settings_keys(ScalarField, "advect", "conservative"),
    "initial": Key(_initial, 0.0),
    "sources": Key(tables(SOURCE_REGION), []),
}

OBSTACLE = {
    **_GEOMETRY,
    "velocity": Key(vector(ANY_NUMBER)),
    "angular_velocity": Key(lambda v, p, c: (ANY_NUMBER if c.ndim == 2 else vector(ANY_NUMBER))(v, p, c)),
}

MESH_FORMATS = ("obj", "ply", "stl", "glb")
MASS_METHODS = ("smooth", "count")


@dataclasses.dataclass(frozen=True)
class Output:
    """What ``jaxerode.simulate.run`` writes.

    Attributes:
        preview: the field drawn in the PNG previews (a scalar name, ``pressure``, ``speed`` or,
            in 2D, ``vorticity``), or None for none.
        every: frames between outputs (frame files and previews; the last frame is always written).
        fields: what goes in the frame files: scalar names, ``pressure``, ``velocity``.
        preview_range: fixed (low, high) of the colour map, or None for each frame's own range.
        colormap: ``inferno``, ``viridis``, ``gray`` or ``coolwarm``.
        preview_scale: pixels per cell of the preview.
        projection: 3D previews: ``max`` (maximum along z) or ``mid`` (the middle z slice).
        mesh_format: 3D bodies: the format of the per-frame meshes (``obj``, ``ply``, ``stl``, ``glb``).
        mass_properties: how the per-frame body volumes and masses are summed (``smooth`` or
            ``count``, see :func:`jaxerode.bodies.mass_properties`).
        vtk: write VTK image data per frame (``vtk/``) and the ``series.pvd`` series (ParaView).
        video: write ``preview.gif`` of the previews at the end of the run.
        video_fps: the GIF's frames per second.
    """

    preview: str | None = None
    every: int = setting(1, low=1, high=MAX_FRAMES)
    fields: tuple[str, ...] = ()
    preview_range: tuple[float, float] | None = None
    colormap: str = setting("inferno", choices=COLORMAPS)
    preview_scale: int = setting(1, low=1)  # bounded by the size of the picture it makes (_output)
    projection: str = setting("max", choices=("max", "mid"))
    mesh_format: str = setting("obj", choices=MESH_FORMATS)
    mass_properties: str = setting("smooth", choices=MASS_METHODS)
    vtk: bool = setting(False)
    video: bool = setting(True)
    video_fps: float = setting(10.0, low=0.1, high=100.0)

    def __post_init__(self):
        check_settings(self)


OUTPUT = {
    "preview": Key(string()),
    "every": setting_key(Output, "every"),
    "fields": Key(vector(string(), length=None)),
    "preview_range": Key(vector(ANY_NUMBER, length=2)),
    "colormap": setting_key(Output, "colormap", None),  # default: by the field drawn (_output)
    "preview_scale": setting_key(Output, "preview_scale", None),  # default: by the grid's size
    **settings_keys(Output, "projection", "vtk", "video", "video_fps"),
}

# Solid bodies ([solids], [[bodies]]): each body is a level set on a grid of its own (paper 4.1).

SOLIDS = {
    "capacity": setting_key(solid.BodySettings, "capacity", None),  # default: the bodies given
    **settings_keys(solid.BodySettings, "scheme", "cfl", "max_substeps", "reinit_every", "reinit_iterations"),
    **settings_keys(Output, "mass_properties", "mesh_format"),  # what the outputs report
    **settings_keys(solid.BodySettings, "rigid_motion"),
}


def _rotation(v, path, ctx):
    """An angle (2D) or a rotation vector, axis times angle (3D), in radians."""
    if ctx.ndim == 2:
        if isinstance(v, list):
            ctx.fail(path, v, "must be a number in 2D (an angle in radians, counter-clockwise)")
        return ANY_NUMBER(v, path, ctx)
    if not isinstance(v, list):
        ctx.fail(
            path, v, "must be an array of 3 numbers in 3D (a rotation vector: axis times angle in radians)"
        )
    return vector(ANY_NUMBER, 3)(v, path, ctx)


SHAPE_TYPES = (
    "sphere",
    "box",
    "cylinder",
    "capsule",
    "torus",
    "plane",
    "mesh",
    "union",
    "intersection",
    "difference",
    "smooth_union",
)
SHAPES_3D = ("cylinder", "torus", "mesh")
CSG = ("union", "intersection", "difference", "smooth_union")
# The keys each shape type takes (required, optional) besides type, centre, rotation and scale.
SHAPE_USES = {
    "sphere": (("radius",), ()),
    "box": (("half_size",), ()),
    "cylinder": (("radius", "half_height"), ()),
    "capsule": (("a", "b", "radius"), ()),
    "torus": (("major_radius", "minor_radius"), ()),
    "plane": (("normal",), ()),
    "mesh": (("file",), ("robust",)),
    "union": (("shapes",), ()),
    "intersection": (("shapes",), ()),
    "difference": (("shapes",), ()),
    "smooth_union": (("shapes", "radius"), ()),
}
_SHAPE_COMMON = ("type", "centre", "rotation", "scale")


# CSG shapes nest at most this deep: a real tree is a few levels, and building phi recurses once
# per level (a file nested thousands deep would exhaust Python's recursion limit).
MAX_SHAPE_DEPTH = 32


def _shape_list(v, path, ctx):
    if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
        ctx.fail(path, v, f"must be an array of shape tables, got {_typename(v)}")
    depth = path.count(".shapes")
    if depth > MAX_SHAPE_DEPTH:
        where = path if len(path) <= 80 else f"{path[:40]}...{path[-37:]}"
        ctx.fail_key(where, f"CSG shapes nested too deeply ({depth} levels, at most {MAX_SHAPE_DEPTH})")
    return tuple(_shape(x, f"{path}[{i}]", ctx) for i, x in enumerate(v))


SHAPE = {
    "type": Key(string(SHAPE_TYPES), _REQUIRED),
    "centre": Key(vector(ANY_NUMBER)),
    "rotation": Key(_rotation),
    "scale": Key(POSITIVE, 1.0),
    "radius": Key(POSITIVE),
    "half_size": Key(vector(POSITIVE)),
    "half_height": Key(POSITIVE),
    "a": Key(vector(ANY_NUMBER)),
    "b": Key(vector(ANY_NUMBER)),
    "major_radius": Key(POSITIVE),
    "minor_radius": Key(POSITIVE),
    "normal": Key(vector(ANY_NUMBER)),
    "file": Key(string()),
    "robust": Key(boolean(), False),
    "shapes": Key(_shape_list),
}


@dataclasses.dataclass(frozen=True)
class ShapeNode:
    """A parsed ``shape`` table: a primitive, a mesh or a CSG operation on ``children``, placed in
    its parent's coordinates by ``x_parent = centre + scale * R(rotation) x``."""

    type: str
    path: str
    centre: tuple[float, ...]
    rotation: Any
    scale: float
    params: dict
    children: tuple[ShapeNode, ...] = ()

    def needs_reinit(self) -> bool:
        """Whether the phi it gives is not a true distance (CSG, or a mesh signed by winding)."""
        if self.type in CSG:
            return True
        if self.type == "mesh":
            return bool(self.params["robust"])
        return any(c.needs_reinit() for c in self.children)


def _shape(raw, path, ctx) -> ShapeNode:
    if not isinstance(raw, dict):
        ctx.fail(
            path, raw, f'must be a table such as {{ type = "sphere", radius = 0.1 }}, got {_typename(raw)}'
        )
    if "type" not in raw:
        _missing(raw, SHAPE, path, "type", ctx, f"required; one of {', '.join(SHAPE_TYPES)}")
    kind = SHAPE["type"].parse(raw["type"], f"{path}.type", ctx)
    if kind in SHAPES_3D and ctx.ndim != 3:
        hint = ' (use "sphere" or "box" in 2D)' if kind != "mesh" else ""
        ctx.fail(f"{path}.type", kind, f"needs a 3D scene; the grid is 2D{hint}")
    need, optional = SHAPE_USES[kind]
    allowed = _SHAPE_COMMON + need + optional
    for k, v in raw.items():
        if k not in SHAPE:
            ctx.fail(_join(path, k), v, f"unknown key{_suggest(k, allowed)} (known: {', '.join(allowed)})")
        if k not in allowed:
            ctx.fail(
                _join(path, k),
                v,
                f'does not apply to type = "{kind}" (it takes {", ".join(need + optional)})',
            )
    t = read_table(raw, SHAPE, path, ctx)
    for k in need:
        if t[k] is None:
            ctx.fail_key(_join(path, k), f'missing (type = "{kind}" needs {" and ".join(need)})')
    zero = (0.0,) * ctx.ndim
    if kind == "plane" and not any(t["normal"]):
        ctx.fail(f"{path}.normal", list(t["normal"]), "must not be zero")
    children = t["shapes"] or ()
    least = 2 if kind in ("difference", "smooth_union") else 1
    if kind in CSG and len(children) < least:
        ctx.fail(f"{path}.shapes", raw["shapes"], f'type = "{kind}" needs at least {least} shapes')
    params = {k: t[k] for k in need + optional if k != "shapes"}
    if kind == "mesh":
        params["path"] = _resolve_file(t["file"], f"{path}.file", ctx)
    rotation = t["rotation"] if t["rotation"] is not None else (0.0 if ctx.ndim == 2 else (0.0, 0.0, 0.0))
    return ShapeNode(kind, path, t["centre"] or zero, rotation, t["scale"], params, tuple(children))


def _resolve_file(name, path, ctx) -> str:
    """A file named by the scene, relative to the scene file's folder; it must exist."""
    full = os.path.normpath(os.path.join(ctx.base_dir, os.path.expanduser(name)))
    if not os.path.isfile(full):
        ctx.fail(path, name, f"no such file ({full})")
    ctx.files.append(full)
    return full


AXES = ("x", "y", "z")

STRATA = {
    "axis": Key(string(AXES), "y"),
    "boundaries": Key(vector(ANY_NUMBER, length=None), _REQUIRED),
    "densities": Key(vector(NONNEGATIVE, length=None), _REQUIRED),
}
DENSITY = {
    "strata": Key(table(STRATA)),
    "file": Key(string()),
    "expression": Key(string()),
}


def _density(v, path, ctx):
    """A number, or one of ``{strata = {...}}``, ``{file = "..."}``, ``{expression = "..."}``."""
    if isinstance(v, dict):
        t = read_table(v, DENSITY, path, ctx)
        given = [k for k in DENSITY if t[k] is not None]
        if len(given) != 1:
            what = "none" if not given else " and ".join(given)
            ctx.fail(path, v, f"give exactly one of strata, file and expression (got {what})")
        kind = given[0]
        if kind == "strata":
            st = t["strata"]
            a = AXES.index(st["axis"])
            if a >= ctx.ndim:
                ctx.fail(f"{path}.strata.axis", st["axis"], "is not an axis of the 2D scene")
            b, d = st["boundaries"], st["densities"]
            if any(hi <= lo for lo, hi in itertools.pairwise(b)):
                ctx.fail(f"{path}.strata.boundaries", list(b), "must increase")
            if len(d) != len(b) + 1:
                ctx.fail(
                    f"{path}.strata.densities",
                    list(d),
                    f"needs one more entry than strata.boundaries ({len(b) + 1} for {len(b)} boundaries), "
                    f"got {len(d)}",
                )
            return ("strata", (a, b, d))
        if kind == "file":
            return ("file", (t["file"], _resolve_file(t["file"], f"{path}.file", ctx)))
        return ("expression", t["expression"])
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        ctx.fail(
            path,
            v,
            "must be a number or a table { strata = {...} }, { file = '...' } or "
            f"{{ expression = '...' }}, got {_typename(v)}",
        )
    return ("constant", POSITIVE(v, path, ctx))


def _body_name(v, path, ctx):
    v = string()(v, path, ctx)
    if not _NAME.match(v):
        ctx.fail(path, v, "must be an identifier (letters, digits, _; not starting with a digit)")
    return v


# Erosion (paper 5.1): [erosion] holds the settings, each eroding body an ``erosion`` table.

EROSION = settings_keys(erosion_law.ErosionConfig, "shear", "distance", "distance_m", "band", "smooth")
TAU_C = {
    "expression": Key(string()),
    "file": Key(string()),
    "image": Key(string()),
    "axes": Key(vector(string(AXES), length=2)),
    "low": Key(NONNEGATIVE),
    "high": Key(NONNEGATIVE),
}
_TAU_C_IMAGE_ONLY = ("axes", "low", "high")
# tau_c inside a protect region: far above any stress, finite so that float32 and gradients stay finite.
PROTECTED_TAU_C = 1e30
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MAX_IMAGE_PIXELS = 2**26  # a tau_c image map: 64 Mpixel, e.g. 8192 x 8192


def _tau_c(v, path, ctx):
    """A critical shear stress: a number, or one of ``{expression = "..."}``, ``{file = "..."}``,
    ``{image = "...", axes = [..], low = .., high = ..}``."""
    if not isinstance(v, dict):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            ctx.fail(
                path,
                v,
                "must be a number or a table { expression = '...' }, { file = '...' } or "
                f"{{ image = '...', low = ..., high = ... }}, got {_typename(v)}",
            )
        return ("constant", NONNEGATIVE(v, path, ctx))
    t = read_table(v, TAU_C, path, ctx)
    given = [k for k in ("expression", "file", "image") if t[k] is not None]
    if len(given) != 1:
        what = "none" if not given else " and ".join(given)
        ctx.fail(path, v, f"give exactly one of expression, file and image (got {what})")
    kind = given[0]
    if kind != "image":
        for k in _TAU_C_IMAGE_ONLY:
            if k in v:
                ctx.fail(f"{path}.{k}", v[k], f"only applies to an image map ({path} = {{ image = ... }})")
    if kind == "expression":
        return ("expression", t["expression"])
    name = t[kind]
    where = f"{path}.{kind}"
    ext = os.path.splitext(name)[1].lower()
    if kind == "file":
        if ext not in (".npy", ".npz"):
            hint = f" (for a picture use {path} = {{ image = ... }})" if ext == ".png" else ""
            ctx.fail(where, name, f"must be a .npy or .npz file, got extension {ext!r}{hint}")
        return ("file", (name, _resolve_file(name, where, ctx)))
    if ext != ".png":
        ctx.fail(where, name, f"must be a PNG file (.png), got extension {ext!r}")
    full = _resolve_file(name, where, ctx)
    with open(full, "rb") as f:
        head = f.read(24)
    if head[:8] != _PNG_SIGNATURE:
        ctx.fail(where, name, "is not a PNG file (its first bytes are not the PNG signature)")
    if len(head) < 24 or head[12:16] != b"IHDR":
        ctx.fail(where, name, "is not a valid PNG file (no IHDR header after the signature)")
    cols, rows = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    # The header's size is checked before decoding: a small file can declare billions of pixels.
    if not 0 < rows * cols <= MAX_IMAGE_PIXELS:
        ctx.fail(
            where,
            name,
            f"declares {cols} x {rows} pixels; a tau_c map has 1 to {MAX_IMAGE_PIXELS} pixels "
            f"({MAX_IMAGE_PIXELS // 2**20} Mpixel)",
        )
    axes = t["axes"] or (("x", "y") if ctx.ndim == 2 else ("x", "z"))
    idx = tuple(AXES.index(a) for a in axes)
    for i, a in enumerate(idx):
        if a >= ctx.ndim:
            ctx.fail(f"{path}.axes[{i}]", axes[i], f"is not an axis of the {ctx.ndim}D scene")
    if idx[0] == idx[1]:
        ctx.fail(f"{path}.axes", list(axes), "must name two different axes")
    for k in ("low", "high"):
        if t[k] is None:
            ctx.fail_key(f"{path}.{k}", "missing (an image map needs low and high: tau_c at black and white)")
    return ("image", (name, full, idx, t["low"], t["high"]))


BODY_EROSION = {
    **constants_keys(erosion_law.CONSTANTS, "k", "K", "m", "a"),
    "tau_c": Key(_tau_c, ("constant", erosion_law.CONSTANTS["tau_c"].default)),
    "protect": Key(lambda v, p, c: _shape_list(v, p, c), ()),
}

# Sedimentation (paper 5.2).

SEDIMENT = {
    **settings_keys(sediment_law.SedimentConfig, "field", "hindered"),
    **constants_keys(sediment_law.CONSTANTS),
    **settings_keys(sediment_law.SedimentConfig, "exchange", "distance", "distance_m"),
    "ground": Key(vector(string(), length=None), ()),  # body names (SedimentConfig.ground: slots)
}


# Strong acid (paper 5.3) and its bubbles (paper 7).


def _reaction_temperature(v, path, ctx):
    """The temperature field's name, or false for the fixed ``acid.temperature``."""
    if v is False:
        return None
    if isinstance(v, str):
        return v
    ctx.fail(path, v, f"must be a field name or false (a fixed acid.temperature), got {_typename(v)}")


def _products(v, path, ctx):
    """``{ field = moles per mole of metal, ... }``, at least one entry."""
    t = mapping(POSITIVE)(v, path, ctx)
    if not t:
        ctx.fail(path, v, "must name at least one product field (e.g. { gas = 1 })")
    return t


REACTION = {
    **settings_keys(acid_law.Reaction, "acid", "acid_per_metal"),
    "products": Key(_products, dict(settings.default_of(acid_law.Reaction, "products"))),
    # default: a fixed acid.temperature (the API's Reaction reads a "temperature" field)
    "temperature": Key(_reaction_temperature),
}
ACID = {
    "reaction": Key(table(REACTION)),
    **settings_keys(acid_law.AcidConfig, "distance", "distance_m", "band", "etch_width"),
    **constants_keys(acid_law.CONSTANTS, "heat", "heat_capacity"),
    # given or not: a fixed temperature only applies without a temperature field
    "temperature": constant_key(acid_law.CONSTANTS["temperature"], None),
}
BODY_ACID = constants_keys(acid_law.BODY_CONSTANTS)
BUBBLES = {
    **settings_keys(bubble_law.BubbleConfig, "gas", "capacity", "gas_per_bubble", "births_per_step", "seed"),
    **constants_keys(bubble_law.CONSTANTS),
}
DEFAULT_TEMPERATURE = acid_law.CONSTANTS["temperature"].default


def optional_table(spec: dict[str, Key]) -> Parser:
    """A table checked against ``spec``, or None when the section is absent."""

    def parse(v, path, ctx):
        return None if v is None else read_table(v, spec, path, ctx)

    return parse


BODY = {
    "name": Key(_body_name),
    "cells": Key(vector(integer(low=4, high=MAX_CELLS_PER_AXIS)), _REQUIRED),
    "spacing": Key(scalar_or_vector(POSITIVE)),
    "size": Key(vector(POSITIVE)),
    "origin": Key(vector(ANY_NUMBER)),
    "position": Key(vector(ANY_NUMBER), _REQUIRED),
    "rotation": Key(_rotation),
    "scale": Key(POSITIVE, 1.0),
    "velocity": Key(vector(ANY_NUMBER)),
    "angular_velocity": Key(_rotation),
    "speed": Key(ANY_NUMBER, 0.0),
    "shape": Key(_shape, _REQUIRED),
    "density": Key(_density, ("constant", 1.0)),
    "erosion": Key(optional_table(BODY_EROSION)),
    "acid": Key(optional_table(BODY_ACID)),
    "ground": Key(boolean(), False),
    "kind": Key(string(rigid_mod.KINDS), "kinematic"),
}

# Rigid dynamics (``[rigid]``) and splitting into pieces (``[split]``).
RIGID = {
    **settings_keys(
        rigid_mod.RigidConfig,
        "substeps",
        "contact_points",
        "pairs",
        "walls",
        "buoyancy",
        "fluid_forces",
    ),
    **constants_keys(rigid_mod.CONSTANTS),
}
SPLIT = settings_keys(rigid_mod.SplitConfig, "every", "min_cells", "into")


def law_table(law) -> dict[str, Key]:
    """The ``[bodies.<name>]`` table of a registered surface law (:func:`jaxerode.laws.register`),
    from its ``constants``: numbers within their ranges, required where a constant has no default."""
    return constants_keys(law.constants)


def body_spec() -> dict[str, Key]:
    """A ``[[bodies]]`` entry's keys: ``BODY`` and a table per registered surface law."""
    return {**BODY, **{name: Key(optional_table(law_table(law))) for name, law in laws.REGISTRY.items()}}


# The sections in the order they are read: the grid fixes the dimension every vector is checked
# against, and the fields come before the sections that refer to them by name.
TOP = {
    "scene": Key(table(SCENE), {}),
    "grid": Key(table(GRID), _REQUIRED),
    "fields": Key(tables(FIELD), []),
    "time": Key(table(TIME), _REQUIRED),
    "fluid": Key(table(FLUID), {}),
    "boundaries": Key(lambda v, p, c: _boundaries(v, c), {}),  # its keys depend on the dimension
    "buoyancy": Key(table(BUOYANCY), {}),
    "obstacles": Key(tables(OBSTACLE), []),
    "solids": Key(table(SOLIDS), {}),
    "bodies": Key(lambda v, p, c: tables(body_spec())(v, p, c), []),  # with the registered laws
    "erosion": Key(optional_table(EROSION)),
    "sediment": Key(optional_table(SEDIMENT)),
    "acid": Key(optional_table(ACID)),
    "bubbles": Key(optional_table(BUBBLES)),
    "rigid": Key(optional_table(RIGID)),
    "split": Key(optional_table(SPLIT)),
    "output": Key(table(OUTPUT), {}),
}

SECTIONS = {
    "scene": SCENE,
    "grid": GRID,
    "time": TIME,
    "fluid": FLUID,
    "fluid.pressure": PRESSURE,
    "boundaries.<side>": SIDE,
    "buoyancy": BUOYANCY,
    "fields": FIELD,
    "fields.initial": INITIAL_REGION,
    "fields.sources": SOURCE_REGION,
    "obstacles": OBSTACLE,
    "solids": SOLIDS,
    "bodies": BODY,
    "bodies.shape": SHAPE,
    "bodies.density": DENSITY,
    "bodies.density.strata": STRATA,
    "bodies.erosion": BODY_EROSION,
    "bodies.erosion.tau_c": TAU_C,
    "erosion": EROSION,
    "sediment": SEDIMENT,
    "acid": ACID,
    "acid.reaction": REACTION,
    "bodies.acid": BODY_ACID,
    "bubbles": BUBBLES,
    "rigid": RIGID,
    "split": SPLIT,
    "output": OUTPUT,
}


def schema_keys() -> dict[str, tuple[str, ...]]:
    """Every section of the scene format and its keys (the docs and tests check against this)."""
    return {name: tuple(spec) for name, spec in SECTIONS.items()} | {"boundaries": SIDE_NAMES}


# ---------------------------------------------------------------------------------------------
# The parsed scene.


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A parsed, validated scene: everything ``jaxerode.simulate.run`` needs.

    Attributes:
        name, description: from ``[scene]`` (the name defaults to the file's stem).
        source: where the scene came from (a path, or ``<string>``).
        config, state, params: the simulation (``state`` is the initial state, time 0).
        frames: output frames to simulate. frame_dt: simulated time per frame (s).
        dt: a fixed time step (s) that divides ``frame_dt``, or None to choose it per frame.
        max_cfl: the step CFL number above which a run stops as unstable.
        max_substeps: the most steps one frame may take before a run stops as unstable.
        output: the output settings.
        fingerprint: hash of the parts of the scene a checkpoint depends on (not time.frames,
            [output], [scene]) and of the files it reads; ``resume`` refuses a checkpoint of a
            different scene.
        bodies: the ``[[bodies]]`` in order (names, stack slots, cells, speeds); their level sets
            are in ``state.bodies``. Pieces split off a body join them (``BodyInfo.parent``).
        split: the outer loop's splitting of bodies into pieces (``[split]``), or None.
    """

    name: str
    description: str
    source: str
    config: Config
    state: State
    params: Params
    frames: int
    frame_dt: float
    dt: float | None
    max_cfl: float
    max_substeps: int
    output: Output
    fingerprint: str
    bodies: tuple[BodyInfo, ...] = ()
    split: rigid_mod.SplitConfig | None = None

    @property
    def cfl(self) -> float:
        return self.config.cfl

    def summary_line(self) -> str:
        """One line describing the scene (for ``jaxerode check``)."""
        g = self.config.grid
        shape = "x".join(str(n) for n in g.shape)
        h = ", ".join(f"{s:g}" for s in dict.fromkeys(g.spacing))
        fields = ", ".join(self.config.scalar_names) or "none"
        step = f"dt {self.dt:g} s" if self.dt else f"adaptive dt (cfl {self.cfl:g})"
        n_ob = len(self.config.obstacles)
        n_b = len(self.bodies)
        solids = f"{n_ob} obstacle{'s' if n_ob != 1 else ''}"
        if n_b:
            solids += f", {n_b} bod{'ies' if n_b != 1 else 'y'} ({', '.join(b.name for b in self.bodies)})"
        eroding = [b.name for b in self.bodies if b.erodes]
        if eroding:
            solids += f", erosion ({', '.join(eroding)})"
        sed = self.config.sediment
        if sed is not None:
            ground = [b.name for b in self.bodies if b.slot in sed.ground]
            solids += f", sediment in {sed.field!r}" + (f" (ground: {', '.join(ground)})" if ground else "")
        reacting = [b.name for b in self.bodies if b.reacts]
        if reacting:
            solids += f", acid ({', '.join(reacting)})"
        if self.config.bubbles is not None:
            solids += ", bubbles"
        return (
            f"{self.name}: {g.ndim}D {shape} cells (spacing {h}), fields: {fields}, "
            f"{solids}, {self.frames} frames x {self.frame_dt:g} s = "
            f"{self.frames * self.frame_dt:g} s, {step}"
        )


# ---------------------------------------------------------------------------------------------
# Loading.


def builtin_scenes() -> list[str]:
    """Names of the scenes shipped with jaxerode (``jaxerode/scenes/*.toml``)."""
    root = importlib.resources.files("jaxerode") / "scenes"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def load_scene(path_or_name: str | os.PathLike) -> Scene:
    """Read a scene from a ``.toml`` file, or a built-in scene by name (see :func:`builtin_scenes`).

    Raises :class:`SceneError` (one line, naming file, key and value) for a missing or unreadable
    file, invalid TOML (nesting past Python's recursion limit and integers of more than 4300 digits
    included) or an invalid scene.
    """
    text_path = os.fspath(path_or_name)
    if os.path.isfile(text_path):
        source = text_path
        try:
            with open(text_path, "rb") as f:
                data = f.read()
        except OSError as e:  # permissions, a file that vanished
            raise SceneError(_one_line(f"{source}: cannot read ({e.strerror or e})")) from None
        except MemoryError:
            raise SceneError(_one_line(f"{source}: out of memory reading the file")) from None
    elif not text_path.endswith(".toml") and os.sep not in text_path and text_path in builtin_scenes():
        source = f"{text_path}.toml"
        data = (importlib.resources.files("jaxerode") / "scenes" / source).read_bytes()
    else:
        names = ", ".join(builtin_scenes())
        raise SceneError(_one_line(f"{text_path}: no such scene file or built-in scene (built-ins: {names})"))
    raw = _read_toml(data, source)
    base = os.path.dirname(os.path.abspath(text_path)) if source == text_path else _builtin_dir()
    return parse_scene(raw, source=source, base_dir=base)


def _read_toml(data: bytes, source: str) -> dict:
    """The TOML ``data`` of ``source`` as a dict; every failure a one-line SceneError."""
    try:
        return tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise SceneError(f"{source}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise SceneError(_one_line(f"{source}: invalid TOML: {e}")) from None
    except RecursionError:  # tomllib recurses once per level of arrays and inline tables
        raise SceneError(
            f"{source}: invalid TOML: arrays or inline tables nested too deeply (past Python's recursion limit)"
        ) from None
    except ValueError as e:  # int() of more than sys.get_int_max_str_digits() digits
        raise SceneError(
            _one_line(f"{source}: invalid TOML: {' '.join(str(e).split(';')[0].split())}")
        ) from None
    except MemoryError:
        raise SceneError(f"{source}: out of memory parsing the TOML") from None


def _builtin_dir() -> str:
    return os.fspath(importlib.resources.files("jaxerode") / "scenes")


def builtin_description(name: str) -> str:
    """The ``scene.description`` of a built-in scene, read without building the scene."""
    data = (importlib.resources.files("jaxerode") / "scenes" / f"{name}.toml").read_bytes()
    raw = tomllib.loads(data.decode("utf-8"))
    scene = raw.get("scene", {})
    return scene.get("description", "") if isinstance(scene, dict) else ""


@dataclasses.dataclass
class Checked:
    """A scene dict that passed :func:`check_scene`: the parsed sections (every key of the schema,
    defaults filled in) and what they fix, before any array is built.

    Attributes:
        ctx: the reading context (file name, dimension, field names, files read).
        top: the parsed sections by name (``top["time"]["frames"]``, ...).
        grid: the fluid grid.
        scalars: the fields' :class:`~jaxerode.ScalarField` entries.
        buoyancy: the ``[buoyancy]`` settings, defaults resolved.
        obstacles: the obstacles at rest.
        output: the output settings.
        memory: the estimated peak bytes (see :func:`estimate_memory`).
    """

    ctx: _Ctx
    top: dict
    grid: Grid
    scalars: tuple
    buoyancy: dict
    obstacles: tuple
    output: Output
    memory: int


def check_scene(raw: dict, source: str = "<string>", base_dir: str | os.PathLike | None = None) -> Checked:
    """Validate a scene dict (parsed TOML) without building any array: the schema (keys, types,
    ranges, names), the time resolution in float32 (:func:`check_time`), the preview's size and the
    memory the scene needs (:func:`estimate_memory` against :func:`memory_limit`). Cheap whatever
    the sizes the scene asks for. Raises :class:`SceneError`; :func:`parse_scene` goes on to build.
    """
    ctx = _context(source, base_dir)
    return _guarded(ctx, lambda: _check(raw, ctx))


def parse_scene(raw: dict, source: str = "<string>", base_dir: str | os.PathLike | None = None) -> Scene:
    """Validate a scene given as a dict (parsed TOML) and build its Config, State and Params.

    ``source`` names the scene in error messages. Files the scene names (meshes, densities) are
    looked up relative to ``base_dir``: by default the folder of ``source`` when it is a file, else
    the working directory. Everything :func:`check_scene` checks is checked before any array is
    built. Raises :class:`SceneError`.
    """
    ctx = _context(source, base_dir)
    return _guarded(ctx, lambda: _build(raw, _check(raw, ctx)))


def _context(source, base_dir) -> _Ctx:
    if base_dir is None:
        base_dir = os.path.dirname(os.path.abspath(source)) if os.path.isfile(source) else os.getcwd()
    return _Ctx(source, base_dir=os.fspath(base_dir))


def _guarded(ctx: _Ctx, work):
    """``work()``, with the failures no parser reports turned into a one-line SceneError naming
    the key being read: nesting past the recursion limit, and running out of memory."""
    try:
        return work()
    except RecursionError:
        where = f"{ctx.where}: " if ctx.where else ""
        raise SceneError(
            _one_line(f"{ctx.source}: {where}nested too deeply (past Python's recursion limit)")
        ) from None
    except MemoryError:
        where = f"{ctx.where}: " if ctx.where else ""
        raise SceneError(_one_line(f"{ctx.source}: {where}out of memory while loading the scene")) from None


def _check(raw, ctx: _Ctx) -> Checked:
    source = ctx.source
    if not isinstance(raw, dict):
        raise SceneError(f"{source}: a scene must be a table of sections, got {_typename(raw)}")
    for k, v in raw.items():
        if k not in TOP:
            ctx.fail(_key_text(k), v, f"unknown section{_suggest(str(k), TOP)} (known: {', '.join(TOP)})")
    # The grid's shape first: it fixes the dimension every vector is checked against.
    raw_grid = raw.get("grid")
    if raw_grid is None:
        ctx.fail_key("grid", "missing (required)")
    if not isinstance(raw_grid, dict):
        ctx.fail("grid", raw_grid, f"must be a table, got {_typename(raw_grid)}")
    if "shape" not in raw_grid:
        _missing(raw_grid, GRID, "grid", "shape", ctx)
    shape = GRID["shape"].parse(raw_grid["shape"], "grid.shape", ctx)
    if len(shape) not in (2, 3):
        ctx.fail("grid.shape", list(shape), f"must have 2 or 3 entries (a 2D or 3D grid), got {len(shape)}")
    ctx.ndim = len(shape)

    top = {}
    for k, key in TOP.items():
        if k not in raw and key.default is _REQUIRED:
            ctx.fail_key(k, "missing (required)")
        ctx.where = k
        top[k] = key.parse(raw.get(k, key.default), k, ctx)
        if k == "fields":
            names = [f["name"] for f in top[k]]
            for i, name in enumerate(names):
                if name in names[:i]:
                    first = names.index(name)
                    ctx.fail(f"fields[{i}].name", name, f"duplicate field name (also fields[{first}])")
            ctx.fields = tuple(names)
    ctx.where = ""
    fields, time = top["fields"], top["time"]

    sides = top["boundaries"]
    periodic = tuple(sides[a][0].kind == "periodic" for a in range(ctx.ndim))
    grid = _grid(top["grid"], shape, periodic, ctx)
    buoy = _buoyancy(top["buoyancy"], ctx)
    scalars = []
    for i, f in enumerate(fields):
        diffuse = f["diffuse"] if f["diffuse"] is not None else f["kappa"] > 0
        if not diffuse and f["kappa"] > 0:
            ctx.fail(f"fields[{i}].kappa", f["kappa"], "is positive but diffuse = false")
        scalars.append(
            ScalarField(f["name"], diffuse=diffuse, advect=f["advect"], conservative=f["conservative"])
        )
    obstacles = tuple(_obstacle(ob, f"obstacles[{i}]", ctx) for i, ob in enumerate(top["obstacles"]))
    output = _output(
        top["output"], grid, list(ctx.fields), ctx, bodies=bool(top["bodies"]), solids=top["solids"]
    )
    if time["max_cfl"] < time["cfl"]:
        ctx.fail("time.max_cfl", time["max_cfl"], f"must be >= time.cfl = {time['cfl']:g}")
    check_time(source, time["frames"], time["frame_dt"], time["dt"], time["max_substeps"])
    memory = _check_memory(top, grid, ctx)
    return Checked(ctx, top, grid, tuple(scalars), buoy, obstacles, output, memory)


def _build(raw, checked: Checked) -> Scene:
    ctx, top, grid = checked.ctx, checked.top, checked.grid
    source = ctx.source
    fields, time, fluid, buoy = top["fields"], top["time"], top["fluid"], checked.buoyancy
    built = _build_bodies(top["solids"], top["bodies"], raw, grid, ctx)
    ctx.where = ""
    erosion = _erosion(top["erosion"], built, raw, ctx)
    sediment, sediment_params = _sediment(top["sediment"], built, raw, ctx)
    acid, acid_params, bubbles, bubble_params = _acid(
        top["acid"], top["bubbles"], top["bodies"], built, raw, ctx
    )
    pressure = PressureConfig(**fluid["pressure"])
    nu = fluid["viscosity"]
    rigid, rigid_params = _rigid(top["rigid"], top["bodies"], top["solids"], raw, ctx)
    try:
        config = Config(
            grid,
            boundaries=top["boundaries"],
            scalars=checked.scalars,
            obstacles=checked.obstacles,
            advection=fluid["advection"],
            interpolation=INTERPOLATION[fluid["interpolation"]],
            viscosity=nu > 0,
            viscosity_theta=SCHEMES_BY_NAME[fluid["viscosity_scheme"]],
            diffusion_theta=SCHEMES_BY_NAME[fluid["diffusion_scheme"]],
            pressure=pressure,
            diffusion_rtol=fluid["diffusion_rtol"],
            cfl=time["cfl"],
            pressure_predictor=fluid["pressure_predictor"],
            buoyancy_density=buoy["density_field"],
            buoyancy_temperature=buoy["temperature_field"],
            bodies=built.settings,
            erosion=erosion,
            sediment=sediment,
            acid=acid,
            bubbles=bubbles,
            laws=built.laws,
            rigid=rigid,
        )
    except ValueError as e:  # the checks above should catch everything first; never show a traceback
        raise SceneError(_one_line(f"{source}: {e}")) from None

    gravity = fluid["gravity"]
    if gravity is None:
        gravity = (0.0, -9.81) + (0.0,) * (ctx.ndim - 2)
    ctx.where = "grid.shape"  # what sizes the arrays built from here on
    params = make_params(
        config,
        gravity=gravity,
        buoyancy_density=buoy["alpha"],
        buoyancy_temperature=buoy["beta"],
        ambient_temperature=buoy["ambient_temperature"],
        viscosity=nu,
        density=fluid["density"],
        kappa={f["name"]: f["kappa"] for f in fields},
        sources={f["name"]: _sources(f, f"fields[{i}]", grid, ctx) for i, f in enumerate(fields)},
        **({} if built.speed is None else {"body_speed": built.speed}),
        **({} if erosion is None else {"erosion": built.erosion}),
        **({} if sediment is None else {"sediment": sediment_params}),
        **({} if acid is None else {"acid": acid_params}),
        **({"laws": built.law_params} if built.laws else {}),
        **({} if rigid is None else {"rigid": rigid_params}),
        **bubble_params,
    )
    u0 = None
    if fluid["initial_velocity"] is not None:
        u0 = tuple(np.full(grid.face_shape(a), v) for a, v in enumerate(fluid["initial_velocity"]))
    state = make_state(
        config,
        u=u0,
        scalars={f["name"]: _initial_field(f, f"fields[{i}]", grid, ctx) for i, f in enumerate(fields)},
        bodies=built.stack,
    )
    ctx.where = ""

    dt = time["dt"]
    if dt is not None:
        check_fixed_dt(source, dt, time["frame_dt"], config, state, params, built.info)

    name = top["scene"]["name"]
    if name is None:
        name = os.path.basename(source).removesuffix(".toml")
    return Scene(
        name=name,
        description=top["scene"]["description"],
        source=source,
        config=config,
        state=state,
        params=params,
        frames=time["frames"],
        frame_dt=time["frame_dt"],
        dt=dt,
        max_cfl=time["max_cfl"],
        max_substeps=time["max_substeps"],
        output=checked.output,
        fingerprint=_fingerprint(raw, ctx.files),
        bodies=built.info,
        split=_split(top["split"], [f["name"] for f in fields], ctx),
    )


# ---------------------------------------------------------------------------------------------
# Limits that need more than one key: the time resolution, the memory.


def check_time(source: str, frames: int, frame_dt: float, dt: float | None = None, max_substeps: int = 1000):
    """Raise :class:`SceneError` unless ``frames`` frames of ``frame_dt`` seconds, in steps of the
    fixed ``dt`` (s) or adaptive steps of at most ``frame_dt``, can be told apart in float32 (the
    precision ``jaxerode run`` uses; float64 runs resolve strictly more): the run's end time
    ``frames * frame_dt`` is finite, the step is at least float32's smallest normal number
    (1.18e-38 s), and at the last frame's start ``t = (frames - 1) * frame_dt`` the sum ``t + dt``
    is off by less than half a step (else ``t + dt == t`` and the run stands still); and the run's
    steps, ``frames * frame_dt / dt`` with a fixed ``dt``, else at most ``frames * max_substeps``,
    fit the int32 step counter."""
    ctx = _Ctx(source)
    end = frames * frame_dt
    if not end <= FLOAT32_MAX:
        ctx.fail(
            "time.frame_dt",
            frame_dt,
            f"time.frames x time.frame_dt = {end:.3g} s is out of float32's range (at most {FLOAT32_MAX:.3g})",
        )
    key, step = ("time.dt", dt) if dt is not None else ("time.frame_dt", frame_dt)
    if step < FLOAT32_TINY:
        ctx.fail(
            key,
            step,
            f"is below float32's smallest normal number ({FLOAT32_TINY:.3g}), the time precision of jaxerode run",
        )
    # The run's steps, counted in int32: exactly frames * frame_dt / dt with a fixed dt, at most
    # frames * max_substeps with adaptive ones (a frame that needs more stops the run).
    if dt is not None:
        steps = frames * (frame_dt / dt)
        if not steps <= INT32_MAX:
            ctx.fail(
                "time.dt",
                dt,
                f"makes time.frames x time.frame_dt / time.dt = {steps:.6g} steps, over the int32 step "
                f"counter's {INT32_MAX}",
            )
    elif frames * max_substeps > INT32_MAX:
        ctx.fail(
            "time.max_substeps",
            max_substeps,
            f"time.frames x time.max_substeps = {frames * max_substeps} steps could overflow the int32 step "
            f"counter (at most {INT32_MAX})",
        )
    t = np.float32((frames - 1) * frame_dt)
    with np.errstate(over="ignore"):
        moved = float(np.float32(t + np.float32(step))) - float(t)
    if abs(moved - step) > 0.5 * step:
        ulp = float(np.spacing(t))
        ctx.fail(
            key,
            step,
            f"is below float32 resolution at the last frame's start t = {float(t):.6g} s (t + step moves t by "
            f"{moved:.3g} s; float32 numbers there are {ulp:.3g} s apart, and jaxerode run keeps time in "
            "float32): raise it or lower time.frames",
        )


# Device memory per value of the scene's own arrays (State and Params), as a factor: XLA's memory
# analysis of one compiled step (jaxerode.timestep.advance, float32, CPU) measured 9.0 (plume),
# 9.4 (plume3d), 9.5 (dissolve), 9.0 (rock3d) and 11.3 (examples/tablet) times those arrays for
# arguments + outputs + temporaries; 12 leaves room for the host's copy of a frame.
WORKSPACE_FACTOR = 12


def estimate_memory(
    grid_shape, n_fields: int, body_cells: int = 0, body_arrays: int = 2, bubbles: int = 0, itemsize: int = 4
) -> tuple[int, int]:
    """Estimated peak bytes of a run: ``(fluid, bodies)``. The fluid's arrays per cell are the
    velocity (one per axis), the pressure and its mask, and each field with its source; the body
    stack has ``body_cells`` cells (capacity x cells per slot) of ``body_arrays`` arrays (phi and
    density, and tau_c with erosion); bubbles add ``ndim + 2`` values each. Every value is
    ``itemsize`` bytes (4 in float32, 8 with x64) times ``WORKSPACE_FACTOR`` for the solver's
    workspace. Within a factor of about 1.5 of what XLA allocates (see ``WORKSPACE_FACTOR``)."""
    ndim = len(grid_shape)
    fluid_values = math.prod(grid_shape) * (ndim + 2 + 2 * n_fields) + bubbles * (ndim + 2)
    scale = itemsize * WORKSPACE_FACTOR
    return fluid_values * scale, body_cells * body_arrays * scale


MEMORY_ENV = "JAXERODE_MAX_MEMORY_GB"


def memory_limit() -> tuple[float | None, str]:
    """The most bytes a scene may need, and where that limit comes from: ``$JAXERODE_MAX_MEMORY_GB``
    (GiB; ``inf`` for none), else the machine's physical memory; ``(None, ...)`` where neither is
    known. Raises ``ValueError`` for a setting that is not a positive number."""
    text = os.environ.get(MEMORY_ENV, "").strip()
    if text:
        try:
            gib = float(text)
        except ValueError:
            gib = float("nan")
        if not gib > 0:
            raise ValueError(f"{MEMORY_ENV} = {text!r}: must be a positive number of GiB (or inf)")
        return gib * 2**30, f"{MEMORY_ENV} = {text}"
    try:
        return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")), (
            f"the machine's memory; set {MEMORY_ENV} to change it"
        )
    except (AttributeError, ValueError, OSError):  # no sysconf (Windows) or no such name
        return None, "unknown"


def _check_memory(top, grid: Grid, ctx: _Ctx) -> int:
    """Refuse a scene whose memory estimate exceeds the limit, or one of whose arrays would have
    more than 2**31 - 1 entries (XLA indexes in int32), naming ``grid.shape`` or the largest body's
    ``cells`` (``solids.capacity`` when that is what grew the stack)."""
    bodies, nd = top["bodies"], grid.ndim
    n_bodies = len(bodies)
    capacity = max(top["solids"]["capacity"] or n_bodies, n_bodies)
    slot = tuple(max(b["cells"][a] for b in bodies) for a in range(nd)) if bodies else ()
    body_cells = capacity * math.prod(slot) if bodies else 0
    eroding = any(b["erosion"] is not None for b in bodies)
    bubbles = top["bubbles"]["capacity"] if top["bubbles"] is not None else 0
    itemsize = np.dtype(jnp.result_type(float)).itemsize
    fluid, body = estimate_memory(grid.shape, len(top["fields"]), body_cells, 2 + eroding, bubbles, itemsize)
    big = max(range(n_bodies), key=lambda i: math.prod(bodies[i]["cells"])) if bodies else None
    if body > fluid:
        if top["solids"]["capacity"] is not None and capacity > n_bodies:
            key, value = "solids.capacity", capacity
        else:
            key, value = f"bodies[{big}].cells", list(bodies[big]["cells"])
    else:
        key, value = "grid.shape", list(grid.shape)
    try:
        limit, why = memory_limit()
    except ValueError as e:
        raise SceneError(_one_line(f"{ctx.source}: {e}")) from None
    need = fluid + body
    if limit is not None and need > limit:
        parts = f"{math.prod(grid.shape)} fluid cells x {nd + 2 + 2 * len(top['fields'])} arrays"
        if body_cells:
            parts += f" + {body_cells} body cells x {2 + eroding} arrays"
        ctx.fail(
            key,
            value,
            f"needs about {need / 2**30:.3g} GiB ({parts}, x {itemsize} bytes x {WORKSPACE_FACTOR} for the "
            f"solver's workspace), over the limit of {limit / 2**30:.3g} GiB ({why})",
        )
    faces = max(math.prod(grid.face_shape(a)) for a in range(nd))
    if faces > INT32_MAX:
        ctx.fail(
            "grid.shape",
            list(grid.shape),
            f"has {faces} velocity faces along one axis, over {INT32_MAX} (int32 indexing)",
        )
    if body_cells * nd > INT32_MAX:
        ctx.fail(
            key,
            value,
            f"makes a body stack of {body_cells} cells x {nd} axes, over {INT32_MAX} (int32 indexing)",
        )
    return need


# ---------------------------------------------------------------------------------------------
# Section builders.


def _grid(t, shape, periodic, ctx) -> Grid:
    if t["size"] is not None and t["spacing"] is not None:
        ctx.fail("grid.spacing", list(t["spacing"]), "give either grid.size or grid.spacing, not both")
    if t["size"] is not None:
        spacing = tuple(s / n for s, n in zip(t["size"], shape))
    elif t["spacing"] is not None:
        spacing = t["spacing"]
    else:
        ctx.fail_key("grid", "needs grid.size (the domain extent) or grid.spacing (the cell size)")
    _check_spacing(spacing, "grid.size" if t["size"] is not None else "grid.spacing", t, ctx)
    return Grid(shape, spacing, t["origin"], periodic)


def _check_spacing(spacing, key, t, ctx):
    """A cell size must be a normal float32 number (1.18e-38 or more): a smaller one is 0 or
    imprecise in float32, and 1 / h overflows."""
    for a, h in enumerate(spacing):
        if not h >= FLOAT32_TINY:
            given = t[key.rsplit(".", 1)[1]]
            ctx.fail(
                key,
                list(given),
                f"gives a cell size of {h:.3g} along {'xyz'[a]}, below float32's smallest normal number "
                f"({FLOAT32_TINY:.3g})",
            )


def _boundaries(raw, ctx) -> bc.Boundaries:
    nd = ctx.ndim
    allowed = SIDE_NAMES[: 2 * nd]
    if not isinstance(raw, dict):
        ctx.fail("boundaries", raw, f"must be a table, got {_typename(raw)}")
    for k, v in raw.items():
        if k not in allowed:
            extra = " (the grid is 2D)" if k in SIDE_NAMES else ""
            known = ", ".join(allowed)
            ctx.fail(_join("boundaries", k), v, f"unknown key{extra}{_suggest(k, allowed)} (known: {known})")
    sides = []
    for a in range(nd):
        pair = []
        for where in ("lower", "upper"):
            key = f"{'xyz'[a]}_{where}"
            path = f"boundaries.{key}"
            v = raw.get(key, {})
            if isinstance(v, str):  # shorthand: x_lower = "open"
                v = {"kind": v}
                t = read_table(v, SIDE, path, ctx)
                path_kind = path
            else:
                t = read_table(v, SIDE, path, ctx)
                path_kind = f"{path}.kind"
            kind = t["kind"]
            for k, owner in SIDE_ONLY.items():
                if k in v and kind != owner:
                    ctx.fail(f"{path}.{k}", v[k], f'only applies to kind = "{owner}" (this side is "{kind}")')
            if t["velocity"] is not None and t["velocity"][a] != 0.0:
                ctx.fail(
                    f"{path}.velocity",
                    list(t["velocity"]),
                    f"a wall moves tangentially: its {'xyz'[a]} component must be 0",
                )
            for name, value in t["values"].items():
                if name not in ctx.fields:
                    ctx.fail(
                        _join(f"{path}.values", name),
                        value,
                        f"unknown field{_suggest(name, ctx.fields)} "
                        f"(fields: {', '.join(ctx.fields) or 'none'})",
                    )
            pair.append((path_kind, kind, _side(t)))
        (p_lo, k_lo, lo), (p_hi, k_hi, hi) = pair
        if (k_lo == "periodic") != (k_hi == "periodic"):
            bad_path, bad_kind = (p_lo, k_lo) if k_lo != "periodic" else (p_hi, k_hi)
            ctx.fail(
                bad_path, bad_kind, f'the other side of axis {"xyz"[a]} is "periodic"; both sides must be'
            )
        sides.append((lo, hi))
    return tuple(sides)


def _side(t) -> bc.Side:
    return bc.Side(
        kind=t["kind"],
        velocity=t["velocity"],
        slip=t["slip"],
        speed=t["speed"],
        profile=t["profile"],
        values=tuple(t["values"].items()),
    )


def _buoyancy(t, ctx):
    for field, coeff in (("density_field", "alpha"), ("temperature_field", "beta")):
        if t[coeff] is not None and t[field] is None:
            ctx.fail(f"buoyancy.{coeff}", t[coeff], f"needs buoyancy.{field}")
    t = dict(t)
    t["alpha"] = 1.0 if t["alpha"] is None else t["alpha"]
    t["beta"] = 1.0 if t["beta"] is None else t["beta"]
    if t["ambient_temperature"] is not None and t["temperature_field"] is None:
        ctx.fail("buoyancy.ambient_temperature", t["ambient_temperature"], "needs buoyancy.temperature_field")
    t["ambient_temperature"] = t["ambient_temperature"] or 0.0
    return t


def _geometry(t, path, ctx) -> Obstacle:
    """The shape of an obstacle or a region, as an :class:`Obstacle` at rest (its signed distance)."""
    shape = t["shape"]
    if shape == "cylinder" and ctx.ndim != 3:
        ctx.fail(f"{path}.shape", shape, 'needs a 3D grid (use "sphere" for a disc in 2D)')
    needs = {"sphere": ("radius",), "box": ("half_size",), "cylinder": ("radius", "half_height")}[shape]
    for k in ("radius", "half_size", "half_height"):
        if k in needs and t[k] is None:
            ctx.fail_key(f"{path}.{k}", f"missing (a {shape} needs {' and '.join(needs)})")
        if k not in needs and t[k] is not None:
            v = list(t[k]) if isinstance(t[k], tuple) else t[k]
            ctx.fail(
                f"{path}.{k}", v, f'does not apply to shape = "{shape}" (it takes {" and ".join(needs)})'
            )
    size = {
        "sphere": lambda: (t["radius"],),
        "box": lambda: t["half_size"],
        "cylinder": lambda: (t["radius"], t["half_height"]),
    }[shape]()
    return Obstacle(shape, t["centre"], size)


def _obstacle(t, path, ctx) -> Obstacle:
    geo = _geometry(t, path, ctx)
    w = t["angular_velocity"]
    return Obstacle(
        geo.shape, geo.centre, geo.size, velocity=t["velocity"], angular_velocity=0.0 if w is None else w
    )


def _region_weight(t, path, grid: Grid, ctx) -> np.ndarray:
    """Cell weights in [0, 1] of a region, a linear ramp one cell wide across its surface (so a
    region's total does not jump as it moves by less than a cell)."""
    geo = _geometry(t, path, ctx)
    phi = np.asarray(geo.signed_distance(grid.cell_centres(), 0.0))
    w = np.clip(0.5 - phi / grid.min_spacing, 0.0, 1.0)
    if not np.any(w > 0):
        ctx.fail(f"{path}.centre", list(t["centre"]), "the region covers no cell of the grid")
    return w


def _initial_field(f, path, grid, ctx):
    init = f["initial"]
    if isinstance(init, float):
        return init
    out = np.zeros(grid.shape)
    for j, region in enumerate(init):
        w = _region_weight(region, f"{path}.initial[{j}]", grid, ctx)
        out = (1.0 - w) * out + w * region["value"]  # later regions paint over earlier ones
    return out


def _sources(f, path, grid, ctx):
    out = np.zeros(grid.shape)
    for j, region in enumerate(f["sources"]):
        out = out + region["rate"] * _region_weight(region, f"{path}.sources[{j}]", grid, ctx)
    return out


def _output(t, grid: Grid, names, ctx, bodies: bool = False, solids=None) -> Output:
    previews = list(names) + ["pressure", "speed"] + (["vorticity"] if grid.ndim == 2 else []) + ["none"]
    preview = t["preview"]
    if preview is None:
        preview = names[0] if names else "speed"
    else:
        preview = string(previews)(preview, "output.preview", ctx)
        preview = None if preview == "none" else preview
    allowed = list(names) + ["pressure", "velocity"] + (["bodies"] if bodies else [])
    fields = t["fields"]
    if fields is None:
        fields = tuple(allowed)
    for i, name in enumerate(fields):
        string(allowed)(name, f"output.fields[{i}]", ctx)
    rng = t["preview_range"]
    if rng is not None and not rng[0] < rng[1]:
        ctx.fail("output.preview_range", list(rng), "needs low < high")
    cmap = t["colormap"] or ("coolwarm" if preview in ("pressure", "vorticity") else "inferno")
    scale = t["preview_scale"] or max(1, 512 // max(grid.shape[:2]))
    width, height = grid.shape[0] * scale, grid.shape[1] * scale
    if scale > 1 and max(width, height) > MAX_PREVIEW_SIDE:
        ctx.fail(
            "output.preview_scale",
            scale,
            f"makes a {width} x {height} pixel preview ({grid.shape[0]} x {grid.shape[1]} cells x {scale}); "
            f"at most {MAX_PREVIEW_SIDE} pixels per side: use at most "
            f"{max(1, MAX_PREVIEW_SIDE // max(grid.shape[:2]))}",
        )
    solids = solids or {}
    return Output(
        preview,
        t["every"],
        tuple(dict.fromkeys(fields)),
        rng,
        cmap,
        scale,
        t["projection"],
        mesh_format=solids.get("mesh_format") or "obj",
        mass_properties=solids.get("mass_properties") or "smooth",
        vtk=t["vtk"],
        video=t["video"],
        video_fps=t["video_fps"],
    )


# ---------------------------------------------------------------------------------------------
# Solid bodies: [solids] and [[bodies]] -> BodySettings, a Bodies stack and the normal speeds.


@dataclasses.dataclass(frozen=True)
class BodyInfo:
    """One ``[[bodies]]`` entry as the outer loop needs it.

    Attributes:
        name: the body's name (file names and summary keys).
        slot: its index in the ``Bodies`` stack (``State.bodies``).
        path: its key path in the scene (``bodies[0]``), for messages.
        cells: its own grid's cells (the stack pads every body to the largest).
        speed: its normal speed (world length/time; negative shrinks it).
        erodes: whether it has an ``erosion`` table (paper 5.1).
        ground: whether it catches sediment (``ground = true``, paper 5.2).
        reacts: whether it has an ``acid`` table (paper 5.3).
        laws: the registered surface laws whose tables it has (:mod:`jaxerode.laws`).
        kind: ``"kinematic"``, ``"static"`` or ``"dynamic"`` (:mod:`jaxerode.rigid`).
        parent: the body this one split from (paper 4.3), or None.
    """

    name: str
    slot: int
    path: str
    cells: tuple[int, ...]
    speed: float
    erodes: bool = False
    ground: bool = False
    reacts: bool = False
    laws: tuple[str, ...] = ()
    kind: str = "kinematic"
    parent: str | None = None


@dataclasses.dataclass(frozen=True)
class _BuiltBodies:
    settings: solid.BodySettings | None = None
    stack: solid.Bodies | None = None
    speed: np.ndarray | None = None
    info: tuple[BodyInfo, ...] = ()
    erosion: dict | None = None  # make_params(erosion=...) arguments, when a body erodes
    laws: tuple = ()  # the registered laws some body has (instances, for Config.laws)
    law_params: dict = dataclasses.field(default_factory=dict)  # make_params(laws=...)


def _rotation_np(rotation, ndim) -> np.ndarray:
    return np.asarray(rotation_matrix(np.asarray(rotation, np.float64), ndim), np.float64)


def _cell_points(cells, spacing, origin) -> np.ndarray:
    """Local coordinates of a body grid's cell centres, ``cells + (d,)``."""
    axes = [o + (np.arange(n) + 0.5) * h for n, h, o in zip(cells, spacing, origin)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def _primitive(node: ShapeNode, q):
    """Signed distance of a primitive at points ``q`` in its own coordinates (jnp)."""
    p, zero = node.params, jnp.zeros(q.shape[-1], q.dtype)
    if node.type == "sphere":
        return prim.sphere(q, zero, p["radius"])
    if node.type == "box":
        return prim.box(q, zero, p["half_size"])
    if node.type == "cylinder":
        return prim.cylinder(q, zero, p["radius"], p["half_height"])
    if node.type == "capsule":
        return prim.capsule(q, p["a"], p["b"], p["radius"])
    if node.type == "torus":
        return prim.torus(q, zero, p["major_radius"], p["minor_radius"])
    if node.type == "plane":
        return prim.plane(q, zero, p["normal"])
    raise AssertionError(node.type)


def _shape_phi(node: ShapeNode, points: np.ndarray, grid: Grid, chain: list, dtype, ctx) -> np.ndarray:
    """phi of ``node`` at the body's local ``points`` (its cell centres, ``grid``), in local units.

    ``chain`` holds the ``(centre, R, scale)`` of the node's ancestors, outermost first.
    """
    nd = points.shape[-1]
    chain = chain + [(np.asarray(node.centre, np.float64), _rotation_np(node.rotation, nd), node.scale)]
    total_scale = math.prod(s for _, _, s in chain)
    if node.type in CSG:
        phis = [jnp.asarray(_shape_phi(c, points, grid, chain, dtype, ctx), dtype) for c in node.children]
        if node.type == "union":
            out = prim.union(*phis)
        elif node.type == "intersection":
            out = prim.intersection(*phis)
        elif node.type == "difference":
            out = prim.difference(phis[0], prim.union(*phis[1:]))
        else:
            r = node.params["radius"] * total_scale
            out = functools.reduce(lambda a, b: prim.smooth_union(a, b, r), phis)
        return np.asarray(out, np.float64)
    if node.type == "mesh":
        return _mesh_phi(node, grid, chain, ctx)
    q = points
    for c, rot, s in chain:  # body-local -> the node's own coordinates
        q = ((q - c) @ rot) / s
    return total_scale * np.asarray(_primitive(node, jnp.asarray(q, dtype)), np.float64)


def _mesh_phi(node: ShapeNode, grid: Grid, chain: list, ctx) -> np.ndarray:
    from . import meshes  # trimesh: only when a scene has a mesh

    where, name = f"{node.path}.file", node.params["file"]
    try:
        mesh = meshes.load_mesh(node.params["path"])
    except ValueError as e:
        ctx.fail(where, name, " ".join(str(e).removeprefix("load_mesh: ").split()))
    v = np.asarray(mesh.vertices, np.float64)
    for c, rot, s in reversed(chain):  # the mesh's coordinates -> body-local
        v = c + s * v @ rot.T
    mesh = mesh.copy()
    mesh.vertices = v
    try:
        return np.asarray(meshes.mesh_to_sdf(mesh, grid, robust=node.params["robust"]), np.float64)
    except ValueError as e:
        msg = " ".join(str(e).removeprefix("mesh_to_sdf: ").split())
        msg = msg.replace("pass robust=True", f"set {node.path}.robust = true")
        ctx.fail(where, name, msg)


@functools.partial(jax.jit, static_argnames=("iterations", "scheme"))
def _reinitialise(phi, spacing, iterations, scheme):
    return levelset.reinitialise(phi, spacing, iterations, scheme)


def _reinit_iterations(cells) -> int:
    """Pseudo-time steps of the one reinitialisation of a CSG body: the distance is corrected out to
    about half the grid's width from the surface (at most 32 cells)."""
    return min(max(cells), 64)


_EXPR_FUNCTIONS = (
    "sin",
    "cos",
    "tan",
    "arcsin",
    "arccos",
    "arctan",
    "arctan2",
    "sinh",
    "cosh",
    "tanh",
    "exp",
    "log",
    "log10",
    "log2",
    "sqrt",
    "abs",
    "floor",
    "ceil",
    "minimum",
    "maximum",
    "clip",
    "hypot",
    "sign",
)
_EXPR_CONSTANTS = {"pi": math.pi, "e": math.e}
_EXPR_BINOPS = {
    ast.Add: np.add,
    ast.Sub: np.subtract,
    ast.Mult: np.multiply,
    ast.Div: np.divide,
    ast.Pow: np.power,
}
_EXPR_MAX_LENGTH = 2000


def evaluate_expression(text: str, variables: dict[str, np.ndarray], path: str = "expression", ctx=None):
    """Evaluate a density expression such as ``"2000 + 500 * y"`` safely.

    The text is parsed with :mod:`ast` and walked: only numbers, the ``variables`` (``x``, ``y``,
    ``z``), ``pi``, ``e``, ``+ - * / **``, unary signs, parentheses and calls of the numpy functions
    in ``_EXPR_FUNCTIONS`` are allowed; anything else (names, attributes, subscripts, comparisons,
    keywords, strings) is a :class:`SceneError` naming ``path`` and the text. Nothing is ever passed
    to ``eval``.
    """
    ctx = ctx or _Ctx("<expression>")
    allowed = ", ".join(list(variables) + list(_EXPR_CONSTANTS))
    if len(text) > _EXPR_MAX_LENGTH:
        ctx.fail(path, text, f"is too long ({len(text)} characters, at most {_EXPR_MAX_LENGTH})")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as e:
        ctx.fail(path, text, f"is not a valid expression ({e.msg} at column {e.offset})")
    except (RecursionError, MemoryError, ValueError):
        ctx.fail(path, text, "is not a valid expression (too deeply nested)")

    def bad(node, what=None):
        what = what or f"{type(node).__name__} {ast.unparse(node)!r}"
        ctx.fail(
            path,
            text,
            f"{what} is not allowed: use numbers, {allowed}, + - * / **, parentheses and the "
            f"functions {', '.join(_EXPR_FUNCTIONS)}",
        )

    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant):
            if type(node.value) in (int, float):
                return np.float64(node.value)
            bad(node, f"the constant {node.value!r}")
        if isinstance(node, ast.Name):
            if node.id in variables:
                return variables[node.id]
            if node.id in _EXPR_CONSTANTS:
                return np.float64(_EXPR_CONSTANTS[node.id])
            extra = " (the scene is 2D)" if node.id == "z" else ""
            names = list(variables) + list(_EXPR_CONSTANTS) + list(_EXPR_FUNCTIONS)
            ctx.fail(
                path, text, f"unknown name {node.id!r}{extra}{_suggest(node.id, names)} (allowed: {allowed})"
            )
        if isinstance(node, ast.BinOp) and type(node.op) in _EXPR_BINOPS:
            return _EXPR_BINOPS[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = ev(node.operand)
            return -v if isinstance(node.op, ast.USub) else +v
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in _EXPR_FUNCTIONS:
                name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
                bad(node, f"the function {name!r}{_suggest(name, _EXPR_FUNCTIONS)}")
            if node.keywords:
                bad(node, "keyword arguments")
            args = [ev(a) for a in node.args]
            try:
                return getattr(np, node.func.id)(*args)
            except (TypeError, ValueError) as e:
                ctx.fail(path, text, f"{node.func.id}(): {e}")
        bad(node)

    with np.errstate(all="ignore"):
        try:
            return ev(tree)
        except RecursionError:
            ctx.fail(path, text, "is not a valid expression (too deeply nested)")


def _body_density(spec, grid: Grid, path, ctx) -> np.ndarray | float:
    """The density of a body at its cells (mass / world volume), from its ``density`` spec, by
    :mod:`jaxerode._density` on the body's own ``grid`` (local coordinates)."""
    kind, value = spec
    if kind == "constant":
        return value
    if kind == "strata":  # its densities and boundaries were checked when parsed
        a, bounds, dens = value
        return np.asarray(density_fields.strata(grid, a, bounds, dens), np.float64)
    if kind == "file":
        name, full = value
        try:
            return np.asarray(density_fields.from_file(full, grid), np.float64)
        except ValueError as e:
            msg = " ".join(str(e).removeprefix("density.from_file: ").split())
            ctx.fail(f"{path}.file", name, msg.replace("expected the grid's shape", "the body's cells are"))
    where = f"{path}.expression"

    def fn(x):
        x = np.asarray(x, np.float64)
        variables = {AXES[a]: x[..., a] for a in range(grid.ndim)}
        return np.asarray(evaluate_expression(value, variables, where, ctx), np.float64)

    with np.errstate(all="ignore"):
        rho = np.asarray(density_fields.from_function(grid, fn), np.float64)
    if not np.all(np.isfinite(rho)):
        ctx.fail(where, value, "gives NaN or infinite densities")
    if np.any(rho < 0):
        ctx.fail(where, value, f"gives negative densities (down to {float(rho.min()):g})")
    return rho


def _world_box(cells, spacing, origin, frame_np) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box of a body grid's box (the cells' outer faces)."""
    rot, t, s = frame_np
    lo = np.asarray(origin, np.float64)
    ext = np.asarray(cells) * np.asarray(spacing)
    corners = np.array(list(itertools.product(*[(0.0, e) for e in ext]))) + lo
    world = s * corners @ rot.T + t
    return world.min(0), world.max(0)


def _off_values(constants: dict[str, settings.Constant], capacity: int) -> dict[str, np.ndarray]:
    """``(capacity,)`` arrays of each constant's ``off`` value (bodies without the law's table)."""
    return {k: np.full(capacity, float(c.off)) for k, c in constants.items()}


def _build_bodies(solids_t, bodies_t, raw, grid: Grid, ctx) -> _BuiltBodies:
    nd = grid.ndim
    if not bodies_t:
        if "solids" in raw:
            ctx.fail("solids", raw["solids"], "there are no [[bodies]] for these settings")
        return _BuiltBodies()
    n = len(bodies_t)
    capacity = solids_t["capacity"]
    if capacity is None:
        capacity = n
    elif capacity < n:
        ctx.fail("solids.capacity", capacity, f"must be at least the number of [[bodies]] ({n})")
    names = []
    for i, b in enumerate(bodies_t):
        name = b["name"] or f"body{i}"
        if name in names:
            ctx.fail(f"bodies[{i}].name", name, f"duplicate body name (also bodies[{names.index(name)}])")
        names.append(name)
    if not solids_t["rigid_motion"]:
        for i, b in enumerate(bodies_t):
            if b["kind"] == "dynamic":
                ctx.fail(f"bodies[{i}].kind", b["kind"], "needs solids.rigid_motion = true")
            for k in ("velocity", "angular_velocity"):
                v = b[k]
                if v is not None and np.any(np.asarray(v) != 0):
                    ctx.fail(
                        f"bodies[{i}].{k}",
                        list(v) if isinstance(v, tuple) else v,
                        "needs solids.rigid_motion = true",
                    )
    shape = tuple(max(b["cells"][a] for b in bodies_t) for a in range(nd))
    speeds = [b["speed"] for b in bodies_t]
    settings = solid.BodySettings(
        capacity=capacity,
        shape=shape,
        scheme=solids_t["scheme"],
        cfl=solids_t["cfl"],
        max_substeps=solids_t["max_substeps"],
        move_surfaces=any(s != 0 for s in speeds),
        reinit_every=solids_t["reinit_every"],
        reinit_iterations=solids_t["reinit_iterations"],
        rigid_motion=solids_t["rigid_motion"],
    )
    dtype = jnp.result_type(float)
    stack = solid.empty(capacity, shape, dtype)
    speed = np.zeros(capacity)
    # Per law and constant one value per slot; a body without the law's table (and an empty slot)
    # gets the constant's ``off`` value, at which the law does nothing there (erosion: k = 0).
    erosion = _off_values(erosion_law.CONSTANTS, capacity)
    erosion["tau_c"] = np.full((capacity,) + shape, erosion_law.CONSTANTS["tau_c"].off)
    used = [name for name in laws.REGISTRY if any(b.get(name) is not None for b in bodies_t)]
    law_params = {name: _off_values(laws.REGISTRY[name].constants, capacity) for name in used}
    info = []
    dom_lo = np.asarray(grid.origin)
    dom_hi = dom_lo + np.asarray(grid.size)
    for i, b in enumerate(bodies_t):
        path = f"bodies[{i}]"
        ctx.where = path  # for an error no check reports (running out of memory)
        cells = b["cells"]
        if b["size"] is not None and b["spacing"] is not None:
            ctx.fail(
                f"{path}.spacing", list(b["spacing"]), f"give either {path}.size or {path}.spacing, not both"
            )
        if b["size"] is not None:
            spacing = tuple(s / c for s, c in zip(b["size"], cells))
        elif b["spacing"] is not None:
            spacing = b["spacing"]
        else:
            ctx.fail_key(
                path, "needs spacing (the body's cell size, local length) or size (its grid's extent)"
            )
        _check_spacing(spacing, f"{path}.size" if b["size"] is not None else f"{path}.spacing", b, ctx)
        origin = b["origin"] or tuple(-0.5 * c * h for c, h in zip(cells, spacing))
        zero_w = 0.0 if nd == 2 else (0.0, 0.0, 0.0)
        rotation = b["rotation"] if b["rotation"] is not None else zero_w
        frame_np = (_rotation_np(rotation, nd), np.asarray(b["position"], np.float64), b["scale"])
        lo, hi = _world_box(cells, spacing, origin, frame_np)
        if np.any(hi <= dom_lo) or np.any(lo >= dom_hi):
            ctx.fail(
                f"{path}.position",
                list(b["position"]),
                f"the body's grid (world box {_fmt(lo.round(6).tolist())} to {_fmt(hi.round(6).tolist())}) "
                f"misses the fluid domain ({_fmt(dom_lo.tolist())} to {_fmt(dom_hi.tolist())})",
            )
        body_grid = Grid(cells, spacing, origin)
        points = _cell_points(cells, spacing, origin)
        node = b["shape"]
        phi = _shape_phi(node, points, body_grid, [], dtype, ctx)
        if not np.all(np.isfinite(phi)):
            ctx.fail_key(f"{path}.shape", "gives NaN or infinite distances")
        if not np.any(phi < 0):
            ctx.fail_key(
                f"{path}.shape",
                f"covers no cell of the body's grid (local box {_fmt(list(origin))} to "
                f"{_fmt([o + c * h for o, c, h in zip(origin, cells, spacing)])}); move it or enlarge the grid",
            )
        if node.needs_reinit():
            phi = np.asarray(
                _reinitialise(
                    jnp.asarray(phi, dtype),
                    jnp.asarray(spacing, dtype),
                    iterations=_reinit_iterations(cells),
                    scheme=settings.scheme,
                ),
                np.float64,
            )
        rho = _body_density(b["density"], body_grid, f"{path}.density", ctx)
        frame = Frame.make(nd, b["position"], rotation, b["scale"], dtype=dtype)
        w = b["angular_velocity"]
        stack, slot = solid.add_body(
            stack,
            phi,
            spacing,
            origin=origin,
            frame=frame,
            density=rho,
            velocity=b["velocity"],
            angular_velocity=None if w is None else np.atleast_1d(np.asarray(w, np.float64)),
            kind=b["kind"],
        )
        speed[slot] = b["speed"]
        if b["erosion"] is not None:
            law = b["erosion"]
            for key in ("k", "K", "m", "a"):
                erosion[key][slot] = law[key]
            erosion["tau_c"][slot] = _tau_c_map(law, body_grid, shape, f"{path}.erosion", ctx)
        for name in used:
            for key, value in (b[name] or {}).items():
                law_params[name][key][slot] = value
        info.append(
            BodyInfo(
                names[i],
                slot,
                path,
                tuple(cells),
                b["speed"],
                b["erosion"] is not None,
                b["ground"],
                b["acid"] is not None,
                tuple(name for name in used if b[name] is not None),
                b["kind"],
            )
        )
    eroding = any(b.erodes for b in info)
    return _BuiltBodies(
        settings,
        stack,
        speed,
        tuple(info),
        erosion if eroding else None,
        tuple(laws.REGISTRY[name]() for name in used),
        law_params,
    )


def _rigid(rigid_t, bodies_t, solids_t, raw, ctx):
    """``Config.rigid`` and the contact constants: on when ``[rigid]`` is given or a body is
    dynamic."""
    dynamic = any(b["kind"] == "dynamic" for b in bodies_t)
    if rigid_t is None and not dynamic:
        return None, None
    if not bodies_t:
        ctx.fail("rigid", raw.get("rigid"), "there are no [[bodies]] for these settings")
    if not solids_t["rigid_motion"]:
        ctx.fail("solids.rigid_motion", False, "must be true for [rigid] (the bodies move by their dynamics)")
    rigid_t = rigid_t or read_table({}, RIGID, "rigid", ctx)
    cfg = rigid_mod.RigidConfig(**{k: rigid_t[k] for k in _dataclass_fields(rigid_mod.RigidConfig)})
    return cfg, {k: rigid_t[k] for k in rigid_mod.CONSTANTS}


def _dataclass_fields(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def _split(split_t, fields, ctx):
    """The outer loop's :class:`jaxerode.rigid.SplitConfig`, or None."""
    if split_t is None:
        return None
    if split_t["into"] is not None and split_t["into"] not in fields:
        ctx.fail("split.into", split_t["into"], f"names no field (the fields are {list(fields)})")
    return rigid_mod.SplitConfig(**split_t)


def _pad_edge(values: np.ndarray, shape) -> np.ndarray:
    """A body-cell array extended to the stack's shape past its upper ends (edge values repeated)."""
    return np.pad(values, [(0, m - n) for n, m in zip(values.shape, shape)], mode="edge")


def _read_tau_c_file(name, full, grid: Grid, where, ctx) -> np.ndarray:
    """A tau_c map from a ``.npy`` file, or a ``.npz`` holding one array or one named ``tau_c``."""
    try:
        if full.lower().endswith(".npy"):
            values = np.load(full, allow_pickle=False)
        else:
            with np.load(full, allow_pickle=False) as data:
                keys = list(data.keys())
                if "tau_c" in keys:
                    values = data["tau_c"]
                elif len(keys) == 1:
                    values = data[keys[0]]
                else:
                    ctx.fail(where, name, f"holds arrays {keys}; name the map 'tau_c' or keep one array")
    except SceneError:
        raise
    except Exception as e:  # noqa: BLE001 (numpy raises several types for a damaged file)
        ctx.fail(where, name, f"cannot be read ({' '.join(str(e).split())})")
    values = np.asarray(values)
    if not np.issubdtype(values.dtype, np.number) or np.iscomplexobj(values):
        ctx.fail(where, name, f"holds {values.dtype} values, expected real numbers")
    if values.shape != tuple(grid.shape):
        ctx.fail(
            where,
            name,
            f"holds an array of shape {values.shape}, the body's cells are {tuple(grid.shape)}",
        )
    return values.astype(np.float64)


def _read_png(name, full, where, ctx) -> np.ndarray:
    """A grayscale PNG as values in [0, 1] (8- or 16-bit, or 1-bit), rows top to bottom."""
    import skimage.io  # only for scenes with image maps

    try:
        img = np.asarray(skimage.io.imread(full))
    except Exception as e:  # noqa: BLE001 (imageio raises several types for a bad file)
        ctx.fail(where, name, f"cannot be read as a PNG ({' '.join(str(e).split())[:120]})")
    if img.ndim == 3:
        kind = {2: "grayscale with alpha", 3: "RGB", 4: "RGBA"}.get(img.shape[2], f"{img.shape[2]}-channel")
        ctx.fail(
            where,
            name,
            f"is a {kind} image ({img.shape[2]} channels); a tau_c map must be a grayscale PNG (one "
            "channel; convert it, e.g. skimage.color.rgb2gray)",
        )
    if img.ndim != 2 or min(img.shape) < 1:
        ctx.fail(where, name, f"holds an image of shape {img.shape}, expected rows x columns")
    if img.dtype == bool:
        return img.astype(np.float64)
    if img.dtype == np.uint8 or img.dtype == np.uint16:
        return img.astype(np.float64) / np.iinfo(img.dtype).max
    ctx.fail(where, name, f"holds {img.dtype} pixels, expected an 8- or 16-bit grayscale PNG")


def _image_map(spec, grid: Grid, where, ctx) -> np.ndarray:
    """tau_c from a grayscale image laid over the body grid's box along two local axes: columns
    (left to right) along the first axis, rows (bottom to top) along the second, ``low`` at black
    and ``high`` at white, bilinear between pixel centres; constant along a third axis."""
    from scipy import ndimage

    name, full, (ax_u, ax_v), low, high = spec
    gray = _read_png(name, full, where, ctx)
    rows, cols = gray.shape
    points = _cell_points(grid.shape, grid.spacing, grid.origin)
    ext = np.asarray(grid.shape) * np.asarray(grid.spacing)
    fu = (points[..., ax_u] - grid.origin[ax_u]) / ext[ax_u]  # 0 at the box's lower face, 1 at its upper
    fv = (points[..., ax_v] - grid.origin[ax_v]) / ext[ax_v]
    col = fu * cols - 0.5
    row = (1.0 - fv) * rows - 0.5  # the top row is the largest coordinate, as in the previews
    value = ndimage.map_coordinates(gray, [row.ravel(), col.ravel()], order=1, mode="nearest")
    return low + (high - low) * value.reshape(grid.shape)


def _tau_c_map(law, grid: Grid, shape, path, ctx) -> np.ndarray:
    """The critical shear stress on the stack's grid (``shape``) for one body's ``erosion`` table:
    its ``tau_c`` on the body's own cells (``grid``, local coordinates), extended past the upper
    ends, and ``PROTECTED_TAU_C`` at the cells inside any ``protect`` shape."""
    kind, value = law["tau_c"]
    where = f"{path}.tau_c"
    if kind == "constant":
        tau = np.full(grid.shape, value)
    elif kind == "file":
        tau = _read_tau_c_file(*value, grid, f"{where}.file", ctx)
        where = f"{where}.file"
    elif kind == "image":
        tau = _image_map(value, grid, f"{where}.image", ctx)
    else:
        where = f"{where}.expression"

        def fn(x):
            x = np.asarray(x, np.float64)
            variables = {AXES[a]: x[..., a] for a in range(grid.ndim)}
            return np.asarray(evaluate_expression(value, variables, where, ctx), np.float64)

        with np.errstate(all="ignore"):
            tau = np.asarray(density_fields.from_function(grid, fn), np.float64)
    label = value[0] if kind in ("file", "image") else value
    if not np.all(np.isfinite(tau)):
        ctx.fail(where, label, f"gives {int(np.sum(~np.isfinite(tau)))} NaN or infinite critical stresses")
    if np.any(tau < 0):
        ctx.fail(where, label, f"gives negative critical stresses (down to {float(tau.min()):g})")
    tau = _pad_edge(tau, shape)
    if law["protect"]:
        full = Grid(shape, grid.spacing, grid.origin)
        points = _cell_points(shape, grid.spacing, grid.origin)
        dtype = jnp.result_type(float)
        for j, node in enumerate(law["protect"]):
            inside = _shape_phi(node, points, full, [], dtype, ctx) < 0
            if not np.any(inside):
                ctx.fail_key(
                    f"{path}.protect[{j}]",
                    "covers no cell of the body's grid (its centre of every cell lies outside); move it "
                    "or enlarge it",
                )
            tau = np.where(inside, PROTECTED_TAU_C, tau)
    return tau


def _erosion(t, built: _BuiltBodies, raw, ctx) -> erosion_law.ErosionConfig | None:
    """``[erosion]`` and the bodies' ``erosion`` tables -> the ErosionConfig (None: nothing erodes)."""
    if t is not None and not built.info:
        ctx.fail("erosion", raw["erosion"], "there are no [[bodies]] to erode")
    if built.erosion is None:
        if t is not None:
            ctx.fail(
                "erosion",
                raw["erosion"],
                "no body erodes: give one an erosion table (bodies[i].erosion = { k = ... })",
            )
        return None
    t = t or {k: key.default for k, key in EROSION.items()}
    return erosion_law.ErosionConfig(
        shear=t["shear"], band=t["band"], smooth=t["smooth"], **_distance("erosion", t, raw, ctx)
    )


def _distance(section: str, t, raw, ctx) -> dict:
    """A law's sampling distance: ``distance`` (fluid cells) or ``distance_m`` (world length), not both."""
    given = raw.get(section) if isinstance(raw.get(section), dict) else {}
    if "distance" in given and "distance_m" in given:
        ctx.fail(
            f"{section}.distance_m",
            t["distance_m"],
            f"and {section}.distance = {t['distance']:g} both set the sampling distance: give one "
            "(distance in fluid cells, distance_m in world length)",
        )
    return {"distance": t["distance"], "distance_m": t["distance_m"]}


def _sediment(t, built: _BuiltBodies, raw, ctx):
    """``[sediment]`` and the bodies' ``ground`` flags -> (SedimentConfig, make_params arguments),
    or (None, None) without a ``[sediment]`` section."""
    if t is None:
        for b in built.info:
            if b.ground:
                ctx.fail(
                    f"{b.path}.ground", True, "needs a [sediment] section (the sediment that settles on it)"
                )
        return None, None
    field = t["field"]
    if field not in ctx.fields:
        ctx.fail(
            "sediment.field",
            field,
            f"names no field{_suggest(field, ctx.fields)}: the suspended sediment must be one of the "
            f"[[fields]] (fields: {', '.join(ctx.fields) or 'none'})",
        )
    if not t["particle_density"] > t["fluid_density"]:
        ctx.fail(
            "sediment.particle_density",
            t["particle_density"],
            f"must be > sediment.fluid_density = {t['fluid_density']:g} (particles that settle)",
        )
    slots = [b.slot for b in built.info if b.ground]
    names = [b.name for b in built.info]
    for i, name in enumerate(t["ground"]):
        if name not in names:
            have = ", ".join(names) if names else "none: the scene has no [[bodies]]"
            ctx.fail(f"sediment.ground[{i}]", name, f"no such body{_suggest(name, names)} (bodies: {have})")
        slots.append(built.info[names.index(name)].slot)
    config = sediment_law.SedimentConfig(
        field=field,
        hindered=t["hindered"],
        ground=tuple(sorted(set(slots))),
        exchange=t["exchange"],
        **_distance("sediment", t, raw, ctx),
    )
    params = {k: t[k] for k in ("radius", "particle_density", "fluid_density", "viscosity", "c_max", "n")}
    return config, params


def _acid(t, bubbles_t, bodies_t, built: _BuiltBodies, raw, ctx):
    """``[acid]``, ``[bubbles]`` and the bodies' ``acid`` tables -> (AcidConfig, make_params(acid=...)
    arguments, BubbleConfig, make_params arguments for the bubbles); Nones without ``[acid]``."""
    reacting = [(i, b["acid"]) for i, b in enumerate(bodies_t) if b["acid"] is not None]
    if t is None:
        if reacting:
            i, _ = reacting[0]
            ctx.fail(
                f"bodies[{i}].acid",
                raw["bodies"][i]["acid"],
                "needs an [acid] section (the reaction the body's surface takes part in)",
            )
        if bubbles_t is not None:
            ctx.fail("bubbles", raw["bubbles"], "needs an [acid] section (bubbles are born from its gas)")
        return None, None, None, {}
    if not built.info:
        ctx.fail("acid", raw["acid"], "there are no [[bodies]] for the acid to dissolve")
    if not reacting:
        ctx.fail("acid", raw["acid"], "no body reacts: give one an acid table (bodies[i].acid = { A = ... })")
    r = t["reaction"] if t["reaction"] is not None else read_table({}, REACTION, "acid.reaction", ctx)
    have = ", ".join(ctx.fields) or "none"

    def field(path, name):
        if name not in ctx.fields:
            ctx.fail(
                path,
                name,
                f"names no field{_suggest(name, ctx.fields)}: the reaction's fields must be among the "
                f"[[fields]] (fields: {have})",
            )

    field("acid.reaction.acid", r["acid"])
    for name in r["products"]:
        field(_join("acid.reaction.products", name), name)
        if name == r["acid"]:
            ctx.fail(
                _join("acid.reaction.products", name), r["products"][name], "the acid cannot be a product"
            )
    if r["temperature"] is not None:
        field("acid.reaction.temperature", r["temperature"])
        if r["temperature"] == r["acid"] or r["temperature"] in r["products"]:
            ctx.fail(
                "acid.reaction.temperature", r["temperature"], "must differ from the acid and the products"
            )
        if t["temperature"] is not None:
            ctx.fail(
                "acid.temperature",
                t["temperature"],
                f"only applies to a fixed temperature (acid.reaction.temperature = false); the "
                f"temperature is the field {r['temperature']!r}",
            )
    reaction = acid_law.Reaction(
        acid=r["acid"],
        acid_per_metal=r["acid_per_metal"],
        products=tuple(r["products"].items()),
        temperature=r["temperature"],
    )
    config = acid_law.AcidConfig(
        reaction=reaction, band=t["band"], etch_width=t["etch_width"], **_distance("acid", t, raw, ctx)
    )
    capacity = built.settings.capacity
    per_body = _off_values(acid_law.BODY_CONSTANTS, capacity)
    for i, law in reacting:
        slot = built.info[i].slot
        for k, values in per_body.items():
            values[slot] = law[k]
    temperature = DEFAULT_TEMPERATURE if t["temperature"] is None else t["temperature"]
    params = {**per_body, "heat": t["heat"], "heat_capacity": t["heat_capacity"], "temperature": temperature}
    if bubbles_t is None:
        return config, params, None, {}
    gas = bubbles_t["gas"]
    if gas not in r["products"]:
        ctx.fail(
            "bubbles.gas",
            gas,
            f"is not a product of the reaction{_suggest(gas, r['products'])} "
            f"(acid.reaction.products: {', '.join(r['products'])})",
        )
    bubbles = bubble_law.BubbleConfig(
        gas=gas,
        capacity=bubbles_t["capacity"],
        gas_per_bubble=bubbles_t["gas_per_bubble"],
        births_per_step=bubbles_t["births_per_step"],
        seed=bubbles_t["seed"],
    )
    return config, params, bubbles, {"bubble_rise_speed": bubbles_t["rise_speed"]}


def _fingerprint(raw: dict, files=()) -> str:
    """Hash of what a checkpoint depends on: everything but the run length, outputs and name, and
    the contents of the files the scene reads (meshes, densities)."""
    keep = {k: v for k, v in raw.items() if k not in ("output", "scene")}
    if isinstance(keep.get("time"), dict):
        free = ("frames", "max_cfl", "max_substeps")
        keep["time"] = {k: v for k, v in keep["time"].items() if k not in free}
    if isinstance(keep.get("solids"), dict):  # output settings
        keep["solids"] = {
            k: v for k, v in keep["solids"].items() if k not in ("mesh_format", "mass_properties")
        }
    if files:
        contents = []
        for path in sorted(set(files)):
            with open(path, "rb") as f:
                contents.append(hashlib.sha256(f.read()).hexdigest())
        keep["__files__"] = contents
    text = json.dumps(keep, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
