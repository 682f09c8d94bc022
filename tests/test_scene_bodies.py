"""Scenes with solid bodies ([solids], [[bodies]]): parsing, shapes and densities against their
analytic values, one-line errors, and the outputs of a run (SVG contours, previews, meshes, mass
properties, resume).

The runs share two tiny scenes (a 2D and a 3D one), so the frame loop compiles twice per session.
"""

import copy
import dataclasses
import itertools
import json
import math
import os
import re
import xml.etree.ElementTree as ET

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.io
import trimesh

from jaxerode import bodies as B
from jaxerode import meshes, outputs, simulate, timestep
from jaxerode import scene as sc

H2 = 0.01  # body cells of the 2D scenes (local length)

BASE2 = {
    "scene": {"name": "bodies2d"},
    "grid": {"shape": [16, 16], "size": [1.0, 1.0]},
    "time": {"frames": 3, "frame_dt": 0.05},
    "fields": [{"name": "dye"}],
    "bodies": [
        {
            "name": "disc",
            "cells": [24, 20],
            "spacing": H2,
            "position": [0.3, 0.4],
            "rotation": 0.3,
            "shape": {"type": "sphere", "centre": [0.02, -0.01], "radius": 0.07},
        },
        {
            "name": "slab",
            "cells": [20, 20],
            "spacing": [H2, H2],
            "position": [0.7, 0.6],
            "shape": {"type": "box", "half_size": [0.06, 0.03], "rotation": 0.4, "centre": [0.01, 0.0]},
            "density": 2500.0,
        },
        {
            "name": "pill",
            "cells": [20, 16],
            "size": [0.2, 0.16],
            "position": [0.5, 0.8],
            "shape": {"type": "capsule", "a": [-0.04, 0.0], "b": [0.04, 0.02], "radius": 0.03},
        },
        {
            "name": "carved",
            "cells": [24, 24],
            "spacing": H2,
            "position": [0.5, 0.3],
            "shape": {
                "type": "difference",
                "shapes": [
                    {"type": "box", "half_size": [0.08, 0.06]},
                    {"type": "sphere", "centre": [0.08, 0.0], "radius": 0.04},
                ],
            },
        },
    ],
}


def edit(raw, path, value):
    """A copy of ``raw`` with the value at a dotted path replaced (``...`` deletes the key)."""
    raw = copy.deepcopy(raw)
    d = raw
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if k.isdigit() else d.setdefault(k, {})
    last = int(keys[-1]) if keys[-1].isdigit() else keys[-1]
    if value is ...:
        del d[last]
    else:
        d[last] = value
    return raw


