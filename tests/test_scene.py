"""Scene files: validation messages (file, key path, value), and what a valid scene builds.

Nothing here compiles a time step: parsing is plain Python and NumPy.
"""

import copy
import math
import pathlib
import re

import numpy as np
import pytest

import jaxerode as je
from jaxerode import scene as sc

BASE = {
    "scene": {"name": "base"},
    "grid": {"shape": [16, 16], "size": [1.0, 1.0]},
    "time": {"frames": 3, "frame_dt": 0.05},
    "buoyancy": {"temperature_field": "temperature", "beta": 0.5},
    "fields": [
        {
            "name": "smoke",
            "sources": [{"shape": "sphere", "centre": [0.5, 0.25], "radius": 0.15, "rate": 2.0}],
        },
        {"name": "temperature", "kappa": 1e-3},
    ],
    "obstacles": [{"shape": "sphere", "centre": [0.5, 0.65], "radius": 0.12}],
}


def edit(path: str, value, base=BASE):
    """A copy of ``base`` with the value at a dotted path (list indices as numbers) replaced;
    ``value=DELETE`` removes the key."""
    raw = copy.deepcopy(base)
    d = raw
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if k.isdigit() else d.setdefault(k, {})
    last = int(keys[-1]) if keys[-1].isdigit() else keys[-1]
    if value is DELETE:
        del d[last]
    else:
        d[last] = value
    return raw


DELETE = object()
DOCS = pathlib.Path(__file__).parent.parent / "docs" / "scenes.md"


def error(raw, source="s.toml") -> str:
    with pytest.raises(sc.SceneError) as e:
        sc.parse_scene(raw, source=source)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"{source}: ")
    return msg


def test_base_scene_builds_config_state_params():
    s = sc.parse_scene(BASE, source="base.toml")
    assert isinstance(s, je.Scene)
    g = s.config.grid
    assert g.shape == (16, 16) and g.spacing == (1 / 16, 1 / 16) and g.periodic == (False, False)
    assert s.config.scalar_names == ("smoke", "temperature")
    assert [f.diffuse for f in s.config.scalars] == [False, True]  # diffuse defaults to kappa > 0
    assert s.config.buoyancy_temperature == "temperature" and s.config.buoyancy_density is None
    assert s.config.obstacles[0].size == (0.12,)
    np.testing.assert_allclose(s.params.gravity, [0.0, -9.81])  # y is up by default
    assert float(s.params.buoyancy_temperature) == 0.5
    assert float(s.params.kappa["temperature"]) == 1e-3
    assert s.frames == 3 and s.frame_dt == 0.05 and s.dt is None and s.cfl == 0.9
    assert s.output.preview == "smoke" and s.output.fields == ("smoke", "temperature", "pressure", "velocity")
    assert all(b.kind == "wall" for pair in s.config.boundaries for b in pair)
    assert float(s.state.t) == 0.0 and float(np.abs(s.state.scalars["smoke"]).max()) == 0.0


def test_source_region_is_smoothed_disc_with_the_right_total():
    s = sc.parse_scene(BASE)
    src = np.asarray(s.params.sources["smoke"])
    h = 1 / 16
    # The one-cell ramp keeps the total close to rate * area (exact for a straight edge).
    total = src.sum() * h * h
    assert total == pytest.approx(2.0 * math.pi * 0.15**2, rel=0.05)
    assert src.max() == pytest.approx(2.0) and src.min() == 0.0
    assert 0 < np.count_nonzero((src > 0) & (src < 2.0))  # a soft edge, not a staircase
    assert np.asarray(s.params.sources["temperature"]).max() == 0.0


def test_initial_regions_paint_in_order_over_zero():
    raw = edit(
        "fields.1.initial",
        [
            {"shape": "box", "centre": [0.5, 0.5], "half_size": [1.0, 0.25], "value": 3.0},
            {"shape": "sphere", "centre": [0.5, 0.5], "radius": 0.1, "value": -1.0},
        ],
    )
    T = np.asarray(sc.parse_scene(raw).state.scalars["temperature"])
    assert T[8, 8] == pytest.approx(-1.0)  # the later region wins where both cover
    assert T[1, 8] == pytest.approx(3.0)
    assert T[8, 0] == 0.0
    uniform = sc.parse_scene(edit("fields.1.initial", 2)).state.scalars["temperature"]
    assert np.all(np.asarray(uniform) == 2.0)  # an int is accepted as a float


