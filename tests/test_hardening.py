"""Bad input to the scene loader and to ``jaxerode fit``'s targets: every failure is one line that
names the file, the key path and the value, raised before any work (no arrays, no compilation),
never a traceback. Ends with a property-based fuzz test of the shipped scenes.

Nothing here simulates: the scenes are only loaded (most tests stop at ``check_scene``).
"""

import contextlib
import copy
import glob
import json
import math
import os
import pathlib
import random
import re
import struct
import time
import tomllib
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxerode import _cli as cli
from jaxerode import scene as sc

ROOT = pathlib.Path(__file__).parent.parent
SHIPPED = sorted(glob.glob(str(ROOT / "jaxerode" / "scenes" / "*.toml")))
EXAMPLES = sorted(glob.glob(str(ROOT / "examples" / "**" / "*.toml"), recursive=True))

BASE = {
    "scene": {"name": "base"},
    "grid": {"shape": [16, 16], "size": [1.0, 1.0]},
    "time": {"frames": 3, "frame_dt": 0.05},
    "fields": [{"name": "smoke"}],
}
BODY = {
    "name": "slab",
    "cells": [16, 16],
    "spacing": 0.01,
    "position": [0.5, 0.5],
    "shape": {"type": "box", "half_size": [0.04, 0.03]},
}
BODIES = {**BASE, "bodies": [BODY]}
BUBBLES = {
    **BASE,
    "fields": [{"name": "acid"}, {"name": "gas"}],
    "acid": {},
    "bubbles": {},
    "bodies": [{**BODY, "acid": {"A": 1.0}}],
}


def edit(base, path: str, value):
    """A copy of ``base`` with the value at a dotted path (list indices as numbers) set."""
    raw = copy.deepcopy(base)
    d = raw
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if k.isdigit() else d.setdefault(k, {})
    d[int(keys[-1]) if keys[-1].isdigit() else keys[-1]] = value
    return raw


@pytest.fixture
def no_work(monkeypatch):
    """Make building the scene's arrays an error: a check must refuse the scene first."""

    def build(*args, **kwargs):
        raise AssertionError("the scene's arrays were built before the error")

    monkeypatch.setattr(sc, "_build", build)


def refused(raw, source="s.toml") -> str:
    """The one-line SceneError message ``parse_scene`` gives ``raw``, checked to come fast."""
    t0 = time.perf_counter()
    with pytest.raises(sc.SceneError) as e:
        sc.parse_scene(raw, source=source)
    assert time.perf_counter() - t0 < 2.0
    return one_line(str(e.value), source)


def one_line(msg: str, source: str) -> str:
    assert len(msg.splitlines()) == 1 and msg.startswith(f"{source}: "), msg
    return msg


# ---------------------------------------------------------------------------------------------
# 1. Upper bounds on the integer keys.


@pytest.mark.parametrize(
    "base, path, value, key",
    [
        (BASE, "grid.shape", [16, 2**21], "grid.shape[1]"),
        (BASE, "time.frames", 10**6 + 1, "time.frames"),
        (BASE, "time.max_substeps", 10**6 + 1, "time.max_substeps"),
        (BASE, "fluid.pressure.max_iterations", 2**40, "fluid.pressure.max_iterations"),
        (BASE, "fluid.pressure.max_iterations", 100_001, "fluid.pressure.max_iterations"),
        (BASE, "fluid.pressure.smoothing", 101, "fluid.pressure.smoothing"),
        (BASE, "output.every", 10**6 + 1, "output.every"),
        (BODIES, "solids.reinit_iterations", 1_000_000_000, "solids.reinit_iterations"),
        (BODIES, "solids.max_substeps", 1001, "solids.max_substeps"),
        (BODIES, "solids.reinit_every", 10**6 + 1, "solids.reinit_every"),
        (BODIES, "solids.capacity", 65537, "solids.capacity"),
        (BODIES, "bodies.0.cells", [16, 2**21], "bodies[0].cells[1]"),
        (BUBBLES, "bubbles.capacity", 2**24 + 1, "bubbles.capacity"),
        (BUBBLES, "bubbles.births_per_step", 2**20 + 1, "bubbles.births_per_step"),
        (BUBBLES, "bubbles.seed", 2**31, "bubbles.seed"),
    ],
)
def test_integer_keys_have_upper_bounds(no_work, base, path, value, key):
    msg = refused(edit(base, path, value))
    assert re.search(rf"s\.toml: {re.escape(key)} = {value if not isinstance(value, list) else ''}", msg)
    assert "must be <=" in msg