def local_points(scene, slot, cells):
    b = scene.state.bodies
    o, h = np.asarray(b.origin[slot]), np.asarray(b.spacing[slot])
    axes = [o[a] + (np.arange(n) + 0.5) * h[a] for a, n in enumerate(cells)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def body_phi(scene, name):
    info = next(b for b in scene.bodies if b.name == name)
    phi = np.asarray(scene.state.bodies.phi[info.slot])
    return phi[tuple(slice(0, n) for n in info.cells)], local_points(scene, info.slot, info.cells), info


def rot2(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def box_sdf(q, half):
    d = np.abs(q) - half
    return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(-1), 0.0)


def segment_sdf(p, a, b, r):
    a, b = np.asarray(a), np.asarray(b)
    t = np.clip(((p - a) @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * (b - a), axis=-1) - r


# ---------------------------------------------------------------------------------------------
# Parsing and the initial level sets.


def test_several_2d_bodies_build_settings_stack_frames_and_analytic_phi():
    s = sc.parse_scene(BASE2, source="b.toml")
    cfg = s.config.bodies
    assert cfg.capacity == 4 and cfg.shape == (24, 24)  # the stack is the elementwise max of the cells
    assert not cfg.move_surfaces and cfg.scheme == "weno5" and cfg.rigid_motion
    assert [b.name for b in s.bodies] == ["disc", "slab", "pill", "carved"]
    assert [b.slot for b in s.bodies] == [0, 1, 2, 3]
    b = s.state.bodies
    assert np.all(np.asarray(b.active))
    np.testing.assert_allclose(b.frame.translation[0], [0.3, 0.4])
    np.testing.assert_allclose(b.frame.rotation[0], rot2(0.3), atol=1e-12)
    # the grid is centred on the local origin unless told otherwise
    np.testing.assert_allclose(b.origin[0], [-0.12, -0.10])
    np.testing.assert_allclose(b.spacing[2], [0.01, 0.01])

    phi, x, _ = body_phi(s, "disc")
    np.testing.assert_allclose(phi, np.linalg.norm(x - [0.02, -0.01], axis=-1) - 0.07, atol=1e-12)
    phi, x, _ = body_phi(s, "slab")
    q = (x - [0.01, 0.0]) @ rot2(0.4)  # R^T (x - c), row vectors
    np.testing.assert_allclose(phi, box_sdf(q, [0.06, 0.03]), atol=1e-12)
    phi, x, _ = body_phi(s, "pill")
    np.testing.assert_allclose(phi, segment_sdf(x, [-0.04, 0.0], [0.04, 0.02], 0.03), atol=1e-12)
    np.testing.assert_allclose(np.asarray(b.density[1])[:20, :20], 2500.0)
    np.testing.assert_allclose(np.asarray(b.density[0])[:24, :20], 1.0)  # the default


def test_csg_body_is_reinitialised_to_a_distance_with_its_surface_in_place():
    s = sc.parse_scene(BASE2)
    phi, x, _ = body_phi(s, "carved")
    exact = np.maximum(box_sdf(x, [0.08, 0.06]), -(np.linalg.norm(x - [0.08, 0.0], axis=-1) - 0.04))
    away = np.abs(exact) > 0.6 * H2
    assert np.all(np.sign(phi[away]) == np.sign(exact[away]))
    # Where the max() of the difference is already a distance (outside, near the flat faces) the
    # reinitialisation leaves it within a small fraction of a cell.
    flat = (np.abs(x[..., 0]) < 0.03) & (exact > 0) & (exact < 3 * H2)
    assert np.abs(phi[flat] - exact[flat]).max() < 0.1 * H2
    # and the corner of the difference (where max() underestimates the distance inside) is a
    # distance again: |grad phi| ~ 1 within the band
    g = np.hypot(*np.gradient(phi, H2))
    band = (np.abs(phi) < 4 * H2) & (np.abs(phi) > H2)
    assert np.median(np.abs(g[band] - 1.0)) < 0.05


def test_shape_scale_and_smooth_union_and_plane():
    raw = edit(BASE2, "bodies.0.shape", {"type": "sphere", "radius": 0.035, "scale": 2.0})
    phi, x, _ = body_phi(sc.parse_scene(raw), "disc")
    np.testing.assert_allclose(phi, np.linalg.norm(x, axis=-1) - 0.07, atol=1e-12)
    raw = edit(BASE2, "bodies.0.shape", {"type": "plane", "normal": [0.0, 2.0], "centre": [0.0, -0.02]})
    phi, x, _ = body_phi(sc.parse_scene(raw), "disc")
    np.testing.assert_allclose(phi, x[..., 1] + 0.02, atol=1e-12)
    blend = {
        "type": "smooth_union",
        "radius": 0.02,
        "shapes": [
            {"type": "sphere", "centre": [-0.04, 0.0], "radius": 0.04},
            {"type": "sphere", "centre": [0.04, 0.0], "radius": 0.04},
        ],
    }
    phi, x, _ = body_phi(sc.parse_scene(edit(BASE2, "bodies.0.shape", blend)), "disc")
    # the blend fills the waist between the two discs
    waist = np.argmin(np.linalg.norm(x - [0.0, 0.0], axis=-1))
    assert phi.ravel()[waist] < 0


def test_3d_primitives_and_a_mesh_file(tmp_path):
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    ball.export(tmp_path / "ball.obj")
    raw = {
        "grid": {"shape": [8, 8, 8], "size": [1.0, 1.0, 1.0]},
        "time": {"frames": 1, "frame_dt": 0.05},
        "bodies": [
            {
                "name": "ring",
                "cells": [16, 16, 8],
                "spacing": 0.025,
                "position": [0.5, 0.5, 0.5],
                "rotation": [0.0, 0.5, 0.0],
                "shape": {"type": "torus", "major_radius": 0.12, "minor_radius": 0.05},
            },
            {
                "name": "can",
                "cells": [12, 12, 12],
                "spacing": 0.025,
                "position": [0.3, 0.3, 0.3],
                "shape": {
                    "type": "cylinder",
                    "radius": 0.08,
                    "half_height": 0.1,
                    "rotation": [0.3, 0.0, 0.0],
                },
            },
            {
                "name": "ball",
                "cells": [12, 12, 12],
                "spacing": 0.025,
                "position": [0.7, 0.7, 0.7],
                "shape": {"type": "mesh", "file": "ball.obj", "scale": 1.2, "centre": [0.01, 0.0, 0.0]},
            },
        ],
    }
    path = tmp_path / "s3.toml"
    s = sc.parse_scene(raw, source=str(path), base_dir=tmp_path)
    assert s.config.bodies.shape == (16, 16, 12)
    phi, x, _ = body_phi(s, "ring")
    q = np.stack([np.hypot(x[..., 0], x[..., 1]) - 0.12, x[..., 2]], -1)
    np.testing.assert_allclose(phi, np.linalg.norm(q, axis=-1) - 0.05, atol=1e-12)
    phi, x, _ = body_phi(s, "can")
    r = np.asarray(sc._rotation_np([0.3, 0.0, 0.0], 3))
    q = x @ r
    d = np.stack([np.hypot(q[..., 0], q[..., 1]) - 0.08, np.abs(q[..., 2]) - 0.1], -1)
    exact = np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)
    np.testing.assert_allclose(phi, exact, atol=1e-12)
    phi, x, _ = body_phi(s, "ball")
    exact = np.linalg.norm(x - [0.01, 0.0, 0.0], axis=-1) - 0.12  # the icosphere, scaled and moved
    near = np.abs(exact) < 3 * 0.025
    assert np.abs(phi - exact)[near].max() < 0.002  # faceting of a 2562-vertex icosphere
    assert (
        s.fingerprint
        != sc.parse_scene(edit(raw, "bodies.2.shape.scale", 1.1), str(path), tmp_path).fingerprint
    )


# ---------------------------------------------------------------------------------------------
# Densities.


def density_of(raw, name="slab"):
    s = sc.parse_scene(raw)
    info = next(b for b in s.bodies if b.name == name)
    rho = np.asarray(s.state.bodies.density[info.slot])[tuple(slice(0, n) for n in info.cells)]
    return rho, local_points(s, info.slot, info.cells)


def test_density_strata_expression_and_file(tmp_path):
    strata = {"strata": {"axis": "y", "boundaries": [-0.05, 0.02], "densities": [3000.0, 2000.0, 1000.0]}}
    rho, x = density_of(edit(BASE2, "bodies.1.density", strata))
    y = x[..., 1]
    np.testing.assert_allclose(rho, np.where(y < -0.05, 3000.0, np.where(y < 0.02, 2000.0, 1000.0)))
    expr = {"expression": "2000 + 500 * y - 100 * sqrt(x**2 + y**2) + 10 * sin(pi * x)"}
    rho, x = density_of(edit(BASE2, "bodies.1.density", expr))
    x0, y0 = x[..., 0], x[..., 1]
    np.testing.assert_allclose(rho, 2000 + 500 * y0 - 100 * np.hypot(x0, y0) + 10 * np.sin(np.pi * x0))
    field = np.linspace(1.0, 2.0, 400).reshape(20, 20)
    np.save(tmp_path / "rho.npy", field)
    raw = edit(BASE2, "bodies.1.density", {"file": "rho.npy"})
    s = sc.parse_scene(raw, source=str(tmp_path / "s.toml"), base_dir=tmp_path)
    np.testing.assert_allclose(np.asarray(s.state.bodies.density[1])[:20, :20], field)
    np.save(tmp_path / "bad.npy", np.ones((8, 8)))
    raw = edit(BASE2, "bodies.1.density", {"file": "bad.npy"})
    with pytest.raises(
        sc.SceneError,
        match=r"^s\.toml: bodies\[1\]\.density\.file = \"bad\.npy\": '.*bad\.npy' holds an array of shape "
        r"\(8, 8\), the body's cells are \(20, 20\)$",
    ):
        sc.parse_scene(raw, source="s.toml", base_dir=tmp_path)


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("__import__('os')", r"the function '__import__' is not allowed"),
        ("x.real", r"Attribute 'x.real' is not allowed"),
        ("y if x else 2", r"IfExp .* is not allowed"),
        ("[1, 2][0]", r"Subscript .* is not allowed"),
        ("x < y", r"Compare 'x < y' is not allowed"),
        ("foo + 1", r"unknown name 'foo'"),
        ("z * 2", r"unknown name 'z' \(the scene is 2D\)"),
        ("sqrt(x, base=2)", r"keyword arguments is not allowed"),
        ("2000 +", r"is not a valid expression \(invalid syntax"),
        ("'abc'", r"the constant 'abc' is not allowed"),
        ("lambda: 1", r"Lambda .* is not allowed"),
        ("-1000 + 0 * x", r"gives negative densities \(down to -1000\)"),
        ("1 / (x - x)", r"gives NaN or infinite densities"),
        ("10.0 ** 10 ** 10", r"gives NaN or infinite densities"),
    ],
)
def test_density_expression_is_evaluated_safely(text, expect):
    raw = edit(BASE2, "bodies.1.density", {"expression": text})
    with pytest.raises(sc.SceneError) as e:
        sc.parse_scene(raw, source="s.toml")
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("s.toml: bodies[1].density.expression = ")
    assert re.search(expect, msg), msg