def test_fluid_options_map_onto_config_and_params():
    raw = edit(
        "fluid",
        {
            "advection": "semi_lagrangian",
            "interpolation": "cubic",
            "viscosity": 1e-3,
            "viscosity_scheme": "crank_nicolson",
            "density": 1000,
            "gravity": [0, -1],
            "pressure_predictor": False,
            "initial_velocity": [0.5, 0.0],
            "pressure": {"rtol": 1e-6, "max_iterations": 50, "preconditioner": "jacobi", "smoothing": 3},
        },
    )
    s = sc.parse_scene(raw)
    c = s.config
    assert c.advection == "semi_lagrangian" and c.interpolation == 3 and c.viscosity
    assert c.viscosity_theta == 0.5 and c.diffusion_theta == 1.0 and not c.pressure_predictor
    assert c.pressure == je.PressureConfig(rtol=1e-6, max_iterations=50, preconditioner="jacobi", smoothing=3)
    assert float(s.params.viscosity) == 1e-3 and float(s.params.density) == 1000.0
    ux = np.asarray(s.state.u[0])
    assert ux[0].max() == 0.0 and ux[-1].max() == 0.0  # walls hold the normal velocity
    assert np.all(ux[1:-1] == 0.5)


def test_boundaries_shorthand_inflow_and_periodic_pairs():
    raw = edit(
        "boundaries",
        {
            "x_lower": "periodic",
            "x_upper": {"kind": "periodic"},
            "y_lower": {"kind": "inflow", "speed": 0.5, "profile": "parabolic", "values": {"smoke": 1.0}},
            "y_upper": "open",
        },
    )
    s = sc.parse_scene(raw)
    (xl, xu), (yl, yu) = s.config.boundaries
    assert s.config.grid.periodic == (True, False)
    assert xl.kind == xu.kind == "periodic" and yu.kind == "open"
    assert yl.kind == "inflow" and yl.speed == 0.5 and yl.profile == "parabolic" and yl.value("smoke") == 1.0
    assert s.config.grid.face_shape(0) == (16, 16)


def test_spacing_scalar_or_per_axis_and_origin():
    g = sc.parse_scene(edit("grid", {"shape": [16, 8], "spacing": 0.1, "origin": [-1, 0]})).config.grid
    assert g.spacing == (0.1, 0.1) and g.origin == (-1.0, 0.0)
    raw = edit("grid", {"shape": [16, 8], "spacing": [0.1, 0.2]})
    raw["obstacles"] = []
    raw["fields"][0]["sources"][0]["centre"] = [0.8, 0.8]
    assert sc.parse_scene(raw).config.grid.spacing == (0.1, 0.2)


def test_fixed_dt_that_divides_the_frame_and_meets_cfl_is_accepted():
    s = sc.parse_scene(edit("time.dt", 0.0125))
    assert s.dt == 0.0125
    assert je.timestep.substeps(s, 123.0) == 4  # a fixed dt ignores the speed


# ---------------------------------------------------------------------------------------------
# Errors: each names the file, the key path and the value.


def test_negative_spacing_message_names_file_key_value(tmp_path, monkeypatch):
    text = "[grid]\nshape = [16, 16]\nspacing = -0.1\n[time]\nframes = 2\nframe_dt = 0.1\n"
    (tmp_path / "plume.toml").write_text(text)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(sc.SceneError) as e:
        sc.load_scene("plume.toml")  # a file in the working directory wins over the built-in
    assert str(e.value) == "plume.toml: grid.spacing = -0.1: must be positive"


