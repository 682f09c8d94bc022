"""Each default and each range is declared once (:mod:`jaxerode._settings`): the scene loader's keys
come from the config dataclasses' fields and the laws' declared constants, so a scene file and a
direct ``Config(...)`` accept the same values and default to the same ones.

Nothing here simulates: scenes are only loaded.
"""

import copy
import dataclasses
import math

import numpy as np
import pytest

import jaxerode as je
from jaxerode import bodies as B
from jaxerode import _boundary as bc
from jaxerode import scene as sc
from jaxerode import _settings as settings
from jaxerode._fluid.pressure import PressureConfig
from jaxerode._phenomena import acid, bubbles, erosion, sediment
from jaxerode._world import FIELD_CONSTANTS, FLUID_CONSTANTS

BODY = {
    "name": "slab",
    "cells": [16, 16],
    "spacing": 0.01,
    "position": [0.5, 0.5],
    "shape": {"type": "box", "half_size": [0.04, 0.03]},
    "erosion": {"k": 1e-3},
    "acid": {"A": 1e-3},
}
# A scene with every section a setting lives in, each left at its defaults.
FULL = {
    "scene": {"name": "full"},
    "grid": {"shape": [16, 16], "size": [1.0, 1.0]},
    "time": {"frames": 2, "frame_dt": 0.05},
    "fields": [{"name": "acid"}, {"name": "gas"}, {"name": "sediment"}],
    "fluid": {"pressure": {}},
    "boundaries": {"x_lower": {}},
    "solids": {},
    "bodies": [BODY],
    "erosion": {},
    "sediment": {},
    "acid": {},
    "bubbles": {},
    "output": {},
}

# (section path, its schema table, the dataclass, an instance of it at its defaults, the keys
# derived from its fields)
DERIVED = [
    ("fluid.pressure", sc.PRESSURE, PressureConfig, PressureConfig(), sc.PRESSURE),
    (
        "solids",
        sc.SOLIDS,
        B.BodySettings,
        B.BodySettings(capacity=1, shape=(8, 8)),
        ["scheme", "cfl", "max_substeps", "reinit_every", "reinit_iterations", "rigid_motion"],
    ),
    ("solids", sc.SOLIDS, sc.Output, sc.Output(), ["mass_properties", "mesh_format"]),
    ("erosion", sc.EROSION, erosion.ErosionConfig, erosion.ErosionConfig(), sc.EROSION),
    (
        "sediment",
        sc.SEDIMENT,
        sediment.SedimentConfig,
        sediment.SedimentConfig(),
        ["field", "hindered", "exchange", "distance", "distance_m"],
    ),
    (
        "acid",
        sc.ACID,
        acid.AcidConfig,
        acid.AcidConfig(),
        ["distance", "distance_m", "band", "etch_width"],
    ),
    ("acid.reaction", sc.REACTION, acid.Reaction, acid.Reaction(), ["acid", "acid_per_metal"]),
    (
        "bubbles",
        sc.BUBBLES,
        bubbles.BubbleConfig,
        bubbles.BubbleConfig(),
        ["gas", "capacity", "gas_per_bubble", "births_per_step", "seed"],
    ),
    ("boundaries.x_lower", sc.SIDE, bc.Side, bc.Side(), ["kind", "slip", "speed", "profile"]),
    ("output", sc.OUTPUT, sc.Output, sc.Output(), ["every", "projection", "vtk", "video", "video_fps"]),
]
CASES = [(path, cls, base, name) for path, _, cls, base, names in DERIVED for name in names]


def edit(raw, path, value):
    raw = copy.deepcopy(raw)
    d = raw
    keys = path.split(".")
    for k in keys[:-1]:
        d = d.setdefault(k, {})
    d[keys[-1]] = value
    return raw


def refused(raw) -> str:
    with pytest.raises(sc.SceneError) as e:
        sc.parse_scene(raw, source="s.toml")
    msg = str(e.value)
    assert len(msg.splitlines()) == 1 and msg.startswith("s.toml: "), msg
    return msg


def outside(rng: settings.Range):
    """Values just outside ``rng`` (empty for a boolean: its type is its range)."""
    if rng.kind == "str":
        return ["surely-not-a-choice"] if rng.choices else []
    if rng.kind == "bool":
        return []
    out = []
    step = 1 if rng.kind == "int" else 0.0
    if rng.low is not None:
        out.append(rng.low if rng.low_open else rng.low - (step or max(1e-3 * abs(rng.low), 1e-9)))
    if rng.high is not None and rng.high < settings.INT32_MAX:
        out.append(rng.high if rng.high_open else rng.high + (step or max(1e-3 * abs(rng.high), 1e-9)))
    return out


@pytest.fixture(scope="module")
def full():
    return sc.parse_scene(copy.deepcopy(FULL), source="full.toml")


def test_every_derived_key_has_the_dataclass_default():
    for path, table, cls, _, names in DERIVED:
        for name in names:
            want = settings.default_of(cls, name)
            got = table[name].default
            assert got == want, f"{path}.{name}: scene default {got!r}, {cls.__name__} default {want!r}"