# ---------------------------------------------------------------------------------------------
# Errors: one line naming the file, the key path and the value.


BAD = [
    ("bodies.0.cells", [3, 8], r"bodies\[0\]\.cells\[0\] = 3: must be >= 4"),
    ("bodies.0.cells", [8, 8, 8], r"bodies\[0\]\.cells = \[8, 8, 8\]: must have 2 entries"),
    ("bodies.0.spacing", -0.01, r"bodies\[0\]\.spacing = -0\.01: must be positive"),
    ("bodies.0.spacing", ..., r"bodies\[0\]: needs spacing .* or size"),
    ("bodies.0.size", [0.2, 0.2], r"bodies\[0\]\.spacing = \[0\.01, 0\.01\]: give either bodies\[0\]\.size"),
    (
        "bodies.0.position",
        [5.0, 5.0],
        r"bodies\[0\]\.position = \[5\.0, 5\.0\]: the body's grid .* misses the fluid",
    ),
    (
        "bodies.0.position",
        [0.5, 0.5, 0.5],
        r"bodies\[0\]\.position = \[0\.5, 0\.5, 0\.5\]: must have 2 entries",
    ),
    (
        "bodies.0.rotation",
        [0.0, 0.0, 1.0],
        r"bodies\[0\]\.rotation = \[0\.0, 0\.0, 1\.0\]: must be a number in 2D",
    ),
    ("bodies.0.scale", 0.0, r"bodies\[0\]\.scale = 0\.0: must be positive"),
    ("bodies.0.sped", -0.1, r"bodies\[0\]\.sped = -0\.1: unknown key; did you mean 'speed'"),
    ("bodies.0.name", "two words", r"bodies\[0\]\.name = \"two words\": must be an identifier"),
    ("bodies.1.name", "disc", r"bodies\[1\]\.name = \"disc\": duplicate body name \(also bodies\[0\]\)"),
    ("bodies.0.shape", ..., r"bodies\[0\]\.shape: missing \(required\)"),
    ("bodies.0.shape", "sphere", r"bodies\[0\]\.shape = \"sphere\": must be a table"),
    ("bodies.0.shape.type", "torus", r"bodies\[0\]\.shape\.type = \"torus\": needs a 3D scene"),
    ("bodies.0.shape.type", "mesh", r"bodies\[0\]\.shape\.type = \"mesh\": needs a 3D scene"),
    (
        "bodies.0.shape.type",
        "sphear",
        r"bodies\[0\]\.shape\.type = \"sphear\": must be one of .*did you mean 'sphere'",
    ),
    ("bodies.0.shape.radus", 0.1, r"bodies\[0\]\.shape\.radus = 0\.1: unknown key; did you mean 'radius'\?"),
    (
        "bodies.0.shape.half_size",
        [0.1, 0.1],
        r"bodies\[0\]\.shape\.half_size = \[0\.1, 0\.1\]: does not apply to type = \"sphere\"",
    ),
    ("bodies.0.shape.radius", ..., r"bodies\[0\]\.shape\.radius: missing \(type = \"sphere\" needs radius\)"),
    ("bodies.0.shape.radius", -0.1, r"bodies\[0\]\.shape\.radius = -0\.1: must be positive"),
    ("bodies.0.shape.centre", [1.0, 1.0], r"bodies\[0\]\.shape: covers no cell of the body's grid"),
    (
        "bodies.3.shape.shapes",
        [{"type": "box", "half_size": [0.1, 0.1]}],
        r"bodies\[3\]\.shape\.shapes = .*needs at least 2 shapes",
    ),
    (
        "bodies.3.shape.shapes.1.type",
        "cube",
        r"bodies\[3\]\.shape\.shapes\[1\]\.type = \"cube\": must be one of",
    ),
    (
        "bodies.1.shape.normal",
        [0.0, 0.0],
        r"bodies\[1\]\.shape\.normal = \[0\.0, 0\.0\]: does not apply to type = \"box\"",
    ),
    ("bodies.1.density", -5.0, r"bodies\[1\]\.density = -5\.0: must be positive"),
    ("bodies.1.density", "dense", r"bodies\[1\]\.density = \"dense\": must be a number or a table"),
    (
        "bodies.1.density",
        {"file": "a.npy", "expression": "1"},
        r"bodies\[1\]\.density = .*: give exactly one of strata, file and expression \(got file and expression\)",
    ),
    (
        "bodies.1.density",
        {"file": "missing.npy"},
        r"bodies\[1\]\.density\.file = \"missing\.npy\": no such file",
    ),
    (
        "bodies.1.density",
        {"strata": {"boundaries": [0.0], "densities": [1.0]}},
        r"bodies\[1\]\.density\.strata\.densities = \[1\.0\]: needs one more entry",
    ),
    (
        "bodies.1.density",
        {"strata": {"boundaries": [0.1, 0.0], "densities": [1.0, 2.0, 3.0]}},
        r"bodies\[1\]\.density\.strata\.boundaries = \[0\.1, 0\.0\]: must increase",
    ),
    (
        "bodies.1.density",
        {"strata": {"axis": "z", "boundaries": [0.0], "densities": [1.0, 2.0]}},
        r"bodies\[1\]\.density\.strata\.axis = \"z\": is not an axis of the 2D scene",
    ),
    (
        "bodies.1.density",
        {"strata": {"boundaries": [0.0], "densities": [1.0, -2.0]}},
        r"bodies\[1\]\.density\.strata\.densities\[1\] = -2\.0: must be >= 0",
    ),
    ("solids.capacity", 0, r"solids\.capacity = 0: must be >= 1"),
    ("solids.capacity", 2, r"solids\.capacity = 2: must be at least the number of \[\[bodies\]\] \(4\)"),
    ("solids.scheme", "weno3", r"solids\.scheme = \"weno3\": must be one of \"weno5\", \"eno2\""),
    ("solids.cfl", 1.5, r"solids\.cfl = 1\.5: must be <= 1"),
    ("solids.mesh_format", "fbx", r"solids\.mesh_format = \"fbx\": must be one of \"obj\""),
    (
        "solids.mass_properties",
        "exact",
        r"solids\.mass_properties = \"exact\": must be one of \"smooth\", \"count\"",
    ),
    ("solids.reinit_evry", 5, r"solids\.reinit_evry = 5: unknown key; did you mean 'reinit_every'"),
]