@pytest.mark.parametrize(
    "path, value, expect",
    [
        # Unknown keys, with close names suggested.
        (
            "gird",
            {"shape": [4, 4]},
            r"^s\.toml: gird = \{ shape = \[4, 4\] \}: unknown section; did you mean 'grid'",
        ),
        ("fluid.viscosty", 0.1, r"fluid\.viscosty = 0\.1: unknown key; did you mean 'viscosity'"),
        (
            "fields.0.sources.0.radios",
            0.1,
            r"fields\[0\]\.sources\[0\]\.radios = 0\.1: unknown key; did you mean 'radius'",
        ),
        ("boundaries.x_lowr", "open", r"boundaries\.x_lowr = \"open\": unknown key; did you mean 'x_lower'"),
        ("boundaries.z_lower", "open", r"boundaries\.z_lower = \"open\": unknown key \(the grid is 2D\)"),
        ("fluid.pressure.rtoll", 1e-3, r"fluid\.pressure\.rtoll = 0\.001: unknown key; did you mean 'rtol'"),
        # Wrong types; booleans are not numbers, floats are not integers.
        ("time.frames", "ten", r"time\.frames = \"ten\": must be an integer, got a string"),
        ("time.frames", 2.0, r"time\.frames = 2\.0: must be an integer, got a float"),
        ("fields.1.kappa", True, r"fields\[1\]\.kappa = true: must be a number, got a boolean"),
        ("fluid.pressure_predictor", 1, r"fluid\.pressure_predictor = 1: must be true or false"),
        ("fluid", 3, r"fluid = 3: must be a table, got an integer"),
        ("fields.0.sources", {"shape": "box"}, r"fields\[0\]\.sources = .*: must be an array of tables"),
        # Ranges.
        ("time.cfl", 1.5, r"time\.cfl = 1\.5: must be <= 1"),
        ("time.cfl", 0, r"time\.cfl = 0\.0: must be positive"),
        ("time.frame_dt", -1, r"time\.frame_dt = -1\.0: must be positive"),
        ("grid.shape", [16, 1], r"grid\.shape\[1\] = 1: must be >= 2"),
        ("grid.shape", [16], r"grid\.shape = \[16\]: must have 2 or 3 entries"),
        ("fields.1.kappa", -1e-3, r"fields\[1\]\.kappa = -0\.001: must be >= 0"),
        ("fields.0.initial", float("nan"), r"fields\[0\]\.initial = nan: must be finite"),
        ("fluid.advection", "maccormac", r"fluid\.advection = \"maccormack\"|did you mean 'maccormack'"),
        ("fluid.pressure.preconditioner", "mg", r"fluid\.pressure\.preconditioner = \"mg\": must be one of"),
        ("time.max_cfl", 0.5, r"time\.max_cfl = 0\.5: must be >= time\.cfl = 0\.9"),
        # Vector lengths against the grid dimension.
        ("obstacles.0.centre", [0.5], r"obstacles\[0\]\.centre = \[0\.5\]: must have 2 entries"),
        ("fluid.gravity", [0, 0, -9.81], r"fluid\.gravity = \[0, 0, -9\.81\]: must have 2 entries"),
        ("grid.size", [1.0, 1.0, 1.0], r"grid\.size = \[1\.0, 1\.0, 1\.0\]: must have 2 entries"),
        ("output.preview_range", [0.0], r"output\.preview_range = \[0\.0\]: must have 2 entries"),
        # Fields referenced by name.
        (
            "buoyancy.temperature_field",
            "temp",
            r"buoyancy\.temperature_field = \"temp\": must be one of \"smoke\", \"temperature\"; did you mean 'temperature'",
        ),
        ("buoyancy.alpha", 0.3, r"buoyancy\.alpha = 0\.3: needs buoyancy\.density_field"),
        ("output.preview", "smok", r"output\.preview = \"smok\": must be one of .*did you mean 'smoke'"),
        ("output.fields", ["smoke", "vel"], r"output\.fields\[1\] = \"vel\": must be one of"),
        (
            "boundaries.y_lower",
            {"kind": "inflow", "speed": 1.0, "values": {"smok": 1.0}},
            r"boundaries\.y_lower\.values\.smok = 1\.0: unknown field; did you mean 'smoke'",
        ),
        (
            "fields.1.name",
            "smoke",
            r"fields\[1\]\.name = \"smoke\": duplicate field name \(also fields\[0\]\)",
        ),
        ("fields.1.name", "pressure", r"fields\[1\]\.name = \"pressure\": is reserved"),
        ("fields.1.name", "2hot", r"fields\[1\]\.name = \"2hot\": must be an identifier"),
        ("fields.0.diffuse", False, None),  # fine: kappa is 0
        # Shapes and their sizes.
        ("obstacles.0.shape", "cylinder", r"obstacles\[0\]\.shape = \"cylinder\": needs a 3D grid"),
        (
            "obstacles.0",
            {"shape": "box", "centre": [0.5, 0.5], "half_size": [0.1, 0.1], "radius": 0.1},
            r"obstacles\[0\]\.radius = 0\.1: does not apply to shape = \"box\" \(it takes half_size\)",
        ),
        (
            "obstacles.0.half_size",
            [0.1, 0.1],
            r"obstacles\[0\]\.half_size = \[0\.1, 0\.1\]: does not apply to shape = \"sphere\"",
        ),
        ("obstacles.0.radius", DELETE, r"obstacles\[0\]\.radius: missing \(a sphere needs radius\)"),
        (
            "obstacles.0.angular_velocity",
            [0, 0, 1],
            r"obstacles\[0\]\.angular_velocity = \[0, 0, 1\]: must be a number, got an array",
        ),
        (
            "fields.0.sources.0.centre",
            [5.0, 5.0],
            r"fields\[0\]\.sources\[0\]\.centre = \[5\.0, 5\.0\]: the region covers no cell",
        ),
        ("fields.0.sources.0.rate", DELETE, r"fields\[0\]\.sources\[0\]\.rate: missing \(required\)"),
        # Boundaries.
        (
            "boundaries.x_lower",
            "periodic",
            r"boundaries\.x_upper\.kind = \"wall\": the other side of axis x is \"periodic\"",
        ),
        (
            "boundaries.y_upper",
            {"kind": "wall", "velocity": [1.0, 0.5]},
            r"boundaries\.y_upper\.velocity = \[1\.0, 0\.5\]: a wall moves tangentially: its y component must be 0",
        ),
        (
            "boundaries.y_upper",
            {"kind": "wall", "speed": 1.0},
            r"boundaries\.y_upper\.speed = 1\.0: only applies to kind = \"inflow\"",
        ),
        ("boundaries.y_upper", {"kind": "door"}, r"boundaries\.y_upper\.kind = \"door\": must be one of"),
        # Required keys and grid extent.
        ("time.frame_dt", DELETE, r"time\.frame_dt: missing \(required\)"),
        ("time", DELETE, r"^s\.toml: time: missing \(required\)"),
        (
            "grid.spacing",
            0.1,
            r"grid\.spacing = \[0\.1, 0\.1\]: give either grid\.size or grid\.spacing, not both",
        ),
        # A fixed dt must divide the frame.
        ("time.dt", 0.03, r"time\.dt = 0\.03: must divide time\.frame_dt = 0\.05 a whole number of times"),
    ],
)
def test_invalid_values_are_reported_with_key_path_and_value(path, value, expect):
    raw = edit(path, value)
    if expect is None:
        sc.parse_scene(raw)
        return
    assert re.search(expect, error(raw)), error(raw)


