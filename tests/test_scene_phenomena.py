"""Scenes with erosion and sedimentation ([erosion], bodies[i].erosion, [sediment], ground bodies):
what the keys build (ErosionConfig/SedimentConfig and their Params), the critical shear-stress
maps (number, expression, file, image, protect regions), one-line errors naming the key path and
value, the settling speed in the step bound, and a tiny 2D run whose body loses the mass the
suspension gains.

The runs share one tiny scene (one Config), so the frame loop compiles once per session.
"""

import copy
import dataclasses
import json
import math
import pathlib

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.io

from jaxerode import _cli as cli, outputs, simulate, timestep
from jaxerode import scene as sc
from jaxerode._phenomena import sediment as sediment_law

HB = 0.025  # body cells (local length)
CELLS = [24, 16]

# A 2D channel (inflow on the left, open on the right) with a block on the floor that erodes,
# its lower part protected, and a bed downstream that catches what settles.
FLUME = {
    "scene": {"name": "flume_tiny"},
    "grid": {"shape": [32, 16], "size": [2.0, 1.0]},
    "time": {"frames": 2, "frame_dt": 0.1},
    "boundaries": {"x_lower": {"kind": "inflow", "speed": 1.0}, "x_upper": "open"},
    # a little diffusion: the eroded mass enters as a sheet one cell thin, which the (non-conservative)
    # semi-Lagrangian advection would otherwise gain or lose a few percent of
    "fields": [{"name": "sediment", "kappa": 1e-2}, {"name": "dye"}],
    "erosion": {"shear": "full", "distance": 1.5, "band": 2.5, "smooth": 0.1},
    "sediment": {
        "hindered": "richardson_zaki",
        "radius": 2e-4,
        "particle_density": 2500.0,
        "fluid_density": 1000.0,
        "viscosity": 2e-3,
        "c_max": 0.6,
        "n": 4.5,
        "exchange": True,
        "distance": 1.25,
    },
    "bodies": [
        {
            "name": "block",
            "cells": CELLS,
            "spacing": HB,
            "position": [0.8, 0.1],
            "shape": {"type": "box", "half_size": [0.15, 0.1]},
            "density": 2.0,
            "erosion": {
                "k": 0.02,
                "K": 1.5,
                "m": 0.6,
                "a": 1.2,
                "tau_c": 1.0,
                "protect": [{"type": "box", "centre": [0.0, -0.1], "half_size": [0.3, 0.05]}],
            },
        },
        {
            "name": "bed",
            "cells": [16, 8],
            "spacing": 0.05,
            "position": [1.6, 0.0],
            "shape": {"type": "box", "half_size": [0.4, 0.05]},
            "density": 3.0,
            "ground": True,
        },
    ],
}


def edit(raw, path, value):
    """A copy of ``raw`` with the value at a dotted path (list indices as numbers) replaced;
    ``...`` deletes the key."""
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


def error(raw, source="f.toml", base_dir=None) -> str:
    with pytest.raises(sc.SceneError) as e:
        sc.parse_scene(raw, source=source, base_dir=base_dir)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{source}: ")
    return msg


def centres(cells=CELLS, h=HB):
    """Local cell centres of a body grid centred on its origin (the default origin)."""
    axes = [(np.arange(n) + 0.5) * h - 0.5 * n * h for n in cells]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def tau_map(raw, slot=0, base_dir=None):
    s = sc.parse_scene(raw, source="f.toml", base_dir=base_dir)
    return np.asarray(s.params.erosion.tau_c[slot])[: CELLS[0], : CELLS[1]]