def test_a_scene_at_its_defaults_builds_the_dataclasses_defaults(full):
    """What the loader builds from empty sections equals the dataclasses built with no arguments:
    the defaults reach the simulation from one place."""
    cfg = full.config
    assert cfg.pressure == PressureConfig()
    assert cfg.erosion == erosion.ErosionConfig()
    ours = dataclasses.replace(cfg.bodies, capacity=1, shape=(8, 8), move_surfaces=False)
    assert ours == B.BodySettings(capacity=1, shape=(8, 8))
    assert dataclasses.replace(cfg.sediment, ground=()) == sediment.SedimentConfig()
    assert dataclasses.replace(cfg.acid, reaction=acid.Reaction()) == acid.AcidConfig()
    assert cfg.bubbles == bubbles.BubbleConfig()
    assert cfg.boundaries[0][0] == bc.Side()
    assert cfg.cfl == settings.default_of(je.Config, "cfl")
    assert cfg.advection == settings.default_of(je.Config, "advection")
    assert cfg.diffusion_rtol == settings.default_of(je.Config, "diffusion_rtol")
    out = full.output
    for name in ("every", "projection", "mesh_format", "mass_properties", "vtk", "video", "video_fps"):
        assert getattr(out, name) == settings.default_of(sc.Output, name), name


def test_a_scene_at_its_defaults_has_the_declared_constants(full):
    """The constants' defaults (declared once, in each law's CONSTANTS) are what the scene gives
    and what each law's make_params gives."""
    p = full.params
    slot = full.bodies[0].slot
    for k in ("K", "m", "a"):
        want = erosion.CONSTANTS[k].default
        assert float(getattr(p.erosion, k)[slot]) == want
        assert float(getattr(erosion.make_params(1, (4, 4)), k)[0]) == want
    assert float(np.max(p.erosion.tau_c[slot])) == erosion.CONSTANTS["tau_c"].default
    fresh = sediment.make_params()
    for k, c in sediment.CONSTANTS.items():
        assert float(getattr(p.sediment, k)) == pytest.approx(c.default, rel=1e-12), k
        assert float(getattr(fresh, k)) == pytest.approx(c.default, rel=1e-12), k
    for k, c in acid.BODY_CONSTANTS.items():
        if c.default is not None:
            assert float(getattr(p.acid, k)[slot]) == c.default, k
    for k, c in acid.CONSTANTS.items():
        assert float(getattr(p.acid, k)) == c.default, k
    assert float(p.bubble_rise_speed) == bubbles.CONSTANTS["rise_speed"].default
    assert float(p.density) == FLUID_CONSTANTS["density"].default
    assert float(p.kappa["acid"]) == FIELD_CONSTANTS["kappa"].default


@pytest.mark.parametrize("path, cls, base, name", CASES, ids=[f"{c[0]}.{c[3]}" for c in CASES])
def test_the_scene_and_the_dataclass_refuse_the_same_values(path, cls, base, name):
    """Just past each bound (or a choice not offered): the scene refuses the value with its key
    path, and so does the dataclass, naming its field."""
    rng = settings.range_of(cls, name)
    bad_values = outside(rng)
    if rng.kind in ("int", "float"):
        assert bad_values, f"{cls.__name__}.{name} has no bound"
    for bad in bad_values:
        msg = refused(edit(FULL, f"{path}.{name}", bad))
        assert f"{path}.{name} = " in msg, msg
        with pytest.raises(ValueError, match=rf"^{cls.__name__}\.{name} must "):
            dataclasses.replace(base, **{name: bad})
    # the wrong type is refused by both too
    wrong = "text" if rng.kind != "str" else 3
    assert f"{path}.{name} = " in refused(edit(FULL, f"{path}.{name}", wrong))
    with pytest.raises(ValueError, match=rf"^{cls.__name__}\.{name} must "):
        dataclasses.replace(base, **{name: wrong})


CONSTANT_CASES = [
    ("bodies.0.erosion", erosion.CONSTANTS, ["k", "K", "m", "a"]),
    ("bodies.0.acid", acid.BODY_CONSTANTS, list(acid.BODY_CONSTANTS)),
    ("acid", acid.CONSTANTS, list(acid.CONSTANTS)),
    ("sediment", sediment.CONSTANTS, list(sediment.CONSTANTS)),
    ("bubbles", bubbles.CONSTANTS, list(bubbles.CONSTANTS)),
]


def _edit_body(raw, path, value):
    raw = copy.deepcopy(raw)
    if path.startswith("bodies.0."):
        _, _, law, key = path.split(".")
        raw["bodies"][0][law][key] = value
        return raw
    return edit(raw, path, value)