def test_unknown_field_in_buoyancy_names_the_key_and_value():
    msg = error(edit("buoyancy.density_field", "smog"))
    assert msg.startswith('s.toml: buoyancy.density_field = "smog": ')
    assert "'smoke'" in msg


def test_fixed_dt_past_the_cfl_limit_names_time_dt_value_and_cfl():
    raw = edit("fluid.initial_velocity", [2.0, 0.0])
    raw = edit("time.dt", 0.05, raw)
    msg = error(raw)
    # 0.05 s * 2 m/s / (1/16 m) = 1.6 > 0.9
    assert msg.startswith("s.toml: time.dt = 0.05: CFL number")
    assert "= 1.6 exceeds time.cfl = 0.9" in msg
    # Inflows count before the flow has any speed of its own.
    raw = edit("boundaries.y_lower", {"kind": "inflow", "speed": 3.0}, edit("time.dt", 0.025))
    assert "exceeds time.cfl" in error(raw)
    assert sc.parse_scene(edit("time.dt", 0.025)).dt == 0.025  # at rest, any dividing dt is fine


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(sc.SceneError) as e:
        sc.load_scene(tmp_path / "nope.toml")
    assert "nope.toml: no such scene file or built-in scene" in str(e.value)
    assert "plume" in str(e.value)  # lists the built-ins
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid]\nshape = [16, 16\n")
    with pytest.raises(sc.SceneError) as e:
        sc.load_scene(bad)
    assert str(e.value).startswith(f"{bad}: invalid TOML:") and "\n" not in str(e.value)


def test_3d_vectors_and_cylinders():
    raw = {
        "grid": {"shape": [8, 8, 8], "spacing": 0.125},
        "time": {"frames": 1, "frame_dt": 0.1},
        "fields": [
            {
                "name": "dye",
                "initial": [
                    {
                        "shape": "cylinder",
                        "centre": [0.5, 0.5, 0.5],
                        "radius": 0.3,
                        "half_height": 0.2,
                        "value": 1.0,
                    }
                ],
            }
        ],
        "obstacles": [
            {
                "shape": "box",
                "centre": [0.5, 0.2, 0.5],
                "half_size": [0.2, 0.1, 0.2],
                "angular_velocity": [0.0, 1.0, 0.0],
            }
        ],
    }
    s = sc.parse_scene(raw)
    assert s.config.grid.ndim == 3
    np.testing.assert_allclose(s.params.gravity, [0.0, -9.81, 0.0])
    assert s.config.obstacles[0].angular_velocity == (0.0, 1.0, 0.0)
    assert float(np.asarray(s.state.scalars["dye"]).max()) == 1.0
    msg = error(edit("obstacles.0.centre", [0.5, 0.5], raw))
    assert "obstacles[0].centre = [0.5, 0.5]: must have 3 entries" in msg


def test_builtin_scenes_load():
    names = sc.builtin_scenes()
    assert "plume" in names and "plume3d" in names
    plume = sc.load_scene("plume")
    assert plume.config.grid.shape == (96, 128) and plume.config.grid.ndim == 2
    assert plume.config.obstacles and plume.config.obstacles[0].shape == "sphere"
    assert plume.config.buoyancy_temperature == "temperature"
    assert plume.source == "plume.toml" and plume.description
    assert 40 <= plume.frames <= 120
    assert sc.load_scene("plume3d").config.grid.ndim == 3
    assert "96x128" in plume.summary_line()


def test_fingerprint_ignores_run_length_and_outputs_only():
    a = sc.parse_scene(BASE).fingerprint
    assert sc.parse_scene(edit("time.frames", 99)).fingerprint == a
    assert sc.parse_scene(edit("output.every", 2)).fingerprint == a
    assert sc.parse_scene(edit("time.frame_dt", 0.1)).fingerprint != a
    assert sc.parse_scene(edit("fields.1.kappa", 2e-3)).fingerprint != a


def test_docs_describe_every_key():
    docs = DOCS.read_text()
    for section, keys in sc.schema_keys().items():
        for key in keys:
            assert f"`{key}`" in docs, f"docs/scenes.md does not mention {section}.{key}"


def test_the_example_in_the_docs_is_a_valid_scene():
    import tomllib

    docs = DOCS.read_text()
    example = docs.split("## A complete example", 1)[1].split("```toml\n", 1)[1].split("```", 1)[0]
    s = sc.parse_scene(tomllib.loads(example), source="docs")
    assert s.name == "plume" and s.config.boundaries[1][1].kind == "open"
