"""The package's shape and a run's output folder: no import circles, the public API, the folder's
lock and ownership, failures that still write the summary, and unconverged solves reported.

The runs use test_cli's tiny scene (one Config), so the frame loop compiles once per session.
"""

import ast
import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_cli import TINY

import jaxerode as je
from jaxerode import _cli as cli, outputs, simulate
from jaxerode import scene as sc
from jaxerode._files import atomic_write

ROOT = pathlib.Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------------------------------------
# The package's shape.


def _module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(packages=("jaxerode", "fitting")) -> dict[str, set[str]]:
    """Per module of the packages, the modules of the packages it imports anywhere in its body
    (imports inside functions count: a lazy import is still a dependency). ``from pkg import x``
    names the submodule ``pkg.x`` where there is one. Edges into a package's ``__init__`` are left
    out: every ``from . import x`` runs it, and it only re-exports."""
    files = {_module_name(p): p for pkg in packages for p in (ROOT / pkg).rglob("*.py")}
    is_pkg = {m for m, p in files.items() if p.name == "__init__.py"}
    graph = {}
    for mod, path in files.items():
        base = mod if mod in is_pkg else mod.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    parent = base.split(".")
                    parent = parent[: len(parent) - node.level + 1]
                    src = ".".join(parent + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                names = [f"{src}.{a.name}" if f"{src}.{a.name}" in files else src for a in node.names]
            else:
                continue
            deps |= {n for n in names if n in files and n not in is_pkg and n != mod}
        graph[mod] = deps
    return graph


def test_the_packages_have_no_import_circles():
    graph = _imports()
    assert "jaxerode.simulate" in graph and "jaxerode.outputs" in graph["jaxerode.simulate"]
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(m, path):
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycle = path[path.index(d) :] + [d]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if d not in state:
                visit(d, path + [d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_the_circle_finder_finds_a_circle(tmp_path, monkeypatch):
    """The check above can fail: two modules that import each other are a circle."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from . import a\n")
    (pkg / "a.py").write_text("from .b import f\n")
    (pkg / "b.py").write_text("def f():\n    from . import a\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert _imports(("pkg",)) == {"pkg.a": {"pkg.b"}, "pkg.b": {"pkg.a"}, "pkg": {"pkg.a"}}


def test_the_public_api_exports_what_users_need_with_docstrings():
    for name in ("run", "load_scene", "SimulationError", "SceneError", "OutputError", "AcidConfig", "laws"):
        assert name in je.__all__
    for name in je.__all__:
        obj = getattr(je, name)
        assert (obj.__doc__ or "").strip(), f"jaxerode.{name} has no docstring"
    # every module is public (documented, docs/api/<name>.md) or named as internal (a leading _)
    public = {"bodies", "laws", "levelset", "meshes", "outputs", "rigid", "scene", "simulate", "timestep"}
    for path in (ROOT / "jaxerode").iterdir():
        if path.name.startswith("__") or path.name == "scenes" or not (path.suffix == ".py" or path.is_dir()):
            continue
        assert path.stem in public or path.stem.startswith("_"), f"jaxerode/{path.name}: neither public nor _"
        if path.stem in public:
            assert (ROOT / "docs" / "api" / f"{path.stem}.md").is_file(), path.stem
    # the examples reach the simulator through the public names only
    for path in (ROOT / "examples").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jaxerode"):
                parts = node.module.split(".")
                names = [a.name for a in node.names] if len(parts) == 1 else [parts[1]]
                assert not any(n.startswith("_") for n in names), f"{path}: imports {node.module}"
            if isinstance(node, ast.Import):
                for a in node.names:
                    private = a.name.startswith("jaxerode.") and a.name.split(".")[1].startswith("_")
                    assert not private, f"{path}: imports {a.name}"


def test_importing_jaxerode_leaves_the_mesh_libraries_out():
    code = "import sys, jaxerode; print('trimesh' in sys.modules, 'skimage' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


# ---------------------------------------------------------------------------------------------
# The output folder.


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "tiny.toml"
    path.write_text(TINY)
    return sc.load_scene(str(path))


@pytest.fixture(scope="module")
def other(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "other.toml"
    path.write_text(TINY.replace('name = "tiny"', 'name = "other"').replace("kappa = 1e-3", "kappa = 2e-3"))
    return sc.load_scene(str(path))


def test_a_folder_of_another_scene_is_refused_unless_overwrite(tiny, other, tmp_path, capsys):
    out = tmp_path / "out"
    simulate.run(tiny, out, frames=2, progress=False)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(outputs.OutputError, match=r"holds the outputs of another scene \(scene 'tiny'\)"):
        simulate.run(other, out, frames=1, progress=False)
    assert json.loads((out / "summary.json").read_text())["scene"] == "tiny"  # untouched
    assert cli.main(["run", other.source, "--out", str(out), "--frames", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--overwrite" in err
    simulate.run(other, out, frames=1, progress=False, overwrite=True)
    s = json.loads((out / "summary.json").read_text())
    assert s["scene"] == "other" and s["fingerprint"] == other.fingerprint
    # tiny's frame 2 is gone with the rest of its outputs; a file that is not an output stays
    assert sorted(os.listdir(out / "frames")) == ["frame_00000.npz", "frame_00001.npz"]
    assert (out / "notes.txt").read_text() == "mine"
    assert not (out / outputs.LOCK).exists()


def test_a_shorter_rerun_of_the_same_scene_leaves_no_stale_frame(tiny, tmp_path):
    out = tmp_path / "out"
    simulate.run(tiny, out, frames=2, progress=False)
    simulate.run(tiny, out, frames=1, progress=False)
    assert sorted(os.listdir(out / "preview")) == ["frame_00000.png", "frame_00001.png"]


def test_one_run_at_a_time_and_a_killed_runs_leftovers_are_cleaned(tiny, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / outputs.LOCK).write_text(f"{sleeper.pid}\n")
        with pytest.raises(outputs.OutputError, match=rf"another run \(process {sleeper.pid}\) is writing"):
            simulate.run(tiny, out, frames=1, progress=False)
    finally:
        sleeper.kill()
        sleeper.wait()
    # the lock's process is gone: a killed run's lock, taken over, with its temporary files
    (out / "frames").mkdir(exist_ok=True)
    stale = [out / ".tmp-abc.json", out / "frames" / ".tmp-xyz.npz"]
    for p in stale:
        p.write_text("half")
    simulate.run(tiny, out, frames=1, progress=False)
    assert not any(p.exists() for p in stale)
    assert not (out / outputs.LOCK).exists()


def test_an_io_error_writes_the_summary_and_names_the_output_file(tiny, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    real = outputs._save_png

    def failing(path, img):
        if path.endswith("frame_00001.png"):

            def write(tmp):
                raise OSError(28, "No space left on device", tmp)

            atomic_write(path, write)
        real(path, img)

    monkeypatch.setattr(outputs, "_save_png", failing)
    assert cli.main(["run", tiny.source, "--out", str(out), "--frames", "2", "--quiet"]) == 1
    err = capsys.readouterr().err
    target = str(out / "preview" / "frame_00001.png")
    assert err == f"jaxerode: error: {target}: No space left on device\n"
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and "No space left on device" in s["error"]
    assert not list((out / "preview").glob(".tmp-*"))


def test_an_interrupted_run_writes_its_summary(tiny, tmp_path, monkeypatch):
    out = tmp_path / "out"
    real = outputs.OutputFolder.save_checkpoint

    def interrupt(self, state, frame, records):
        real(self, state, frame, records)
        if frame == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(outputs.OutputFolder, "save_checkpoint", interrupt)
    with pytest.raises(KeyboardInterrupt):
        simulate.run(tiny, out, frames=3, progress=False)
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and len(s["per_frame"]) == 2
    monkeypatch.undo()
    assert simulate.run(tiny, out, frames=3, resume=True, progress=False)["resumed_from"] == 1


# ---------------------------------------------------------------------------------------------
# Solves that stop short of their tolerance.


def test_solve_spd_reports_a_solve_stopped_at_its_cap():
    from jaxerode._fluid.pcg import solve_spd

    n = 40
    diag = jnp.linspace(1.0, 1e3, n, dtype=jnp.float64)  # condition number 1e3: many iterations

    def apply(x):
        return diag * x

    b = jnp.ones(n, jnp.float64)
    y, stats = jax.jit(lambda b: solve_spd(apply, b, rtol=1e-10, max_steps=3))(b)
    assert not bool(stats["converged"]) and int(stats["num_steps"]) == 3
    y, stats = jax.jit(lambda b: solve_spd(apply, b, rtol=1e-10, max_steps=200))(b)
    assert bool(stats["converged"]) and float(stats["residual"]) <= 1e-10
    np.testing.assert_allclose(y, 1.0 / diag, rtol=1e-9)


def test_a_run_whose_pressure_solve_stops_short_warns_and_records_it(tmp_path, capsys):
    path = tmp_path / "capped.toml"
    path.write_text(TINY.replace("rtol = 1e-6", "rtol = 1e-9\nmax_iterations = 1"))
    out = tmp_path / "out"
    assert cli.main(["run", str(path), "--out", str(out), "--frames", "2", "--quiet"]) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("warning:")]
    assert len(lines) == 1, err  # once, the first frame it happens in
    assert "frame 1: the pressure solve stopped at fluid.pressure.max_iterations = 1" in lines[0]
    s = json.loads((out / "summary.json").read_text())
    per = s["per_frame"]
    assert per[0]["unconverged_solves"] == [0, 0]
    assert per[2]["unconverged_solves"][0] == per[2]["step"] > 0  # every step so far
    assert [w["frame"] for w in s["warnings"]] == [1] and s["status"] == "complete"


def test_the_tiny_scene_converges_every_solve(tmp_path):
    """The same counts are 0 for a solve that meets its tolerance (they are not always counted)."""
    scene = sc.load_scene(str(_write(tmp_path, TINY)))
    s = simulate.run(scene, tmp_path / "out", frames=1, progress=False)
    assert s["per_frame"][1]["unconverged_solves"] == [0, 0] and s["warnings"] == []


def _write(folder, text):
    p = folder / "scene.toml"
    p.write_text(text)
    return p


# ---------------------------------------------------------------------------------------------
# ParaView files and the video.


def _read_vti(path):
    """A VTK ImageData file read by the format's specification (XML, inline base64 binary with a
    UInt64 byte count): its attributes and its arrays by name, components last."""
    import base64
    import xml.etree.ElementTree as ET

    root = ET.parse(path).getroot()
    assert root.get("type") == "ImageData" and root.get("header_type") == "UInt64"
    img = root.find("ImageData")
    arrays = {}
    for where in ("PointData", "CellData"):
        for da in img.find("Piece").find(where):
            raw = base64.b64decode(da.text)
            n = int(np.frombuffer(raw[:8], "<u8")[0])
            dtype = {"Float32": "<f4", "Float64": "<f8"}[da.get("type")]
            values = np.frombuffer(raw[8 : 8 + n], dtype)
            arrays[(where, da.get("Name"))] = values.reshape(-1, int(da.get("NumberOfComponents")))
    attrs = {
        k: [float(x) for x in img.get(k).split()] for k in ("WholeExtent", "Origin", "Spacing", "Direction")
    }
    return attrs, arrays


def test_vtk_frames_hold_the_fields_in_vtk_order_and_the_pvd_lists_them(tiny, tmp_path):
    host = jax.device_get(tiny.state)
    host = jax.tree.map(np.asarray, host)
    smoke = np.arange(16 * 16, dtype=float).reshape(16, 16)  # distinct values: any transposition shows
    host = dataclasses_replace_scalar(host, "smoke", smoke)
    paths = outputs.write_vtk_frame(host, tiny, str(tmp_path), 3)
    assert [os.path.basename(p) for p in paths] == ["fluid_00003.vti"]
    attrs, arrays = _read_vti(paths[0])
    assert attrs["WholeExtent"] == [0, 16, 0, 16, 0, 0] and attrs["Spacing"][:2] == [1 / 16, 1 / 16]
    # VTK's cell order: x fastest; cell (i, j) is entry i + 16 j
    np.testing.assert_array_equal(arrays[("CellData", "smoke")][:, 0], smoke.T.ravel())
    assert arrays[("CellData", "velocity")].shape == (256, 3)
    # the obstacle (a disc of radius 0.12 at (0.55, 0.65)): its distance at cell centres
    x = (np.arange(16) + 0.5) / 16
    X, Y = np.meshgrid(x, x, indexing="ij")
    disc = np.hypot(X - 0.55, Y - 0.65) - 0.12
    np.testing.assert_allclose(arrays[("CellData", "solid_phi")][:, 0], disc.T.ravel(), atol=1e-9)
    outputs.write_vtk_frame(host, tiny, str(tmp_path), 0)
    pvd = outputs.write_pvd(str(tmp_path), tiny.frame_dt)
    import xml.etree.ElementTree as ET

    sets = ET.parse(pvd).getroot().find("Collection").findall("DataSet")
    assert [(float(d.get("timestep")), d.get("file")) for d in sets] == [
        (0.0, "vtk/fluid_00000.vti"),
        (3 * tiny.frame_dt, "vtk/fluid_00003.vti"),
    ]


def dataclasses_replace_scalar(host, name, value):
    import equinox as eqx

    return eqx.tree_at(lambda s: s.scalars[name], host, value)


def test_a_body_in_vtk_sits_where_its_frame_puts_it(tmp_path):
    """A rotated 2D body's level set as point data: the VTK image's origin, spacing and direction
    map its samples to the world points of the body's cell centres (compared by hand here, and by
    VTK's own reader in the slow test below)."""
    scene = sc.load_scene(str(_write(tmp_path, ROTATED_BODY)))
    host = jax.tree.map(np.asarray, jax.device_get(scene.state))
    [path] = [p for p in outputs.write_vtk_frame(host, scene, str(tmp_path), 0) if "slab" in p]
    attrs, arrays = _read_vti(path)
    phi, grid, fr = outputs.body_view(host.bodies, 0)
    R = np.asarray(attrs["Direction"]).reshape(3, 3)[:2, :2]
    o, h = np.asarray(attrs["Origin"][:2]), np.asarray(attrs["Spacing"][:2])
    i, j = 3, 5
    world_vtk = o + R @ (h * np.array([i, j]))
    local = np.asarray(grid.origin) + (np.array([i, j]) + 0.5) * np.asarray(grid.spacing)
    world = float(fr.scale) * np.asarray(fr.rotation) @ local + np.asarray(fr.translation)
    np.testing.assert_allclose(world_vtk, world, atol=1e-12)
    n0 = phi.shape[0]
    assert arrays[("PointData", "phi")][i + n0 * j, 0] == pytest.approx(float(fr.scale) * phi[i, j])
    # the slab is rotated by 0.5 rad: the direction is that rotation
    np.testing.assert_allclose(R, [[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]], atol=1e-12)


ROTATED_BODY = """
[scene]
name = "rotated"

[grid]
shape = [16, 16]
size = [1.0, 1.0]

[time]
frames = 1
frame_dt = 0.05

[[bodies]]
name = "slab"
cells = [12, 8]
spacing = 0.04
position = [0.5, 0.5]
rotation = 0.5

[bodies.shape]
type = "box"
half_size = [0.15, 0.08]

[output]
preview = "none"
"""


@pytest.mark.slow
def test_vtk_reads_the_frames_as_written(tmp_path):
    """VTK's own reader (the ``vtk`` package, not a dependency: installed by hand) agrees with the
    by-the-specification reader above on every array and on a body's world placement."""
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    scene = sc.load_scene(str(_write(tmp_path, ROTATED_BODY)))
    host = jax.tree.map(np.asarray, jax.device_get(scene.state))
    for path in outputs.write_vtk_frame(host, scene, str(tmp_path), 0):
        reader = vtk.vtkXMLImageDataReader()
        reader.SetFileName(path)
        reader.Update()
        img = reader.GetOutput()
        attrs, arrays = _read_vti(path)
        for (where, name), values in arrays.items():
            data = img.GetPointData() if where == "PointData" else img.GetCellData()
            np.testing.assert_array_equal(vtk_to_numpy(data.GetArray(name)).reshape(values.shape), values)
        if "slab" in path:
            phi, grid, fr = outputs.body_view(host.bodies, 0)
            k = 3 + phi.shape[0] * 5
            local = np.asarray(grid.origin) + (np.array([3, 5]) + 0.5) * np.asarray(grid.spacing)
            world = float(fr.scale) * np.asarray(fr.rotation) @ local + np.asarray(fr.translation)
            np.testing.assert_allclose(img.GetPoint(k)[:2], world, atol=1e-12)


def test_the_video_holds_every_preview_in_order(tmp_path):
    import imageio.v3 as iio
    import skimage.io

    (tmp_path / "preview").mkdir()
    frames = [np.full((8, 12, 3), 40 * k, np.uint8) for k in range(4)]
    for k, img in enumerate(frames):
        skimage.io.imsave(tmp_path / "preview" / f"frame_{k:05d}.png", img, check_contrast=False)
    path = outputs.write_video(str(tmp_path), fps=10.0)
    video = iio.imread(path, index=None)
    assert video.shape[0] == 4
    np.testing.assert_array_equal(video[..., :3].mean(axis=(1, 2, 3)).round(), [0, 40, 80, 120])


def test_the_main_job_runs_in_float32_and_writes_what_the_readme_says(tmp_path):
    """`jaxerode run` without a scene (the built-in stream3d) in a fresh process, in JAX's default
    float32, for two frames: meshes that trimesh reads as closed solids, previews and their GIF,
    ParaView files, and a rock that loses mass to the flow while the bed gains it."""
    import trimesh

    out = tmp_path / "out"
    env = {**os.environ, "JAX_ENABLE_X64": "0"}
    done = subprocess.run(
        [sys.executable, "-m", "jaxerode", "run", "--out", str(out), "--frames", "2", "--quiet"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["scene"] == "stream3d" and s["status"] == "complete" and s["warnings"] == []
    assert sorted(s["files"]) == ["preview.gif", "series.pvd"]
    with np.load(out / "frames" / "frame_00002.npz") as f:
        assert f["bodies/rock/phi"].dtype == np.float32  # the run was float32
    rock = [r["bodies"]["rock"]["mass"] for r in s["per_frame"]]
    assert rock[2] < rock[1] < rock[0]
    # what the rock lost is in the suspension or on the bed (none has reached the outflow yet)
    per = s["per_frame"]
    total = [
        r["bodies"]["rock"]["mass"] + r["bodies"]["bed"]["mass"] + r["sediment"]["suspended_mass"]
        for r in per
    ]
    assert abs(total[2] - total[0]) < 0.05 * (rock[0] - rock[2]), total
    for k in range(3):
        mesh = trimesh.load(out / "meshes" / f"rock_{k:05d}.obj")
        assert mesh.is_watertight and mesh.volume > 0
    attrs, arrays = _read_vti(out / "vtk" / "rock_00002.vti")
    assert ("PointData", "phi") in arrays and len(attrs["Direction"]) == 9
    import imageio.v3 as iio

    assert iio.imread(out / "preview.gif", index=None).shape[0] == 3


def test_a_frame_count_past_the_step_counter_is_refused_before_any_work(tiny, tmp_path):
    with pytest.raises(sc.SceneError, match="overflow the int32 step counter"):
        simulate.run(tiny, tmp_path / "out", frames=10**12, progress=False)
    assert not (tmp_path / "out").exists()