@pytest.mark.parametrize("path, constants, names", CONSTANT_CASES, ids=[c[0] for c in CONSTANT_CASES])
def test_the_scene_refuses_constants_outside_their_declared_range(path, constants, names):
    for name in names:
        c = constants[name]
        assert c.transform in ("log", "bounded", "linear")
        if c.transform == "log" and c.fit_range is not None:
            assert 0 < c.fit_range[0] < c.fit_range[1]
        for bad in outside(c.range):
            msg = refused(_edit_body(FULL, f"{path}.{name}", bad))
            key = path.replace("bodies.0", "bodies[0]")
            assert f"{key}.{name} = " in msg, msg
        if c.default is not None:
            assert c.range.problem(c.default) is None, name
        else:  # required: only per-body constants are (erosion's k, the acid's A)
            law = path.split(".")[2]
            raw = copy.deepcopy(FULL)
            del raw["bodies"][0][law][name]
            assert f"bodies[0].{law}.{name}: missing" in refused(raw)


def test_range_words_and_checks():
    r = settings.Range("float", low=0.0, high=1.0, low_open=True)
    assert r.text() == "a number in (0, 1]"
    assert r.problem(0.0) and r.problem(1.5) and r.problem(math.nan) and r.problem(True)
    assert r.problem(1.0) is None and r.problem(np.float32(0.5)) is None and r.problem(1) is None
    i = settings.Range("int", low=1, high=10)
    assert i.text() == "an integer in [1, 10]"
    assert i.problem(2.0) and i.problem(True) and i.problem(11) and i.problem(0)
    assert i.problem(np.int64(3)) is None
    assert settings.Range("int").high == settings.INT32_MAX
    assert settings.Range("float", low=0.0, low_open=True).text() == "positive"
    s = settings.Range("str", choices=("a", "b"))
    assert s.problem("c") == "must be one of 'a', 'b'" and s.problem("a") is None
    assert settings.Range("float", optional=True).problem(None) is None
    assert settings.Range("float").problem(None)
    with pytest.raises(TypeError, match="kind"):
        settings.setting(None)


def test_the_api_refuses_what_the_scene_refuses():
    """The bounds that guard the scene now guard a direct construction too (one place)."""
    with pytest.raises(
        ValueError, match=r"PressureConfig\.max_iterations must be an integer in \[1, 100000\]"
    ):
        PressureConfig(max_iterations=2**40)
    with pytest.raises(ValueError, match=r"BodySettings\.reinit_iterations"):
        B.BodySettings(capacity=1, shape=(8, 8), reinit_iterations=10**9)
    with pytest.raises(ValueError, match=r"BubbleConfig\.capacity"):
        bubbles.BubbleConfig(capacity=0)
    with pytest.raises(ValueError, match=r"Config\.cfl must be a number in \(0, 1\]"):
        je.Config(je.Grid((8, 8), 0.1), cfl=1.5)


def _doc_tables():
    """The key tables of docs/scenes.md: ``{key: default cell}`` per table."""
    import pathlib

    text = (pathlib.Path(__file__).parent.parent / "docs" / "scenes.md").read_text()
    tables, rows = [], {}
    for line in text.splitlines() + [""]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else None
        if cells and len(cells) >= 3 and cells[0].startswith("`") and cells[0].endswith("`"):
            rows[cells[0].strip("`")] = cells[2]
        elif rows and not line.startswith("|"):
            tables.append(rows)
            rows = {}
    return tables


def _toml_value(cell):
    import tomllib

    if not (cell.startswith("`") and cell.endswith("`")):
        return None
    try:
        return tomllib.loads(f"v = {cell.strip('`')}")["v"]
    except tomllib.TOMLDecodeError:
        return None


SECTIONS_DOCUMENTED = [
    ("fluid.pressure", sc.PRESSURE),
    ("fluid", sc.FLUID),
    ("time", sc.TIME),
    ("solids", sc.SOLIDS),
    ("erosion", sc.EROSION),
    ("bodies[i].erosion", sc.BODY_EROSION),
    ("sediment", sc.SEDIMENT),
    ("acid", sc.ACID),
    ("acid.reaction", sc.REACTION),
    ("bodies[i].acid", sc.BODY_ACID),
    ("bubbles", sc.BUBBLES),
    ("rigid", sc.RIGID),
    ("split", sc.SPLIT),
    ("boundaries.<side>", sc.SIDE),
    ("fields", sc.FIELD),
    ("output", sc.OUTPUT),
]


@pytest.mark.parametrize("section, spec", SECTIONS_DOCUMENTED, ids=[s for s, _ in SECTIONS_DOCUMENTED])
def test_the_scene_reference_shows_the_declared_defaults(section, spec):
    """docs/scenes.md's key tables give each key's default as the schema (and so the dataclass or
    the declared constant) has it: the reference cannot drift from the code."""
    tables = _doc_tables()
    doc = max(tables, key=lambda t: len(set(t) & set(spec)))
    missing = {k for k in spec if f"{section}.{k}" not in sc.SECTIONS} - set(doc)
    assert not missing, f"[{section}]: docs/scenes.md has no row for {sorted(missing)}"
    compared = 0
    for key, k in spec.items():
        want = k.default
        if want is None or want is sc._REQUIRED or isinstance(want, (tuple, list, dict)):
            continue
        got = _toml_value(doc[key])
        if got is None:
            continue  # a default described in words (derived from other keys)
        assert got == want, f"{section}.{key}: docs/scenes.md says {doc[key]}, the schema {want!r}"
        compared += 1
    assert compared, f"[{section}]: no default compared"
