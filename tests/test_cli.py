"""The ``jaxerode`` command and the outer loop: outputs, resume, NaN and error reporting.

Every run uses the same tiny scene (one Config), so the jitted frame loop compiles once per session.
"""

import dataclasses
import itertools
import json
import math
import os
import pathlib
import re
import subprocess
import sys

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.io

import jaxerode as je
from jaxerode import _cli as cli, outputs, simulate, timestep
from jaxerode import scene as sc

TINY = """
[scene]
name = "tiny"
description = "a 16x16 test scene"

[grid]
shape = [16, 16]
size = [1.0, 1.0]

[time]
frames = 3
frame_dt = 0.05

[fluid.pressure]
rtol = 1e-6

[buoyancy]
temperature_field = "temperature"
beta = 3.0

[[fields]]
name = "smoke"

[[fields.sources]]
shape = "box"
centre = [0.5, 0.2]
half_size = [0.15, 0.08]
rate = 4.0

[[fields]]
name = "temperature"
kappa = 1e-3

[[fields.initial]]
shape = "sphere"
centre = [0.5, 0.25]
radius = 0.15
value = 1.0

[[fields.sources]]
shape = "sphere"
centre = [0.5, 0.25]
radius = 0.15
rate = 10.0

[[obstacles]]
shape = "sphere"
centre = [0.55, 0.65]
radius = 0.12

[output]
preview = "smoke"
preview_scale = 4
"""

FRAME_KEYS = {"t", "step", "frame", "smoke", "temperature", "pressure", "u_x", "u_y", "face_x", "face_y"}
STATE_LEAVES = {
    "u.0",
    "u.1",
    "scalars.smoke",
    "scalars.temperature",
    "pressure",
    "pressure_mask",
    "t",
    "dt",
    "step",
    "pressure_iterations",
    "pressure_residual",
    "diffusion_iterations",
    "diffusion_residual",
    "cfl",
    "nan_step",
    "unconverged",
}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "tiny.toml"
    path.write_text(TINY)
    return str(path)


@pytest.fixture(scope="module")
def full_run(tiny, tmp_path_factory):
    """One uninterrupted 3-frame run through the CLI; the output folder."""
    out = tmp_path_factory.mktemp("full")
    assert cli.main(["run", tiny, "--out", str(out), "--quiet"]) == 0
    return out


def bad_scene(tmp_path):
    path = tmp_path / "plume.toml"
    path.write_text(TINY.replace("size = [1.0, 1.0]", "spacing = -0.1"))
    return path


def test_run_writes_frames_previews_checkpoint_and_summary(full_run):
    frames = sorted(os.listdir(full_run / "frames"))
    assert frames == [f"frame_{k:05d}.npz" for k in range(4)]  # frame 0 is the initial state
    with np.load(full_run / "frames" / "frame_00003.npz") as f:
        assert set(f.files) == FRAME_KEYS
        assert f["smoke"].shape == f["pressure"].shape == f["u_x"].shape == (16, 16)
        assert f["face_x"].shape == (17, 16) and f["face_y"].shape == (16, 17)
        # Cell-centred velocity is the mean of the two faces of each cell.
        np.testing.assert_allclose(f["u_y"], 0.5 * (f["face_y"][:, 1:] + f["face_y"][:, :-1]))
        assert int(f["frame"]) == 3 and float(f["t"]) == pytest.approx(0.15)
        assert f["smoke"].max() > 0 and np.all(np.isfinite(f["u_y"]))
        # Hot fluid rises: the plume's centre line moves up.
        assert f["u_y"][7:9, 3:8].mean() > 0

    previews = sorted(os.listdir(full_run / "preview"))
    assert previews == [f"frame_{k:05d}.png" for k in range(4)]
    img = skimage.io.imread(full_run / "preview" / "frame_00003.png")
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8
    # The obstacle is drawn grey, in the upper half (y up), a little right of centre.
    grey = np.all(img == 128, axis=-1)
    rows, cols = np.nonzero(grey)
    assert grey.sum() > 20 and rows.mean() < 32 and 32 < cols.mean() < 40

    with np.load(full_run / "checkpoint.npz") as ck:
        assert set(ck.files) == STATE_LEAVES | {"__meta__"}
        assert json.loads(str(ck["__meta__"]))["frame"] == 3
        assert int(ck["step"]) > 3  # the flow speeds up: later frames take several substeps

    s = json.loads((full_run / "summary.json").read_text())
    for key in (
        "scene",
        "source",
        "status",
        "grid",
        "fields",
        "frames",
        "frame_dt",
        "dt",
        "total_steps",
        "wall_time_s",
        "compile_time_s",
        "ms_per_step",
        "per_frame",
        "resumed_from",
    ):
        assert key in s, key
    assert s["scene"] == "tiny" and s["status"] == "complete" and s["frames"] == 3
    assert s["grid"]["shape"] == [16, 16] and s["resumed_from"] is None
    per = s["per_frame"]
    assert [r["frame"] for r in per] == [0, 1, 2, 3]
    assert s["total_steps"] == sum(r["substeps"] for r in per) == int(ck_step(full_run))
    for r in per[1:]:
        assert r["t"] == pytest.approx(0.05 * r["frame"])
        assert r["substeps"] >= 1 and r["dt"] * r["substeps"] == pytest.approx(0.05)
        assert 0 <= r["cfl"] <= 1.0 and r["pressure_iterations"] > 0 and r["pressure_residual"] < 1e-5
        assert set(r["integrals"]) == {"smoke", "temperature"}
    docs = (pathlib.Path(__file__).parent.parent / "docs" / "scenes.md").read_text()
    for key in list(s) + list(per[0]):
        assert f"`{key}`" in docs, f"summary key {key!r} is not documented"
    # The smoke source only adds: its integral grows frame by frame.
    smoke = [r["integrals"]["smoke"] for r in per]
    assert smoke[0] == 0.0 and all(b > a for a, b in itertools.pairwise(smoke))