def _integer_keys():
    """Every key of the schema whose parser wants integers, found by probing with a float."""
    ctx = sc._Ctx("probe.toml", ndim=2, fields=("a",))
    found = {}
    for section, spec in sc.SECTIONS.items():
        for name, key in spec.items():
            for probe in (2.5, [2.5, 2.5]):
                try:
                    key.parse(probe, f"{section}.{name}", ctx)
                except sc.SceneError as e:
                    if "must be an integer" in str(e):
                        found[f"{section}.{name}"] = (key, probe)
                        break
                except Exception:  # noqa: BLE001 (a parser that needs more context than the probe)
                    pass
    return found


def test_no_integer_key_can_overflow_an_int32():
    found = _integer_keys()
    assert set(found) == {
        "grid.shape",
        "time.frames",
        "time.max_substeps",
        "fluid.pressure.max_iterations",
        "fluid.pressure.smoothing",
        "solids.capacity",
        "solids.max_substeps",
        "solids.reinit_every",
        "solids.reinit_iterations",
        "bodies.cells",
        "bubbles.capacity",
        "bubbles.births_per_step",
        "bubbles.seed",
        "output.every",
        "output.preview_scale",
        "rigid.substeps",
        "rigid.contact_points",
        "rigid.pairs",
        "split.every",
        "split.min_cells",
    }
    ctx = sc._Ctx("probe.toml", ndim=2, fields=("a",))
    for path, (key, probe) in found.items():
        for big in (2**31, 2**63, 10**400):
            value = [big, big] if isinstance(probe, list) else big
            with pytest.raises(sc.SceneError, match=r"must be <="):
                key.parse(value, path, ctx)


def test_the_bounds_admit_every_shipped_and_example_scene(monkeypatch):
    """check_scene passes every scene of jaxerode/scenes and examples/ (its integer keys within
    the bounds), with the memory of a 24 GiB machine."""
    monkeypatch.setenv(sc.MEMORY_ENV, "24")
    assert SHIPPED and EXAMPLES
    for path in SHIPPED + EXAMPLES:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
        checked = sc.check_scene(raw, source=path, base_dir=os.path.dirname(path))
        assert checked.memory < 2**30  # none needs even 1 GiB


# ---------------------------------------------------------------------------------------------
# 2. The preview's size.


def test_a_huge_preview_scale_is_refused_with_the_picture_size(no_work):
    msg = refused(edit(BASE, "output.preview_scale", 1000000))
    assert "output.preview_scale = 1000000: makes a 16000000 x 16000000 pixel preview" in msg
    assert "at most 8192 pixels per side: use at most 512" in msg
    assert sc.check_scene(edit(BASE, "output.preview_scale", 512)).output.preview_scale == 512
    # one pixel per cell is always allowed, and the default never exceeds 512 pixels
    big = edit(BASE, "grid.shape", [10000, 4])
    assert sc.check_scene(edit(big, "output.preview_scale", 1)).output.preview_scale == 1
    assert sc.check_scene(big).output.preview_scale == 1


# ---------------------------------------------------------------------------------------------
# 3. Times that float32 cannot tell apart.