@pytest.mark.parametrize(("path", "value", "expect"), BAD, ids=[f"{p}={v!r}" for p, v, _ in BAD])
def test_bad_bodies_are_reported_with_key_path_and_value(path, value, expect):
    with pytest.raises(sc.SceneError) as e:
        sc.parse_scene(edit(BASE2, path, value), source="s.toml")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("s.toml: ")
    assert re.search(expect, msg), msg


def test_more_bad_bodies():
    def fails(raw, expect):
        with pytest.raises(sc.SceneError, match=expect):
            sc.parse_scene(raw, source="s.toml")

    fails(
        edit(edit(BASE2, "bodies", []), "solids", {"cfl": 0.5}),
        r"^s\.toml: solids = .*: there are no \[\[bodies\]\]",
    )
    still = edit(BASE2, "solids", {"rigid_motion": False})
    fails(
        edit(still, "bodies.0.velocity", [0.1, 0.0]),
        r"bodies\[0\]\.velocity = \[0\.1, 0\.0\]: needs solids\.rigid_motion = true",
    )
    # a fixed step too long for a body's level set
    fast = edit(edit(BASE2, "bodies.0.speed", -2.0), "time.dt", 0.05)
    fails(
        fast,
        r"^s\.toml: time\.dt = 0\.05: body 'disc' \(bodies\[0\]\.speed = -2\) needs level-set CFL number "
        r".* = 5, over solids\.cfl = 0\.5",
    )
    s = sc.parse_scene(edit(BASE2, "bodies.0.speed", -0.1))
    assert s.config.bodies.move_surfaces
    np.testing.assert_allclose(s.params.body_speed, [-0.1, 0.0, 0.0, 0.0])
    assert "4 bodies (disc, slab, pill, carved)" in s.summary_line()
    assert "bodies" in s.output.fields