def ck_step(out):
    with np.load(out / "checkpoint.npz") as ck:
        return ck["step"]


def test_substeps_follow_the_cfl_rule(tiny):
    scene = sc.load_scene(tiny)
    h = 1 / 16
    assert timestep.substeps(scene, 0.0) == 1
    assert timestep.substeps(scene, 1.0) == 1
    assert timestep.substeps(scene, 2.0) == math.ceil(0.05 * 2.0 / (0.9 * h)) == 2
    assert timestep.substeps(scene, 10.0) == 9
    # Walls, inflows and obstacles set a speed floor before the fluid moves: here a disc of
    # radius 0.12 spinning at 2 rad/s.
    spinning = dataclasses.replace(scene.config.obstacles[0], angular_velocity=2.0)
    cfg = dataclasses.replace(scene.config, obstacles=(spinning,))
    assert timestep.speed_bound(cfg) == pytest.approx(2.0 * (0.12 + h))


def test_resume_continues_to_the_same_result(tiny, full_run, tmp_path):
    out = tmp_path / "resumed"
    assert cli.main(["run", tiny, "--out", str(out), "--frames", "2", "--quiet"]) == 0
    assert not (out / "frames" / "frame_00003.npz").exists()
    assert json.loads((out / "summary.json").read_text())["frames"] == 2
    assert cli.main(["run", tiny, "--out", str(out), "--resume", "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert (
        s["resumed_from"] == 2
        and len(s["per_frame"]) == 4
        and s["steps_this_run"] == s["per_frame"][3]["substeps"]
    )
    full = json.loads((full_run / "summary.json").read_text())
    assert s["total_steps"] == full["total_steps"]
    with (
        np.load(full_run / "frames" / "frame_00003.npz") as a,
        np.load(out / "frames" / "frame_00003.npz") as b,
    ):
        for key in FRAME_KEYS:
            np.testing.assert_allclose(b[key], a[key], rtol=1e-6, atol=1e-9, err_msg=key)


def test_resume_refuses_a_checkpoint_of_another_scene(tiny, full_run, tmp_path, capsys):
    other = tmp_path / "other.toml"
    other.write_text(TINY.replace("kappa = 1e-3", "kappa = 2e-3"))
    out = tmp_path / "copy"
    out.mkdir()
    (out / "checkpoint.npz").write_bytes((full_run / "checkpoint.npz").read_bytes())
    assert cli.main(["run", str(other), "--out", str(out), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "written by a different scene" in err


def test_fixed_dt_takes_whole_substeps_and_previews_can_be_off(tiny, tmp_path):
    raw = _raw_tiny(time={"frames": 2, "frame_dt": 0.05, "dt": 0.0125}, output={"preview": "none"})
    s = simulate.run(sc.parse_scene(raw), tmp_path, progress=False)
    assert [r["substeps"] for r in s["per_frame"][1:]] == [4, 4]
    assert all(r["dt"] == 0.0125 for r in s["per_frame"][1:]) and s["total_steps"] == 8
    assert not (tmp_path / "preview").exists() and (tmp_path / "frames" / "frame_00002.npz").exists()


def test_run_checks_a_fixed_dt_against_the_state_before_any_work(tiny, tmp_path):
    scene = sc.parse_scene(_raw_tiny(time={"frames": 2, "frame_dt": 0.05, "dt": 0.05}), source="t.toml")
    fast = eqx.tree_at(lambda s: s.u[0], scene.state, scene.state.u[0] + 3.0)  # 3 m/s: CFL 2.4
    with pytest.raises(sc.SceneError, match=r"^t\.toml: time\.dt = 0\.05: CFL number .* = 2\.4 exceeds"):
        simulate.run(dataclasses.replace(scene, state=fast), tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def _raw_tiny(**sections):
    import tomllib

    raw = tomllib.loads(TINY)
    raw.update(sections)
    return raw


def _nan_scene(tiny):
    scene = sc.load_scene(tiny)
    smoke = np.zeros((16, 16))
    smoke[3, 12] = np.nan
    state = eqx.tree_at(
        lambda s: s.scalars["smoke"], scene.state, jnp.asarray(smoke, scene.state.pressure.dtype)
    )
    return dataclasses.replace(scene, state=state)


def test_nan_in_a_field_stops_the_run_naming_the_field(tiny, tmp_path):
    with pytest.raises(simulate.SimulationError) as e:
        simulate.run(_nan_scene(tiny), tmp_path, progress=False)
    assert e.value.field == "smoke" and e.value.step == 0
    assert "field 'smoke' became NaN or infinite at step 0 (frame 1" in str(e.value)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["status"] == "failed" and "smoke" in s["error"]
    # The checkpoint keeps the last good frame (the initial state), not the broken one.
    with np.load(tmp_path / "checkpoint.npz") as ck:
        assert int(ck["step"]) == 0


def test_cli_reports_nan_in_one_line_and_exits_1(tiny, tmp_path, monkeypatch, capsys):
    broken = _nan_scene(tiny)
    monkeypatch.setattr(sc, "load_scene", lambda _: broken)
    assert cli.main(["run", "anything", "--out", str(tmp_path), "--quiet"]) == 1
    out, err = capsys.readouterr()
    assert out == ""
    assert err.startswith("jaxerode: error: field 'smoke' became NaN or infinite at step 0")
    assert err.count("\n") == 1


def test_bad_scene_prints_one_line_and_exits_2(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    bad_scene(tmp_path)
    for argv in (["run", "plume.toml", "--out", "out"], ["check", "plume.toml"]):
        assert cli.main(argv) == 2
        out, err = capsys.readouterr()
        assert out == ""
        assert err == "jaxerode: error: plume.toml: grid.spacing = -0.1: must be positive\n"
    assert not (tmp_path / "out").exists()  # validated before any work
    assert cli.main(["check", "missing.toml"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxerode: error: missing.toml: no such scene file")


def test_bad_scene_in_a_subprocess_has_no_traceback(tmp_path):
    path = bad_scene(tmp_path)
    r = subprocess.run(
        [sys.executable, "-m", "jaxerode._cli", "run", str(path), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        f"jaxerode: error: {path}: grid.spacing = -0.1: must be positive"
    ]


def test_compile_cache_folder_from_the_environment(tmp_path, monkeypatch):
    home = os.path.expanduser("~")
    assert cli.cache_dir({}) == os.path.join(home, ".cache", "jaxerode", "xla")
    assert cli.cache_dir({"XDG_CACHE_HOME": "/x"}) == os.path.join("/x", "jaxerode", "xla")
    assert cli.cache_dir({"XDG_CACHE_HOME": "rel"}) == os.path.join(home, ".cache", "jaxerode", "xla")
    assert cli.cache_dir({"JAXERODE_CACHE": " ~/c ", "XDG_CACHE_HOME": "/x"}) == os.path.join(home, "c")
    monkeypatch.chdir(tmp_path)
    assert cli.cache_dir({"JAXERODE_CACHE": "c"}) == str(tmp_path / "c")
    assert cli.cache_dir({"JAXERODE_CACHE": "OFF"}) is None
    assert cli.cache_dir({"JAXERODE_CACHE": " "}) is None


def test_compile_cache_size_limit_from_the_environment(tiny, tmp_path):
    """``JAXERODE_CACHE_MAX_MB`` sets the cache's size limit (MiB, ``none``: JAX's -1); a value that
    is not a positive number is a one-line error that names the variable, before any work."""
    assert cli.cache_max_bytes({}) == cli.CACHE_MAX_MB * 2**20 == 2**31
    assert cli.cache_max_bytes({"JAXERODE_CACHE_MAX_MB": " 64 "}) == 64 * 2**20
    assert cli.cache_max_bytes({"JAXERODE_CACHE_MAX_MB": "0.5"}) == 2**19
    assert cli.cache_max_bytes({"JAXERODE_CACHE_MAX_MB": "None"}) == -1
    for bad in ("-3", "0", "abc", "inf", "nan"):
        with pytest.raises(ValueError, match=f"JAXERODE_CACHE_MAX_MB must be .*got '{bad}'"):
            cli.cache_max_bytes({"JAXERODE_CACHE_MAX_MB": bad})
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(JAXERODE_CACHE=str(tmp_path / "cache"), JAXERODE_CACHE_MAX_MB="lots")
    cmd = [sys.executable, "-m", "jaxerode", "run", tiny, "--out", str(tmp_path / "out"), "--quiet"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "jaxerode: error: JAXERODE_CACHE_MAX_MB must be a positive number of MiB or 'none', got 'lots'"
    ]
    assert not (tmp_path / "out").exists() and not (tmp_path / "cache").exists()


def _files(folder):
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


def test_compile_cache_is_written_read_back_and_jaxs_own_setting_kept(tiny, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(JAXERODE_CACHE=str(cache))

    def run(out, env):
        cmd = [sys.executable, "-m", "jaxerode", "run", tiny, "--out", str(tmp_path / out), "--frames", "1"]
        r = subprocess.run(
            [*cmd, "--quiet"], env=env, capture_output=True, text=True, timeout=300, check=False
        )
        assert r.returncode == 0, r.stderr

    run("o1", env)
    written = _files(cache)
    assert written  # the frame loop's compiled program
    run("o2", env)
    assert _files(cache) == written  # the second run found its program under the same key
    # In this process the test session configured JAX's cache: the command leaves it alone.
    import jax

    chosen = jax.config.jax_compilation_cache_dir
    chosen_size = jax.config.jax_compilation_cache_max_size
    assert chosen
    monkeypatch.setenv("JAXERODE_CACHE", str(tmp_path / "elsewhere"))
    cli.use_compile_cache()
    assert jax.config.jax_compilation_cache_dir == chosen
    # With JAX unconfigured: 'off' leaves it so, a folder is set (only the setting is checked
    # here; the session's cache is put back before anything compiles).
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.setenv("JAXERODE_CACHE", "off")
        cli.use_compile_cache()
        assert jax.config.jax_compilation_cache_dir is None
        monkeypatch.setenv("JAXERODE_CACHE", str(tmp_path / "elsewhere"))
        monkeypatch.setenv("JAXERODE_CACHE_MAX_MB", "300")
        cli.use_compile_cache()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "elsewhere")
        assert jax.config.jax_compilation_cache_max_size == 300 * 2**20
        # a limit JAX was given stays
        jax.config.update("jax_compilation_cache_dir", None)
        jax.config.update("jax_compilation_cache_max_size", 12345)
        cli.use_compile_cache()
        assert jax.config.jax_compilation_cache_max_size == 12345
    finally:
        jax.config.update("jax_compilation_cache_dir", chosen)
        jax.config.update("jax_compilation_cache_max_size", chosen_size)


def test_python_api_turns_on_the_commands_cache(tmp_path, monkeypatch):
    """``jaxerode.use_compile_cache``: the command's folder and limit from Python, a folder JAX was
    given kept unless one is passed (a limit passed applies to it), and bad arguments refused
    before anything changes."""
    import jax

    chosen = jax.config.jax_compilation_cache_dir
    chosen_size = jax.config.jax_compilation_cache_max_size
    assert chosen  # the test session's cache
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("JAXERODE_CACHE", str(tmp_path / "env"))
    monkeypatch.delenv("JAX_COMPILATION_CACHE_MAX_SIZE", raising=False)
    try:
        assert je.use_compile_cache() == chosen
        assert jax.config.jax_compilation_cache_dir == chosen
        assert jax.config.jax_compilation_cache_max_size == chosen_size
        for bad in (0, -1.0, math.nan, "64", True):
            with pytest.raises(ValueError, match=r"use_compile_cache: max_mb .*" + re.escape(repr(bad))):
                je.use_compile_cache(tmp_path / "no", max_mb=bad)
        for bad in ("", "  "):
            with pytest.raises(ValueError, match=r"use_compile_cache: path .*" + re.escape(repr(bad))):
                je.use_compile_cache(bad)
        assert jax.config.jax_compilation_cache_dir == chosen
        assert jax.config.jax_compilation_cache_max_size == chosen_size
        assert je.use_compile_cache(max_mb=3) == chosen  # JAX's folder kept, the limit applied
        assert jax.config.jax_compilation_cache_max_size == 3 * 2**20
        assert je.use_compile_cache("~/jx", max_mb=0.5) == str(tmp_path / "jx")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "jx")
        assert jax.config.jax_compilation_cache_max_size == 2**19
        je.use_compile_cache(tmp_path / "p", max_mb=math.inf)
        assert jax.config.jax_compilation_cache_max_size == -1
        # JAX unconfigured: the command's folder (JAXERODE_CACHE) and limit (JAXERODE_CACHE_MAX_MB).
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.setenv("JAXERODE_CACHE_MAX_MB", "7")
        assert je.use_compile_cache() == str(tmp_path / "env")
        assert jax.config.jax_compilation_cache_max_size == 7 * 2**20
        jax.config.update("jax_compilation_cache_dir", "")  # JAX told to keep no cache
        assert je.use_compile_cache() is None
        assert jax.config.jax_compilation_cache_dir == ""
    finally:
        jax.config.update("jax_compilation_cache_dir", chosen)
        jax.config.update("jax_compilation_cache_max_size", chosen_size)


def test_check_and_scenes_commands(capsys):
    assert cli.main(["check", "plume"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 1 and out[0].startswith("plume: 2D 96x128 cells")
    assert cli.main(["scenes"]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert names == sc.builtin_scenes()


def test_progress_line_on_stderr(tiny, tmp_path, capsys):
    simulate.run(sc.load_scene(tiny), tmp_path, progress=True, frames=1)
    err = capsys.readouterr().err
    assert "\r" in err and "frame 1/1" in err and "ms/step" in err and "ETA" in err
    assert err.endswith("\n") and err.count("\n") == 1


def test_preview_is_y_up_with_the_chosen_range(tiny):
    scene = sc.load_scene(tiny)
    y = np.asarray(scene.config.grid.cell_centres())[..., 1]
    host = je.make_state(scene.config, scalars={"smoke": y})
    scene = dataclasses.replace(scene, output=dataclasses.replace(scene.output, preview_range=(0.0, 1.0)))
    img = outputs.preview_image(host, scene).astype(int)
    assert img.shape == (64, 64, 3)
    # inferno: bright at the top (high y), dark at the bottom.
    assert img[0, 0].sum() > 500 and img[-1, 0].sum() < 100


BODY_SCENE = """
[scene]
name = "dissolving"

[grid]
shape = [16, 16]
size = [1.0, 1.0]

[time]
frames = 3
frame_dt = 0.05

[buoyancy]
temperature_field = "temperature"
beta = 2.0

[[fields]]
name = "temperature"

[[fields.sources]]
shape = "sphere"
centre = [0.5, 0.2]
radius = 0.12
rate = 5.0

[solids]
reinit_every = 2

[[bodies]]
name = "lump"
cells = [16, 16]
spacing = 0.025
position = [0.5, 0.6]
speed = -0.2
density = { expression = "1000 + 2000 * (y + 0.2)" }
shape = { type = "difference", shapes = [
    { type = "box", half_size = [0.12, 0.1] },
    { type = "sphere", centre = [0.12, 0.1], radius = 0.08 },
] }

[output]
preview = "temperature"
preview_scale = 8
"""


def test_a_scene_with_bodies_through_the_cli(tmp_path, capsys):
    path = tmp_path / "dissolving.toml"
    path.write_text(BODY_SCENE)
    assert cli.main(["check", str(path)]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("dissolving: 2D 16x16 cells") and "0 obstacles, 1 body (lump)" in line
    out = tmp_path / "out"
    assert cli.main(["run", str(path), "--out", str(out), "--frames", "1", "--quiet"]) == 0
    assert sorted(os.listdir(out / "contours")) == ["frame_00000.svg", "frame_00001.svg"]
    s = json.loads((out / "summary.json").read_text())
    assert set(s["per_frame"][1]["bodies"]["lump"]) == {"volume", "mass", "centre"}
    assert cli.main(["run", str(path), "--out", str(out), "--frames", "2", "--resume", "--quiet"]) == 0
    assert json.loads((out / "summary.json").read_text())["resumed_from"] == 1
    # a bad body: one line, exit 2
    path.write_text(BODY_SCENE.replace("cells = [16, 16]", "cells = [16, 2]"))
    assert cli.main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert err == f"jaxerode: error: {path}: bodies[0].cells[1] = 2: must be >= 4\n"


def test_the_body_scenes_are_built_in(capsys):
    assert cli.main(["scenes"]) == 0
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
    assert "dissolve" in lines and "rock3d" in lines and "OBJ mesh per frame" in lines["rock3d"]
    assert cli.main(["check", "rock3d"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("rock3d: 3D 32x32x32 cells") and "1 body (rock)" in out