@pytest.mark.parametrize(
    "changes, key, text",
    [
        ({"frame_dt": 1e-50}, "time.frame_dt = 1e-50", "below float32's smallest normal number"),
        ({"frame_dt": 0.1, "dt": 1e-45}, "time.dt = 1e-45", "below float32's smallest normal number"),
        # at the last frame's start, t = 999999 s, float32 numbers are 0.0625 s apart: t + dt == t
        (
            {"frames": 10**6, "frame_dt": 1.0, "dt": 0.01},
            "time.dt = 0.01",
            "below float32 resolution at the last frame's start t = 999999 s",
        ),
        ({"frames": 10, "frame_dt": 1e38}, "time.frame_dt = 1e+38", "out of float32's range"),
        (
            {"frames": 10**6, "frame_dt": 1e-2, "dt": 1e-6},
            "time.dt = 1e-06",
            "makes time.frames x time.frame_dt / time.dt = 1e+10 steps, over the int32 step counter's",
        ),
        ({"frame_dt": 1e30, "dt": 1e-30}, "time.dt = 1e-30", "= 3e+60 steps, over the int32 step counter"),
        (
            {"frames": 10**6, "max_substeps": 10**4},
            "time.max_substeps = 10000",
            "could overflow the int32 step counter",
        ),
    ],
)
def test_time_steps_below_float32_resolution_are_refused(no_work, changes, key, text):
    raw = copy.deepcopy(BASE)
    raw["time"].update(changes)
    msg = refused(raw)
    assert msg.startswith(f"s.toml: {key}: ") and text in msg


def test_check_time_accepts_long_runs_that_float32_resolves():
    # at t = 1000 s float32 numbers are 6.1e-05 s apart: a step of 1e-4 s moves t by 1.2e-4 s
    sc.check_time("s.toml", 10**6, 1e-3, 1e-4, 1000)
    sc.check_time("s.toml", 10**6, 1e-9)  # adaptive: frame_dt is always resolved at (frames - 1) frame_dt
    with pytest.raises(sc.SceneError, match=r"^s\.toml: time\.dt = 1e-06: is below float32 resolution"):
        sc.check_time("s.toml", 10**4, 1e-2, 1e-6)


# ---------------------------------------------------------------------------------------------
# 4. The memory estimate.


def test_a_huge_grid_is_refused_at_once_with_its_memory_estimate(no_work, monkeypatch):
    monkeypatch.delenv(sc.MEMORY_ENV, raising=False)
    raw = {"grid": {"shape": [100000, 100000, 100000], "size": [1, 1, 1]}, "time": BASE["time"]}
    msg = refused(raw)
    assert msg.startswith("s.toml: grid.shape = [100000, 100000, 100000]: needs about ")
    assert re.search(r"needs about [0-9.e+]+ GiB \(1000000000000000 fluid cells x 5 arrays", msg)
    assert "the machine's memory; set JAXERODE_MAX_MEMORY_GB to change it" in msg


def test_the_memory_limit_comes_from_the_environment(no_work, monkeypatch):
    monkeypatch.setenv(sc.MEMORY_ENV, "0.01")  # 10 MiB
    assert sc.check_scene(BASE).memory < 2**20  # 16 x 16 cells: a few hundred kB
    msg = refused(edit(BASE, "grid.shape", [512, 512]))
    assert msg.startswith("s.toml: grid.shape = [512, 512]: needs about ")
    assert "over the limit of 0.01 GiB (JAXERODE_MAX_MEMORY_GB = 0.01)" in msg
    # a large body names its cells, a large stack of small ones solids.capacity
    msg = refused(edit(BODIES, "bodies.0.cells", [1024, 512]))
    assert msg.startswith("s.toml: bodies[0].cells = [1024, 512]: needs about ") and "body cells" in msg
    msg = refused(edit(BODIES, "solids.capacity", 30000))
    assert msg.startswith("s.toml: solids.capacity = 30000: needs about ")
    # the estimate is x64-aware: under the tests' float64 each value is 8 bytes
    assert "x 8 bytes x 12 for the solver's workspace" in msg
    monkeypatch.setenv(sc.MEMORY_ENV, "lots")
    msg = refused(BASE)
    assert msg == "s.toml: JAXERODE_MAX_MEMORY_GB = 'lots': must be a positive number of GiB (or inf)"