def test_mesh_errors_name_the_file_and_suggest_robust(tmp_path):
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    trimesh.Trimesh(box.vertices, box.faces[1:]).export(tmp_path / "open.obj")  # one triangle missing
    raw = {
        "grid": {"shape": [8, 8, 8], "size": [1.0, 1.0, 1.0]},
        "time": {"frames": 1, "frame_dt": 0.05},
        "bodies": [
            {
                "cells": [12, 12, 12],
                "spacing": 0.025,
                "position": [0.5, 0.5, 0.5],
                "shape": {"type": "mesh", "file": "open.obj"},
            }
        ],
    }
    src = str(tmp_path / "m.toml")
    with pytest.raises(
        sc.SceneError,
        match=r"m\.toml: bodies\[0\]\.shape\.file = \"open\.obj\": mesh .*open\.obj' is not watertight: "
        r"3 boundary edges.*set bodies\[0\]\.shape\.robust = true",
    ):
        sc.parse_scene(raw, source=src, base_dir=tmp_path)
    s = sc.parse_scene(edit(raw, "bodies.0.shape.robust", True), source=src, base_dir=tmp_path)
    assert s.bodies[0].name == "body0"
    phi = body_phi(s, "body0")[0]
    assert phi[6, 6, 6] < 0 < phi[0, 0, 0]  # the winding number closes the hole
    with pytest.raises(
        sc.SceneError, match=r"bodies\[0\]\.shape\.file = \"nope\.stl\": no such file \(.*nope\.stl\)$"
    ):
        sc.parse_scene(edit(raw, "bodies.0.shape.file", "nope.stl"), source=src, base_dir=tmp_path)


