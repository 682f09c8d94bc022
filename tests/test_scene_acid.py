"""Scenes with strong acid ([acid], bodies[i].acid, paper 5.3) and bubbles ([bubbles], paper 7):
parsing into Config and Params, one-line errors naming key path and value, and a tiny 2D run
whose frames carry the bubbles and whose metal and gas keep the stoichiometric ratio."""

import copy
import json

import numpy as np
import pytest
import skimage.io

from jaxerode import scene as sc
from jaxerode import outputs, simulate

BASE = {
    "scene": {"name": "acid2d"},
    "grid": {"shape": [16, 24], "size": [0.5, 0.75]},
    "time": {"frames": 2, "frame_dt": 0.1, "dt": 0.02},
    "boundaries": {"y_upper": {"kind": "open"}},
    "fields": [
        {"name": "acid", "kappa": 1.0, "initial": 1.0},
        {"name": "gas", "diffuse": False},
        {"name": "temperature", "initial": 300.0},
    ],
    "acid": {
        "reaction": {
            "acid": "acid",
            "acid_per_metal": 2,
            "products": {"gas": 1},
            "temperature": "temperature",
        },
        "heat": 5.0,
        "heat_capacity": 2.0,
    },
    "bubbles": {
        "capacity": 1024,
        "gas_per_bubble": 1e-4,
        "births_per_step": 64,
        "seed": 3,
        "rise_speed": 0.5,
    },
    # reinitialisation moves a box's corners a little and that mass is not exchanged: off here
    "solids": {"reinit_every": 0},
    "bodies": [
        {
            "name": "metal",
            "cells": [16, 10],
            "spacing": 1 / 32,
            "position": [0.25, 0.12],
            "shape": {"type": "box", "half_size": [0.15, 0.06]},
            "density": 10.0,
            "acid": {"A": 0.5, "B": 0.0, "molar_mass": 2.0, "etch": 0.25},
        },
        {
            "name": "inert",
            "cells": [8, 8],
            "spacing": 1 / 32,
            "position": [0.25, 0.5],
            "shape": {"type": "sphere", "radius": 0.06},
        },
    ],
    "output": {"preview": "acid", "preview_scale": 4},
}


def edit(raw, path, value):
    """A copy of ``raw`` with the value at a dotted path replaced (``...`` deletes the key)."""
    raw = copy.deepcopy(raw)
    d = raw
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d.setdefault(k, {})
    if value is ...:
        del d[keys[-1]]
    else:
        d[keys[-1]] = value
    return raw


def test_acid_and_bubble_keys_parse_into_config_and_params():
    s = sc.parse_scene(BASE)
    r = s.config.acid.reaction
    assert (r.acid, r.acid_per_metal, r.products, r.temperature) == (
        "acid",
        2.0,
        (("gas", 1.0),),
        "temperature",
    )
    assert (s.config.acid.distance, s.config.acid.band) == (1.0, 3.0)
    p = s.params.acid
    np.testing.assert_allclose(p.A, [0.5, 0.0])  # the inert body: A = 0
    np.testing.assert_allclose(p.molar_mass, [2.0, 1.0])
    np.testing.assert_allclose(p.etch, [0.25, 0.0])
    assert s.config.acid.etch_width == 1.5
    assert "acid (metal), bubbles" in s.summary_line()
    assert (float(p.heat), float(p.heat_capacity)) == (5.0, 2.0)
    b = s.config.bubbles
    assert (b.gas, b.capacity, b.gas_per_bubble, b.births_per_step, b.seed) == ("gas", 1024, 1e-4, 64, 3)
    assert float(s.params.bubble_rise_speed) == 0.5
    assert s.state.bubbles.x.shape == (1024, 2)
    # a fixed temperature: reaction.temperature = false (or omitted) and acid.temperature
    fixed = edit(edit(BASE, "acid.reaction.temperature", False), "acid.temperature", 350.0)
    s = sc.parse_scene(fixed)
    assert s.config.acid.reaction.temperature is None and float(s.params.acid.temperature) == 350.0
    s = sc.parse_scene(edit(BASE, "acid.reaction.temperature", ...))
    assert s.config.acid.reaction.temperature is None and float(s.params.acid.temperature) == 300.0
    # defaults: the reaction table may be left out (acid + 2 -> gas), bubbles are optional
    s = sc.parse_scene(edit(edit(BASE, "acid", {}), "bubbles", ...))
    assert s.config.acid.reaction.acid_per_metal == 2.0 and s.config.bubbles is None
    assert s.state.bubbles is None