def test_arrays_past_int32_indexing_are_refused_whatever_the_memory(no_work, monkeypatch):
    monkeypatch.setenv(sc.MEMORY_ENV, "inf")
    msg = refused(edit(BASE, "grid.shape", [65536, 65536]))
    assert msg.startswith("s.toml: grid.shape = [65536, 65536]: has ") and "(int32 indexing)" in msg


def test_the_estimate_is_within_a_few_times_the_scene_arrays():
    """The estimate is WORKSPACE_FACTOR times the State and Params arrays it counts."""
    scene = sc.parse_scene(BODIES, source="s.toml")
    checked = sc.check_scene(BODIES, source="s.toml")
    import jax

    arrays = sum(
        x.nbytes for x in jax.tree_util.tree_leaves((scene.state, scene.params)) if hasattr(x, "nbytes")
    )
    assert arrays * 0.5 * sc.WORKSPACE_FACTOR < checked.memory < arrays * 3 * sc.WORKSPACE_FACTOR


# ---------------------------------------------------------------------------------------------
# 5. Nesting, huge integers, memory: one line at the load boundary.


def load_text(tmp_path, text: str, name="bad.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    t0 = time.perf_counter()
    with pytest.raises(sc.SceneError) as e:
        sc.load_scene(str(path))
    assert time.perf_counter() - t0 < 5.0
    return one_line(str(e.value), str(path))


SMALL_TOML = "[grid]\nshape = [16, 16]\nsize = [1.0, 1.0]\n\n[time]\nframes = 3\nframe_dt = 0.05\n"


def test_deeply_nested_toml_is_one_line(tmp_path):
    msg = load_text(tmp_path, "a = " + "[" * 10000 + "]" * 10000 + "\n")
    assert "invalid TOML: arrays or inline tables nested too deeply" in msg
    msg = load_text(tmp_path, "a = " + "{b = " * 10000 + "1" + "}" * 10000 + "\n")
    assert "nested too deeply" in msg
    # a deep array where a number belongs: the value is shortened, not spelled out
    deep = SMALL_TOML.replace("frames = 3", "frames = " + "[" * 200 + "]" * 200)
    msg = load_text(tmp_path, deep)
    assert "time.frames = [[[[[[[[[...]]]]]]]]]: must be an integer, got an array" in msg


def test_deeply_nested_csg_names_the_shape(no_work):
    shape = {"type": "box", "half_size": [0.04, 0.03]}
    for _ in range(5000):
        shape = {"type": "union", "shapes": [shape]}
    raw = copy.deepcopy(BODIES)
    raw["bodies"][0]["shape"] = shape  # (deepcopy itself would exhaust the recursion limit)
    msg = refused(raw)
    assert msg.startswith("s.toml: bodies[0].shape.shapes[0].shapes[0]")
    assert "CSG shapes nested too deeply (33 levels, at most 32)" in msg


def test_huge_integers_are_one_line(tmp_path):
    msg = load_text(tmp_path, SMALL_TOML.replace("frames = 3", "frames = " + "9" * 5000))
    assert "invalid TOML: Exceeds the limit (4300 digits) for integer string conversion" in msg
    # hexadecimal has no such limit in TOML: the parsers refuse it, and spell it short
    hexa = "0x" + "f" * 5000
    msg = load_text(tmp_path, SMALL_TOML.replace("frames = 3", f"frames = {hexa}"))
    assert re.search(r"time\.frames = <an integer of 6021 digits>: must be <= 1000000$", msg)
    msg = load_text(tmp_path, SMALL_TOML.replace("frame_dt = 0.05", f"frame_dt = {hexa}"))
    assert "time.frame_dt = <an integer of 6021 digits>: is too large" in msg


def test_running_out_of_memory_while_loading_is_one_line(tmp_path, monkeypatch):
    path = tmp_path / "s.toml"
    path.write_text(SMALL_TOML)

    def exhausted(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(sc, "make_state", exhausted)
    with pytest.raises(sc.SceneError) as e:
        sc.load_scene(str(path))
    assert one_line(str(e.value), str(path)) == f"{path}: grid.shape: out of memory while loading the scene"
    monkeypatch.setattr(sc.tomllib, "loads", exhausted)
    with pytest.raises(sc.SceneError) as e:
        sc.load_scene(str(path))
    assert str(e.value) == f"{path}: out of memory parsing the TOML"


def test_keys_that_break_lines_are_quoted():
    msg = refused(edit(BASE, "fluid", {"vis\ncosity": 1.0, "x\u2028": 2}))
    assert msg.startswith('s.toml: fluid."vis\\ncosity" = 1.0: unknown key')


def test_the_command_prints_one_line_and_exits_2(tmp_path, capsys):
    path = tmp_path / "deep.toml"
    path.write_text("a = " + "[" * 10000 + "]" * 10000 + "\n")
    assert cli.main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"jaxerode: error: {path}: invalid TOML")
    big = tmp_path / "big.toml"
    big.write_text(SMALL_TOML.replace("shape = [16, 16]", "shape = [100000, 100000]"))
    assert cli.main(["run", str(big), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"jaxerode: error: {big}: grid.shape = [100000, 100000]: ")
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------------------
# 6. A misspelt required key.


def test_a_misspelt_required_key_suggests_what_was_given(no_work, tmp_path, capsys):
    msg = refused({**BASE, "grid": {"shpe": [32, 32], "size": [1.0, 1.0]}})
    assert msg == "s.toml: grid.shape: missing (required; grid.shpe is given: did you mean shape?)"
    msg = refused(edit(BODIES, "bodies.0.shape", {"tpye": "box", "half_size": [0.04, 0.03]}))
    assert msg.startswith("s.toml: bodies[0].shape.type: missing (required; one of sphere, box")
    assert msg.endswith("bodies[0].shape.tpye is given: did you mean type?)")
    path = tmp_path / "typo.toml"
    path.write_text(SMALL_TOML.replace("shape = [16, 16]", "shpe = [16, 16]"))
    assert cli.main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert (
        err
        == f"jaxerode: error: {path}: grid.shape: missing (required; grid.shpe is given: did you mean shape?)\n"
    )


# ---------------------------------------------------------------------------------------------
# 7. ``jaxerode fit`` targets: decompression bombs and corrupt images.


def _png(width: int, height: int, pixels: bytes | None = None) -> bytes:
    """A grey 8-bit PNG of ``width x height`` pixels declared in its header; its data is
    ``pixels`` (rows of filter byte + values) or a few zero bytes whatever the size."""

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    data = zlib.compress(pixels if pixels is not None else b"\x00" * 1000)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", data) + chunk(b"IEND", b"")


# 8 rows of 16 random grey pixels (each row: filter byte 0, then the values): they do not compress,
# so a cut file lacks pixel data.
NOISE = b"".join(b"\x00" + bytes(random.Random(r).randrange(256) for _ in range(16)) for r in range(8))


@pytest.fixture(scope="module")
def fit_scene(tmp_path_factory):
    from fitting import report, scenes

    path = tmp_path_factory.mktemp("fit") / "flume.toml"
    path.write_text(report.dumps_toml(scenes.flume(steps=2)))
    return path


def _fit(scene_path, target, out):
    return cli.main(
        ["fit", str(scene_path), "--target", f"{target}@0.1", "--free", "erosion.k", "--out", str(out)]
        + ["--camera", "ortho", "--quiet"]
    )


@pytest.mark.parametrize(
    "content, expect",
    [
        (_png(100000, 100000), r"declares 100000 x 100000 pixels; a target image has 1 to 67108864 pixels"),
        (_png(12000, 12000), r"declares 12000 x 12000 pixels"),  # PIL would only warn, then decode
        (bytes(random.Random(0).randrange(256) for _ in range(300)), r"is not a PNG file"),
        (_png(16, 8, NOISE)[:50], r"cannot read .* as an image: image file is truncated"),
        (b"\x89PNG\r\n\x1a\n", r"is not a valid PNG file \(no IHDR header"),
    ],
    ids=["bomb", "warning-size", "random-bytes", "truncated", "signature-only"],
)
def test_a_bad_target_image_is_one_line_and_status_2(
    fit_scene, tmp_path, capsys, monkeypatch, content, expect
):
    import fitting.problem

    def no_problem(*args, **kwargs):
        raise AssertionError("the fit started before the target was checked")

    monkeypatch.setattr(fitting.problem, "Problem", no_problem)
    target = tmp_path / "target.png"
    target.write_bytes(content)
    t0 = time.perf_counter()
    assert _fit(fit_scene, target, tmp_path / "out") == 2
    assert time.perf_counter() - t0 < 30
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxerode: error: read_image: ")
    assert str(target) in err and re.search(expect, err), err
    assert not (tmp_path / "out").exists()


def test_the_target_image_checks_pass_a_valid_png(tmp_path):
    from fitting import targets

    path = tmp_path / "ok.png"
    path.write_bytes(_png(16, 8, b"".join(b"\x00" + bytes(range(16)) for _ in range(8))))
    assert targets.png_size(path) == (8, 16)
    image = targets.read_image(path)
    assert image.shape == (8, 16) and image.dtype == np.uint8 and image[0, 15] == 15
    path.write_bytes(_png(16, 8)[:40])
    with pytest.raises(ValueError, match=r"^load_silhouette: cannot read .*ok\.png' as an image: "):
        targets.load_silhouette(path)


# ---------------------------------------------------------------------------------------------
# 8. Fuzzing: mutations of the shipped scenes load or fail with a one-line SceneError.

# Values a mutation puts in place of another: wrong types, zero and signs, non-finite, the edges
# of float32 and int32, long and empty containers, nesting.
ODD_VALUES = [
    0,
    -1,
    1,
    0.0,
    -0.5,
    1.5,
    float("nan"),
    float("inf"),
    float("-inf"),
    1e308,
    -1e308,
    1e-308,
    5e-324,
    1e39,
    1e-39,
    2**31,
    2**63,
    10**30,
    -(2**31),
    True,
    False,
    "",
    "x",
    "sphere",
    "a\nb",
    [],
    [0],
    [1, 2, 3, 4],
    [1.0, 1.0, 1.0],
    [0.0, 0.0],
    [[1, 2], [3, 4]],
    [{}],
    [{"name": "f"}],
    {},
    {"type": "union", "shapes": []},
    {"a": 1},
    [[[[[[[[[[1]]]]]]]]]],
]


def _paths(node, prefix=()):
    """Every place in a scene dict: ``(path, parent, key)``."""
    out = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        out.append((prefix + (k,), node, k))
        out += _paths(v, prefix + (k,))
    return out


def _misspell(word: str, rng: random.Random) -> str:
    if len(word) < 2:
        return word + "x"
    i = rng.randrange(len(word) - 1)
    return rng.choice(
        [
            word[:i] + word[i + 1 :],
            word[:i] + word[i + 1] + word[i] + word[i + 2 :],
            word[:i] + "q" + word[i:],
        ]
    )


def mutate(raw: dict, seed: int, count: int) -> dict:
    """``count`` random mutations of a scene dict (from ``seed``). Most change one value (a number
    scaled to 0, negative, tiny or huge, or replaced by one of ODD_VALUES), so that many mutants
    still load and the checks past the schema are reached too; the others drop a key, misspell
    it, duplicate an entry of an array (of tables), drop one, put a table under a second name, or
    nest a value deeper."""
    rng = random.Random(seed)
    raw = copy.deepcopy(raw)
    for _ in range(count):
        places = _paths(raw)
        leaves = [p for p in places if not isinstance(p[1][p[2]], (dict, list))]
        if rng.random() < 0.6 and leaves:
            path, parent, key = rng.choice(leaves)
        else:
            path, parent, key = rng.choice(places)
        value = parent[key]
        op = rng.randrange(10)
        if op < 3 and isinstance(value, (int, float)) and not isinstance(value, bool):
            parent[key] = value * rng.choice([0, -1, 1e-30, 1e30, 1e300, 1e-300, 1e-3, 0.5, 2, 1000, 2**20])
        elif op < 5:
            parent[key] = copy.deepcopy(rng.choice(ODD_VALUES))
        elif op == 5:
            del parent[key]
        elif op == 6 and isinstance(parent, dict):
            parent[_misspell(str(key), rng)] = parent.pop(key)
        elif op == 7 and isinstance(value, list) and value:
            if rng.random() < 0.5:
                value.append(copy.deepcopy(rng.choice(value)))  # a duplicate entry (or [[table]])
            else:
                value.pop(rng.randrange(len(value)))
        elif op == 8 and isinstance(parent, dict) and isinstance(value, dict):
            parent[rng.choice(list(sc.TOP) + ["copy"])] = copy.deepcopy(value)  # a table twice
        else:
            parent[key] = [value] if rng.random() < 0.5 else {"x": value}
    return raw


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{ " + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + " }"


def dumps(raw: dict) -> str:
    """A scene dict as TOML: every section inline (``grid = { ... }``)."""
    return "".join(f"{json.dumps(str(k))} = {_toml_value(v)}\n" for k, v in raw.items())


def _scenes(paths):
    out = []
    for path in paths:
        with open(path, "rb") as f:
            out.append((os.path.basename(path), os.path.dirname(path), tomllib.load(f)))
    return out


FUZZ_SCENES = _scenes(SHIPPED + EXAMPLES)


@contextlib.contextmanager
def memory_limit(gib: str):
    """JAXERODE_MAX_MEMORY_GB set within (hypothesis's tests cannot take monkeypatch)."""
    old = os.environ.get(sc.MEMORY_ENV)
    os.environ[sc.MEMORY_ENV] = gib
    try:
        yield
    finally:
        if old is None:
            del os.environ[sc.MEMORY_ENV]
        else:
            os.environ[sc.MEMORY_ENV] = old


def _accepts(call, source):
    """``call()`` gives a result or a one-line SceneError starting with ``source``; anything
    else fails the test, with the exception."""
    try:
        return call()
    except sc.SceneError as e:
        msg = str(e)
        assert len(msg.splitlines()) == 1, msg
        assert msg.startswith(f"{source}: "), msg
        return None


@settings(
    max_examples=1000, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck)
)
@given(which=st.integers(0, len(FUZZ_SCENES) - 1), seed=st.integers(0, 2**32 - 1), count=st.integers(1, 3))
def test_fuzz_mutated_scenes_check_or_fail_in_one_line(which, seed, count):
    """check_scene (everything but the arrays) on mutations of every shipped and example scene."""
    name, folder, raw = FUZZ_SCENES[which]
    bad = mutate(raw, seed, count)
    with memory_limit("0.5"):  # huge grids are refused at once
        _accepts(lambda: sc.check_scene(bad, source=name, base_dir=folder), name)


LOAD_SCENES = _scenes(SHIPPED)


@settings(
    max_examples=150, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck)
)
@given(which=st.integers(0, len(LOAD_SCENES) - 1), seed=st.integers(0, 2**32 - 1), count=st.integers(1, 2))
def test_fuzz_mutated_scene_files_load_or_fail_in_one_line(tmp_path_factory, which, seed, count):
    """load_scene (TOML text to arrays) on mutations of the shipped scenes, with TOML-level
    damage too (a duplicated table, deep nesting, a cut file)."""
    name, folder, raw = LOAD_SCENES[which]
    text = dumps(mutate(raw, seed, count))
    rng = random.Random(seed)
    damage = rng.randrange(8)
    if damage == 0:
        text += '"grid" = { shape = [4, 4] }\n'  # a table defined twice
    elif damage == 1:
        text += "deep = " + "[" * 3000 + "]" * 3000 + "\n"
    elif damage == 2:
        text = text[: rng.randrange(len(text))]
    path = tmp_path_factory.mktemp("fuzz") / name
    path.write_text(text)
    with memory_limit("0.25"):  # the shipped scenes need at most 92 MiB (float64)
        _accepts(lambda: sc.load_scene(str(path)), str(path))