def test_builtin_body_scenes_load():
    names = sc.builtin_scenes()
    assert "dissolve" in names and "rock3d" in names
    s = sc.load_scene("dissolve")
    assert s.config.grid.ndim == 2 and [b.name for b in s.bodies] == ["block"]
    assert s.config.bodies.move_surfaces and float(s.params.body_speed[0]) < 0
    assert sc.builtin_description("rock3d").startswith("3D")


# ---------------------------------------------------------------------------------------------
# Runs.

RUN2 = {
    "scene": {"name": "dissolving"},
    "grid": {"shape": [16, 16], "size": [1.0, 1.0]},
    "time": {"frames": 3, "frame_dt": 0.05},
    "buoyancy": {"temperature_field": "temperature", "beta": 2.0},
    "fields": [
        {
            "name": "temperature",
            "sources": [{"shape": "sphere", "centre": [0.5, 0.2], "radius": 0.12, "rate": 5.0}],
        }
    ],
    "solids": {"reinit_every": 2},
    "bodies": [
        {
            "name": "lump",
            "cells": [16, 16],
            "spacing": 0.025,
            "position": [0.5, 0.6],
            "speed": -0.2,
            "density": {"expression": "1000 + 2000 * (y + 0.2)"},
            "shape": {
                "type": "difference",
                "shapes": [
                    {"type": "box", "half_size": [0.12, 0.1]},
                    {"type": "sphere", "centre": [0.12, 0.1], "radius": 0.08},
                ],
            },
        }
    ],
    "output": {"preview": "temperature", "preview_scale": 8},
}


@pytest.fixture(scope="module")
def run2d(tmp_path_factory):
    out = tmp_path_factory.mktemp("run2d")
    scene = sc.parse_scene(RUN2, source="run2d.toml")
    summary = simulate.run(scene, out, progress=False)
    return scene, out, summary