def test_erosion_and_sediment_keys_build_config_and_params():
    s = sc.parse_scene(edit(FLUME, "solids", {"capacity": 3}), source="f.toml")
    cfg, p = s.config, s.params
    assert cfg.erosion == sc.erosion_law.ErosionConfig(shear="full", distance=1.5, band=2.5, smooth=0.1)
    assert cfg.sediment == sc.sediment_law.SedimentConfig(
        field="sediment", hindered="richardson_zaki", ground=(1,), exchange=True, distance=1.25
    )
    assert cfg.moves_surfaces and not cfg.bodies.move_surfaces  # the phenomena move them, not a speed
    metres = edit(edit(FLUME, "erosion.distance", ...), "erosion.distance_m", 0.02)
    assert sc.parse_scene(metres, source="f.toml").config.erosion.distance_m == 0.02
    e = p.erosion
    # the block erodes; the bed and the spare slot have k = 0 (and the defaults of the others)
    np.testing.assert_allclose(e.k, [0.02, 0.0, 0.0])
    np.testing.assert_allclose(e.K, [1.5, 1.0, 1.0])
    np.testing.assert_allclose(e.m, [0.6, 0.5, 0.5])
    np.testing.assert_allclose(e.a, [1.2, 1.0, 1.0])
    assert e.tau_c.shape == (3, 24, 16)  # the stack's shape: the largest cells per axis
    sp = p.sediment
    got = {k: float(getattr(sp, k)) for k in ("radius", "particle_density", "fluid_density", "viscosity")}
    assert got == {"radius": 2e-4, "particle_density": 2500.0, "fluid_density": 1000.0, "viscosity": 2e-3}
    assert float(sp.c_max) == 0.6 and float(sp.n) == 4.5
    assert [(b.name, b.erodes, b.ground) for b in s.bodies] == [("block", True, False), ("bed", False, True)]
    line = s.summary_line()
    assert "erosion (block)" in line and "sediment in 'sediment' (ground: bed)" in line


def test_defaults_and_ground_by_name():
    raw = edit(FLUME, "erosion", ...)
    raw = edit(raw, "sediment", {"ground": ["block"]})
    raw = edit(raw, "bodies.0.erosion", {"k": 0.5})
    s = sc.parse_scene(raw, source="f.toml")
    assert s.config.erosion == sc.erosion_law.ErosionConfig()  # an erosion table alone turns it on
    assert s.config.sediment == sc.sediment_law.SedimentConfig(ground=(0, 1))  # by name and by flag
    e, sp = s.params.erosion, s.params.sediment
    assert float(e.K[0]) == 1.0 and float(e.m[0]) == 0.5 and float(e.a[0]) == 1.0
    np.testing.assert_array_equal(np.asarray(e.tau_c[0]), 0.0)
    assert float(sp.radius) == 1e-4 and float(sp.particle_density) == 2650.0
    assert float(sp.fluid_density) == 1000.0 and float(sp.viscosity) == 1e-3
    assert float(sp.c_max) == 0.7 and float(sp.n) == 5.0
    # without [sediment] and ground flags there is none; without erosion tables no erosion
    plain = edit(edit(edit(raw, "sediment", ...), "bodies.1.ground", ...), "bodies.0.erosion", ...)
    s = sc.parse_scene(plain, source="f.toml")
    assert s.config.erosion is None and s.config.sediment is None and s.params.erosion is None


def test_tau_c_number_expression_and_protect_regions():
    raw = edit(FLUME, "bodies.0.erosion.protect", ...)
    np.testing.assert_array_equal(tau_map(raw), 1.0)
    x = centres()
    expr = edit(raw, "bodies.0.erosion.tau_c", {"expression": "2 + 10 * maximum(y, 0) + x**2"})
    np.testing.assert_allclose(tau_map(expr), 2 + 10 * np.maximum(x[..., 1], 0) + x[..., 0] ** 2, rtol=1e-6)
    # protect: 1e30 at the cells whose centres lie inside the shapes (body-local), the map elsewhere
    shapes = [
        {"type": "box", "centre": [0.0, -0.15], "half_size": [0.3, 0.06]},
        {"type": "sphere", "centre": [0.2, 0.1], "radius": 0.07},
    ]
    tau = tau_map(edit(expr, "bodies.0.erosion.protect", shapes))
    inside = (np.abs(x[..., 1] + 0.15) < 0.06) | (np.linalg.norm(x - [0.2, 0.1], axis=-1) < 0.07)
    assert 20 < inside.sum() < inside.size // 2
    np.testing.assert_array_equal(tau[inside], sc.PROTECTED_TAU_C)
    np.testing.assert_allclose(tau[~inside], (2 + 10 * np.maximum(x[..., 1], 0) + x[..., 0] ** 2)[~inside])