@pytest.mark.parametrize(
    "path, value, match",
    [
        ("acid.reaction.acid", "hcl", r"acid\.reaction\.acid = \"hcl\": names no field"),
        ("acid.reaction.products", {"h2": 1}, r"acid\.reaction\.products\.h2 = \"h2\": names no field"),
        ("acid.reaction.products", {"gas": -1}, r"acid\.reaction\.products\.gas = -1\.0: must be positive"),
        ("acid.reaction.products", {}, r"acid\.reaction\.products = \{  \}: must name at least one"),
        ("acid.reaction.temperature", "temp", r"acid\.reaction\.temperature = \"temp\": names no field.*"),
        (
            "acid.reaction.temperature",
            True,
            r"acid\.reaction\.temperature = true: must be a field name or false",
        ),
        ("acid.reaction.acid_per_metal", 0, r"acid\.reaction\.acid_per_metal = 0\.0: must be positive"),
        ("acid.heat_capacity", -1.0, r"acid\.heat_capacity = -1\.0: must be positive"),
        ("acid.temperature", 320.0, r"acid\.temperature = 320\.0: only applies to a fixed temperature"),
        ("acid.rate", 1.0, r"acid\.rate = 1\.0: unknown key"),
        ("bodies.0.acid.A", -0.5, r"bodies\[0\]\.acid\.A = -0\.5: must be >= 0"),
        ("bodies.0.acid.molar_mass", 0.0, r"bodies\[0\]\.acid\.molar_mass = 0\.0: must be positive"),
        ("bodies.0.acid.B", ..., None),  # B defaults to 0: valid
        ("bodies.0.acid.etch", 0.6, r"bodies\[0\]\.acid\.etch = 0\.6: must be <= 0\.5"),
        ("acid.etch_width", 0, r"acid\.etch_width = 0\.0: must be positive"),
        ("bubbles.gas", "acid", r"bubbles\.gas = \"acid\": is not a product of the reaction"),
        ("bubbles.capacity", 0, r"bubbles\.capacity = 0: must be >= 1"),
        ("bubbles.gas_per_bubble", -1e-4, r"bubbles\.gas_per_bubble = -0\.0001: must be positive"),
        ("bubbles.rise_speed", -1, r"bubbles\.rise_speed = -1\.0: must be >= 0"),
    ],
)
def test_acid_errors_name_the_key_and_value(path, value, match):
    raw = edit(BASE, path, value)
    if match is None:
        sc.parse_scene(raw)
        return
    with pytest.raises(sc.SceneError, match=match):
        sc.parse_scene(raw, source="acid.toml")


def test_acid_section_errors():
    no_acid = edit(BASE, "acid", ...)
    with pytest.raises(sc.SceneError, match=r"bodies\[0\]\.acid = \{ A = 0\.5.*needs an \[acid\] section"):
        sc.parse_scene(no_acid)
    with pytest.raises(sc.SceneError, match=r"bubbles = \{ capacity = 1024.*needs an \[acid\] section"):
        sc.parse_scene(edit(no_acid, "bodies.0.acid", ...))
    with pytest.raises(sc.SceneError, match=r"acid = \{ reaction = .*no body reacts"):
        sc.parse_scene(edit(BASE, "bodies.0.acid", ...))
    with pytest.raises(sc.SceneError, match=r"acid = .*there are no \[\[bodies\]\]"):
        sc.parse_scene(edit(edit(BASE, "bodies", []), "solids", ...))


def test_tiny_acid_scene_writes_bubbles_and_keeps_the_stoichiometry(tmp_path):
    """Two frames through simulate.run: the frames hold the live bubbles, the previews draw them,
    the summary counts them; the metal body loses mass M per mole, the gas gains one mole per mole
    of metal and the acid loses two, within a few percent; the inert body keeps its mass."""
    s = sc.parse_scene(BASE)
    summary = simulate.run(s, tmp_path, progress=False)
    assert summary["status"] == "complete"
    first, last = summary["per_frame"][0], summary["per_frame"][-1]
    moles = (first["bodies"]["metal"]["mass"] - last["bodies"]["metal"]["mass"]) / 2.0
    assert moles > 1e-3
    gas = last["integrals"]["gas"] - first["integrals"]["gas"]
    acid = first["integrals"]["acid"] - last["integrals"]["acid"]
    assert gas == pytest.approx(moles, rel=0.03)
    assert acid == pytest.approx(2.0 * moles, rel=0.03)
    heat = last["integrals"]["temperature"] - first["integrals"]["temperature"]
    assert heat == pytest.approx(5.0 / 2.0 * gas, rel=1e-3)
    assert last["bodies"]["inert"]["mass"] == pytest.approx(first["bodies"]["inert"]["mass"], rel=1e-9)
    # bubbles: one per 1e-4 moles of gas, the live ones in the frame file
    bub = last["bubbles"]
    assert bub["born"] == pytest.approx(gas / 1e-4, abs=2) and bub["dropped"] == 0
    assert 0 < bub["alive"] <= bub["born"]
    with np.load(tmp_path / "frames" / "frame_00002.npz") as f:
        x = f["bubbles/x"]
        assert x.shape == (bub["alive"], 2) and f["bubbles/age"].shape == (bub["alive"],)
        assert np.all((x >= 0) & (x <= [0.5, 0.75]))  # in the domain
    with np.load(tmp_path / "frames" / "frame_00000.npz") as f:
        assert f["bubbles/x"].shape == (0, 2)
    img = skimage.io.imread(tmp_path / "preview" / "frame_00002.png")
    assert np.sum(np.all(img[..., :3] == outputs.BUBBLE_COLOR, axis=-1)) >= 4
    assert json.loads((tmp_path / "summary.json").read_text())["per_frame"][-1]["bubbles"] == bub