def test_2d_run_writes_svg_contours_previews_with_outlines_and_body_records(run2d):
    scene, out, summary = run2d
    assert sorted(os.listdir(out / "contours")) == [f"frame_{k:05d}.svg" for k in range(4)]
    svg = ET.parse(out / "contours" / "frame_00003.svg").getroot()
    paths = [e for e in svg.iter() if e.tag.endswith("path")]
    assert len(paths) == 1 and paths[0].get("d").startswith("M") and svg.get("viewBox") == "0 0 1 1"
    img = skimage.io.imread(out / "preview" / "frame_00003.png")
    assert img.shape == (128, 128, 3)
    outline = np.all(img == outputs.CONTOUR_COLOR, axis=-1)
    assert outline.sum() > 40
    # the outline pixels lie on the body's surface: sample the body's phi there
    rows, cols = np.nonzero(outline)
    pts = np.stack([(cols + 0.5) / 128, 1.0 - (rows + 0.5) / 128], -1)
    with np.load(out / "frames" / "frame_00003.npz") as f:
        host = jnp.asarray(f["bodies/lump/phi"])
        assert f["bodies/lump/phi"].shape == (16, 16) and f["bodies/lump/density"].shape == (16, 16)
        np.testing.assert_allclose(f["bodies/lump/translation"], [0.5, 0.6])
        assert "temperature" in f and "pressure" in f

    b = eqx.tree_at(lambda b: b.phi, scene.state.bodies, scene.state.bodies.phi.at[0].set(host))
    phi_at = np.asarray(B.sample(b, jnp.asarray(pts), "phi"))[0]
    assert np.abs(phi_at).max() < 1.5 / 128 + 1e-3  # within a pixel and a half
    # per-frame mass properties: the body shrinks at 0.2 m/s along its normal
    rec = [r["bodies"]["lump"] for r in summary["per_frame"]]
    vol = [r["volume"] for r in rec]
    assert all(b < a for a, b in itertools.pairwise(vol))
    assert all(0 < r["mass"] and len(r["centre"]) == 2 for r in rec)
    assert summary["per_frame"][1]["levelset_cfl"] > 0 and summary["bodies"][0]["name"] == "lump"
    # a disc's worth of perimeter times the distance: the loss over 0.15 s is close to P * 0.2 * 0.15
    perimeter = sum(
        np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1))
        for c in meshes.contours(*outputs.body_view(scene.state.bodies, 0)[:2])
    )
    assert vol[0] - vol[-1] == pytest.approx(perimeter * 0.2 * 0.15, rel=0.25)


def test_resume_with_bodies_reproduces_the_uninterrupted_run(run2d, tmp_path):
    scene, full, summary = run2d
    out = tmp_path / "resumed"
    simulate.run(scene, out, progress=False, frames=2)
    with np.load(out / "checkpoint.npz") as ck:
        assert {"bodies.phi", "bodies.frame.rotation", "bodies.active", "levelset_cfl"} <= set(ck.files)
    again = simulate.run(scene, out, progress=False, resume=True)
    assert again["resumed_from"] == 2 and again["total_steps"] == summary["total_steps"]
    a, b = again["per_frame"][3]["bodies"]["lump"], summary["per_frame"][3]["bodies"]["lump"]
    assert a["volume"] == pytest.approx(b["volume"], rel=1e-9) and a["centre"] == pytest.approx(b["centre"])
    with np.load(full / "frames" / "frame_00003.npz") as a, np.load(out / "frames" / "frame_00003.npz") as b:
        assert set(a.files) == set(b.files)
        for key in a.files:
            np.testing.assert_allclose(b[key], a[key], rtol=1e-6, atol=1e-9, err_msg=key)