def test_tau_c_from_npy_npz_and_png(tmp_path):
    rng = np.random.default_rng(0)
    m = rng.uniform(0.5, 3.0, CELLS)
    np.save(tmp_path / "tau.npy", m)
    np.savez(tmp_path / "tau.npz", tau_c=2 * m, other=m)
    raw = edit(FLUME, "bodies.0.erosion.protect", ...)
    np.testing.assert_allclose(
        tau_map(edit(raw, "bodies.0.erosion.tau_c", {"file": "tau.npy"}), base_dir=tmp_path), m
    )
    np.testing.assert_allclose(
        tau_map(edit(raw, "bodies.0.erosion.tau_c", {"file": "tau.npz"}), base_dir=tmp_path), 2 * m
    )
    # an image: columns along x (left to right), rows along y (top row = largest y), black -> low,
    # white -> high. A 24 x 16 picture on the 24 x 16 body grid lands one pixel per cell.
    img = np.zeros((16, 24), np.uint8)
    img[:8] = 255  # the top half is white
    img[:, :4] = 0  # and the four left columns black
    skimage.io.imsave(tmp_path / "map.png", img, check_contrast=False)
    spec = {"image": "map.png", "low": 1.0, "high": 5.0}
    tau = tau_map(edit(raw, "bodies.0.erosion.tau_c", spec), base_dir=tmp_path)
    expect = np.where((np.arange(24)[:, None] >= 4) & (np.arange(16)[None, :] >= 8), 5.0, 1.0)
    np.testing.assert_allclose(tau, expect)
    # a 16-bit ramp over the swapped axes (columns along y), resampled bilinearly
    ramp = np.tile(np.linspace(0, 65535, 5).round().astype(np.uint16), (3, 1))
    skimage.io.imsave(tmp_path / "ramp.png", ramp, check_contrast=False)
    spec = {"image": "ramp.png", "axes": ["y", "x"], "low": 0.0, "high": 4.0}
    tau = tau_map(edit(raw, "bodies.0.erosion.tau_c", spec), base_dir=tmp_path)
    fy = (np.arange(16) + 0.5) / 16  # pixel coordinate 5 * fy - 0.5, clamped at the ends
    np.testing.assert_allclose(tau[0], 4.0 * np.clip(5 * fy - 0.5, 0, 4) / 4, atol=1e-4)
    assert np.ptp(tau, axis=0).max() < 1e-9  # nothing varies along x
    # the map's files are part of the fingerprint
    a = sc.parse_scene(edit(raw, "bodies.0.erosion.tau_c", spec), source="f.toml", base_dir=tmp_path)
    skimage.io.imsave(tmp_path / "ramp.png", ramp[:, ::-1], check_contrast=False)
    b = sc.parse_scene(edit(raw, "bodies.0.erosion.tau_c", spec), source="f.toml", base_dir=tmp_path)
    assert a.fingerprint != b.fingerprint


BAD = [
    ("erosion.sheer", "full", "f.toml: erosion.sheer = \"full\": unknown key; did you mean 'shear'?"),
    ("erosion.shear", "normal", 'erosion.shear = "normal": must be one of "tangential", "full"'),
    ("erosion.distance", 0, "erosion.distance = 0.0: must be positive"),
    (
        "erosion.distance_m",
        0.02,
        "erosion.distance_m = 0.02: and erosion.distance = 1.5 both set the sampling distance: give one",
    ),
    ("sediment.distance_m", -1, "sediment.distance_m = -1.0: must be positive"),
    ("erosion.smooth", -1.0, "erosion.smooth = -1.0: must be >= 0"),
    ("bodies.0.erosion.kk", 1.0, "bodies[0].erosion.kk = 1.0: unknown key; did you mean 'k'?"),
    ("bodies.0.erosion.k", ..., "bodies[0].erosion.k: missing (required)"),
    ("bodies.0.erosion.k", -0.1, "bodies[0].erosion.k = -0.1: must be >= 0"),
    ("bodies.0.erosion.m", 0, "bodies[0].erosion.m = 0.0: must be positive"),
    ("bodies.0.erosion.tau_c", -1, "bodies[0].erosion.tau_c = -1.0: must be >= 0"),
    ("bodies.0.erosion.tau_c", "high", 'bodies[0].erosion.tau_c = "high": must be a number or a table'),
    (
        "bodies.0.erosion.tau_c",
        {"expression": "1", "file": "a.npy"},
        (
            'bodies[0].erosion.tau_c = { expression = "1", file = "a.npy" }: give exactly one of '
            "expression, file and image (got expression and file)"
        ),
    ),
    (
        "bodies.0.erosion.tau_c",
        {"expression": "1", "low": 0},
        "bodies[0].erosion.tau_c.low = 0: only applies to an image map",
    ),
    (
        "bodies.0.erosion.tau_c",
        {"expression": "1 + w"},
        "bodies[0].erosion.tau_c.expression = \"1 + w\": unknown name 'w'",
    ),
    (
        "bodies.0.erosion.tau_c",
        {"expression": "y - 1"},
        'bodies[0].erosion.tau_c.expression = "y - 1": gives negative critical stresses',
    ),
    (
        "bodies.0.erosion.tau_c",
        {"expression": "__import__('os')"},
        "bodies[0].erosion.tau_c.expression = \"__import__('os')\": the function '__import__' is not allowed",
    ),
    (
        "bodies.0.erosion.tau_c",
        {"file": "nope.npy"},
        'bodies[0].erosion.tau_c.file = "nope.npy": no such file',
    ),
    (
        "bodies.0.erosion.tau_c",
        {"file": "map.png"},
        (
            'bodies[0].erosion.tau_c.file = "map.png": must be a .npy or .npz file, got extension '
            "'.png' (for a picture use bodies[0].erosion.tau_c = { image = ... })"
        ),
    ),
    (
        "bodies.0.erosion.protect",
        [{"type": "sphere", "centre": [3.0, 0.0], "radius": 0.1}],
        "bodies[0].erosion.protect[0]: covers no cell of the body's grid",
    ),
    (
        "bodies.0.erosion.protect",
        [{"type": "sphere", "radius": -0.1}],
        "bodies[0].erosion.protect[0].radius = -0.1: must be positive",
    ),
    ("bodies.0.erosion.protect", {"type": "box"}, 'bodies[0].erosion.protect = { type = "box" }: must be'),
    ("bodies.1.ground", 1, "bodies[1].ground = 1: must be true or false, got an integer"),
    ("sediment.field", "sand", 'sediment.field = "sand": names no field'),
    ("sediment.radius", -1e-4, "sediment.radius = -0.0001: must be positive"),
    ("sediment.viscosity", 0.0, "sediment.viscosity = 0.0: must be positive"),
    ("sediment.c_max", 1.5, "sediment.c_max = 1.5: must be <= 1"),
    (
        "sediment.hindered",
        "stokes",
        'sediment.hindered = "stokes": must be one of "paper", "richardson_zaki"',
    ),
    (
        "sediment.particle_density",
        900.0,
        "sediment.particle_density = 900.0: must be > sediment.fluid_density = 1000 (particles that settle)",
    ),
    (
        "sediment.ground",
        ["bedd"],
        "sediment.ground[0] = \"bedd\": no such body; did you mean 'bed'? (bodies: block, bed)",
    ),
    ("sediment.raduis", 1e-4, "sediment.raduis = 0.0001: unknown key; did you mean 'radius'?"),
]


@pytest.mark.parametrize("path, value, expect", BAD, ids=[f"{p}={v!r}"[:40] for p, v, _ in BAD])
def test_bad_keys_name_the_key_path_and_value(path, value, expect, tmp_path):
    skimage.io.imsave(tmp_path / "map.png", np.zeros((4, 4), np.uint8), check_contrast=False)
    msg = error(edit(FLUME, path, value), base_dir=tmp_path)
    assert expect in msg, msg


def test_more_bad_phenomena(tmp_path):
    # ground without [sediment]; [erosion] without bodies or without an eroding body
    msg = error(edit(FLUME, "sediment", ...))
    assert "bodies[1].ground = true: needs a [sediment] section" in msg
    no_bodies = {k: v for k, v in FLUME.items() if k not in ("bodies", "sediment")}
    assert "erosion = { shear = " in error(no_bodies) and "there are no [[bodies]] to erode" in error(
        no_bodies
    )
    assert "no body erodes" in error(edit(FLUME, "bodies.0.erosion", ...))
    fieldless = edit(edit(FLUME, "fields", []), "sediment.ground", [])
    assert 'sediment.field = "sediment": names no field' in error(fieldless)
    ghost = edit(edit(no_bodies, "erosion", ...), "sediment", {"ground": ["bed"]})
    assert 'sediment.ground[0] = "bed": no such body (bodies: none' in error(ghost)
    # images of the wrong kind
    skimage.io.imsave(tmp_path / "rgb.png", np.zeros((4, 4, 3), np.uint8), check_contrast=False)
    (tmp_path / "fake.png").write_bytes(b"GIF89a not a png")
    np.save(tmp_path / "small.npy", np.ones((3, 3)))
    np.save(tmp_path / "bad.npy", np.full(CELLS, -1.0))
    cases = [
        (
            {"image": "rgb.png", "low": 0, "high": 1},
            "is a RGB image (3 channels); a tau_c map must be a grayscale PNG",
        ),
        ({"image": "fake.png", "low": 0, "high": 1}, "is not a PNG file"),
        ({"image": "small.npy", "low": 0, "high": 1}, "must be a PNG file (.png), got extension '.npy'"),
        (
            {"image": "rgb.png", "low": 0},
            "bodies[0].erosion.tau_c.high: missing (an image map needs low and high",
        ),
        (
            {"image": "rgb.png", "axes": ["x", "z"], "low": 0, "high": 1},
            'tau_c.axes[1] = "z": is not an axis of the 2D',
        ),
        ({"image": "rgb.png", "axes": ["y", "y"], "low": 0, "high": 1}, "must name two different axes"),
        ({"file": "small.npy"}, "holds an array of shape (3, 3), the body's cells are (24, 16)"),
        ({"file": "bad.npy"}, 'tau_c.file = "bad.npy": gives negative critical stresses (down to -1)'),
    ]
    for spec, expect in cases:
        msg = error(edit(FLUME, "bodies.0.erosion.tau_c", spec), base_dir=tmp_path)
        assert expect in msg, msg