def test_a_level_set_past_its_cfl_bound_stops_the_run_naming_the_speed(run2d, tmp_path, monkeypatch):
    scene, _, _ = run2d
    # a fixed dt whose level-set CFL number is far over the bound (the scene check is skipped:
    # this is the path of a Scene assembled by hand)
    monkeypatch.setattr(simulate, "check_fixed_dt", lambda *a, **k: None)
    fast = eqx.tree_at(lambda p: p.body_speed, scene.params, jnp.full_like(scene.params.body_speed, -3.0))
    bad = dataclasses.replace(scene, params=fast, dt=0.05)
    with pytest.raises(simulate.SimulationError) as e:
        simulate.run(bad, tmp_path, progress=False)
    assert e.value.field == "bodies" and e.value.step == 0
    msg = str(e.value)
    assert msg.startswith(
        "body 'lump' is moving its surface too fast at step 0 (frame 1): level-set CFL number"
    )
    assert "over solids.cfl = 0.5 with solids.max_substeps = 4 (bodies[0].speed = -3 at dt = 0.05)" in msg
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["status"] == "failed" and "bodies[0].speed" in s["error"]


def test_adaptive_substeps_keep_the_level_set_within_its_bound(run2d):
    scene, _, _ = run2d
    fast = eqx.tree_at(lambda p: p.body_speed, scene.params, jnp.full_like(scene.params.body_speed, -3.0))
    s = dataclasses.replace(scene, params=fast)
    rate = 3.0 * 2 / 0.025  # |speed| * sum(1/h)
    assert timestep.levelset_rates(s.config, s.params, s.state)[0] == pytest.approx(rate)
    assert timestep.substeps(s, 0.0) == math.ceil(0.05 * rate / (0.5 * 4))


RUN3 = {
    "scene": {"name": "ball3d"},
    "grid": {"shape": [8, 8, 8], "size": [1.0, 1.0, 1.0]},
    "time": {"frames": 2, "frame_dt": 0.05},
    "solids": {"mesh_format": "ply"},
    "bodies": [
        {
            "name": "ball",
            "cells": [16, 16, 16],
            "spacing": 0.04,
            "position": [0.5, 0.5, 0.5],
            "speed": -0.1,
            "density": 2.0,
            "shape": {"type": "sphere", "radius": 0.22},
        }
    ],
    "output": {"preview": "speed", "preview_scale": 8, "fields": ["bodies"]},
}


def test_3d_run_writes_meshes_whose_volume_tracks_the_mass_properties(tmp_path):
    summary = simulate.run(sc.parse_scene(RUN3, source="ball.toml"), tmp_path, progress=False)
    names = sorted(os.listdir(tmp_path / "meshes"))
    assert names == [f"ball_{k:05d}.ply" for k in range(3)]
    vols = []
    for k in range(3):
        mesh = trimesh.load(tmp_path / "meshes" / f"ball_{k:05d}.ply")
        assert mesh.is_watertight and mesh.volume > 0
        rec = summary["per_frame"][k]["bodies"]["ball"]
        assert mesh.volume == pytest.approx(rec["volume"], rel=0.03)
        assert rec["mass"] == pytest.approx(2.0 * rec["volume"])
        np.testing.assert_allclose(rec["centre"], [0.5, 0.5, 0.5], atol=1e-6)
        np.testing.assert_allclose(mesh.bounds.mean(0), [0.5, 0.5, 0.5], atol=0.01)  # world coordinates
        vols.append(mesh.volume)
    r = [(3 * v / (4 * math.pi)) ** (1 / 3) for v in vols]
    assert r[0] - r[2] == pytest.approx(0.1 * 0.1, rel=0.3)  # 0.1 m/s over 0.1 s
    with np.load(tmp_path / "frames" / "frame_00002.npz") as f:
        assert f["bodies/ball/phi"].shape == (16, 16, 16) and "pressure" not in f
    img = skimage.io.imread(tmp_path / "preview" / "frame_00002.png")
    assert np.all(img == outputs.CONTOUR_COLOR, axis=-1).sum() > 50  # the ball's silhouette


def test_a_frame_whose_level_set_needs_too_many_steps_stops_naming_the_body(run2d, tmp_path):
    scene, _, _ = run2d
    fast = eqx.tree_at(lambda p: p.body_speed, scene.params, jnp.full_like(scene.params.body_speed, -3.0))
    bad = dataclasses.replace(scene, params=fast, max_substeps=3)
    with pytest.raises(simulate.SimulationError) as e:
        simulate.run(bad, tmp_path, progress=False)
    assert e.value.field == "bodies"
    assert str(e.value).startswith(
        "body 'lump' moves its surface too fast at step 0 (frame 1): bodies[0].speed = -3 needs 6 steps per frame"
    )