def test_settling_speed_joins_the_step_bound():
    """The Stokes speed (2/9) r^2 (rho_s - rho_f) g / mu enters the fluid's speed bound, and a fixed
    dt that is too long for it is rejected naming time.dt."""
    raw = edit(FLUME, "sediment.radius", 1e-3)  # Stokes speed (2/9) 1e-6 * 1500 * 9.81 / 2e-3 = 1.635 m/s
    s = sc.parse_scene(raw, source="f.toml")
    stokes = 2 / 9 * 1e-6 * 1500 * 9.81 / 2e-3
    assert timestep.settling_bound(s.config, s.params) == pytest.approx(stokes, rel=1e-6)
    assert timestep.speed_bound(s.config, s.state) == pytest.approx(1.0)  # the inflow alone
    assert timestep.speed_bound(s.config, s.state, s.params) == pytest.approx(stokes, rel=1e-6)
    h = 1 / 16
    assert timestep.substeps(s, timestep.speed_bound(s.config, s.state, s.params)) == math.ceil(
        0.1 * stokes / (0.9 * h)
    )
    msg = error(edit(raw, "time.dt", 0.05))
    assert "time.dt = 0.05: CFL number dt * 1.635 (max speed)" in msg


def test_sediment_fluxes_through_inflow_and_open_sides():
    raw = edit(FLUME, "boundaries.x_lower.values", {"sediment": 3.0, "dye": 1.0})
    s = sc.parse_scene(raw, source="f.toml")
    host = s.state
    into, out = sediment_law.boundary_fluxes(host, s.config, s.params)
    assert into == pytest.approx(3.0 * 1.0 * 1.0)  # value * speed * the side's height
    assert out == pytest.approx(0.0)
    # a uniform suspension leaving through the open side at 0.5 m/s
    u = tuple(jnp.full_like(c, 0.5) if a == 0 else c for a, c in enumerate(host.u))
    moved = eqx.tree_at(
        lambda st: (st.u, st.scalars), host, (u, {**host.scalars, "sediment": host.scalars["sediment"] + 2.0})
    )
    into, out = sediment_law.boundary_fluxes(moved, s.config, s.params)
    assert into == pytest.approx(3.0 * 0.5) and out == pytest.approx(2.0 * 0.5)


@pytest.fixture(scope="module")
def flume_run(tmp_path_factory):
    """The tiny flume run twice through the CLI (in-process: one compilation)."""
    d = tmp_path_factory.mktemp("flume")
    path = d / "flume.toml"
    path.write_text(toml(FLUME))
    out = d / "out"
    assert cli.main(["run", str(path), "--out", str(out), "--quiet"]) == 0
    return sc.load_scene(path), out, json.loads((out / "summary.json").read_text())


def toml(raw) -> str:
    """A small TOML writer for the scene dicts here (tables, arrays of tables, inline tables)."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = []
    for name, section in raw.items():
        if isinstance(section, list):
            for entry in section:
                lines.append(f"[[{name}]]")
                lines += [f"{k} = {value(v)}" for k, v in entry.items()]
        else:
            lines.append(f"[{name}]")
            lines += [f"{k} = {value(v)}" for k, v in section.items()]
    return "\n".join(lines) + "\n"


def test_eroded_mass_goes_into_suspension(flume_run):
    """Two frames of the tiny flume: the block's (smoothed) mass falls and the suspended mass rises
    by the same amount within 3% (the exchange is exact; what is left is the advection's drift), the
    bed has not been reached yet, the protected base stays put."""
    _, out, summary = flume_run
    assert summary["status"] == "complete"
    rec = summary["per_frame"]
    vol = [r["bodies"]["block"]["volume"] for r in rec]
    assert vol[0] > vol[1] > vol[2] and vol[0] - vol[2] > 0.03 * vol[0]
    lost = rec[0]["bodies"]["block"]["mass"] - rec[2]["bodies"]["block"]["mass"]
    sed = rec[2]["sediment"]
    gained = sed["suspended_mass"] - rec[0]["sediment"]["suspended_mass"]
    assert gained == pytest.approx(lost, rel=0.03)
    assert sed["suspended_mass"] == pytest.approx(rec[2]["integrals"]["sediment"])
    assert sed["ground_mass"] == pytest.approx(rec[0]["sediment"]["ground_mass"], rel=1e-3)
    assert sed["inflow_rate"] == 0.0 and abs(sed["outflow_rate"]) < 1e-3 * lost
    assert rec[2]["levelset_cfl"] > 0
    # the protected base (local y < -0.05) did not move; the top came down
    with np.load(out / "frames" / "frame_00000.npz") as a, np.load(out / "frames" / "frame_00002.npz") as b:
        phi0, phi2 = a["bodies/block/phi"], b["bodies/block/phi"]
    x = centres()
    base = (x[..., 1] < -0.06) & (np.abs(x[..., 0]) < 0.1)
    np.testing.assert_allclose(
        phi2[: CELLS[0], : CELLS[1]][base], phi0[: CELLS[0], : CELLS[1]][base], atol=2e-3
    )
    top = (np.abs(x[..., 1] - 0.1) < HB) & (np.abs(x[..., 0]) < 0.08)
    assert np.all(phi2[: CELLS[0], : CELLS[1]][top] > phi0[: CELLS[0], : CELLS[1]][top] + 0.005)
    assert (out / "contours" / "frame_00002.svg").exists() and (out / "preview" / "frame_00002.png").exists()


def test_erosion_drives_the_level_set_bound_and_names_the_body(flume_run, tmp_path):
    """The outer loop measures the surface speed erosion gives (equations 7-9 on the current flow)
    for its level-set bound; an erosion too fast for solids.max_substeps stops the run with an
    error naming the body and its erosion."""
    scene, out, _ = flume_run
    state, _ = outputs.load_checkpoint(out / "checkpoint.npz", scene.state)
    rates = timestep.levelset_rates(scene.config, scene.params, state)
    speeds = timestep.surface_speeds(scene.config, scene.params, state)
    assert rates[0] > 0 and speeds[0] > 0
    assert rates[0] == pytest.approx(speeds[0] * 2 / HB, rel=1e-6)  # max |s| (1/hx + 1/hy)
    fast = eqx.tree_at(lambda p: p.erosion.k, scene.params, scene.params.erosion.k * 4000)
    n = timestep.substeps(dataclasses.replace(scene, params=fast), 0.0, state)
    assert (
        n >= math.ceil(scene.frame_dt * timestep.levelset_rates(scene.config, fast, state)[0] / (0.5 * 4))
        and n > 10
    )
    bad = dataclasses.replace(scene, params=fast, max_substeps=5)
    with pytest.raises(simulate.SimulationError) as e:
        simulate.run(bad, tmp_path, progress=False)
    msg = str(e.value)
    assert e.value.field == "bodies" and msg.startswith("body 'block' ")
    assert "bodies[0].erosion" in msg and "lower bodies[0].erosion.k" in msg, msg


EXAMPLES = pathlib.Path(__file__).parent.parent / "examples"


@pytest.mark.parametrize(
    "path, ndim, eroding, ground",
    [
        ("flume/scene.toml", 2, ["block"], ["bed"]),
        ("flume/scene3d.toml", 3, ["block"], ["bed"]),
        ("settling_tank/scene.toml", 2, [], ["bed"]),
    ],
)
def test_example_scenes_load(path, ndim, eroding, ground):
    s = sc.load_scene(EXAMPLES / path)
    assert s.config.grid.ndim == ndim and s.config.sediment is not None
    assert [b.name for b in s.bodies if b.erodes] == eroding
    assert [b.name for b in s.bodies if b.slot in s.config.sediment.ground] == ground
    if eroding:  # the protected base is at 1e30, the rest of the map finite
        tau = np.asarray(s.params.erosion.tau_c[0])
        assert (tau == sc.PROTECTED_TAU_C).any() and 1.0 < tau[tau < 1e20].min() < tau[tau < 1e20].max() < 10
