"""What a fit writes: the fitted scene file (TOML), the JSON report and the pictures (loss curve,
target against fit, the fitted mesh or outline). Host side (numpy, scikit-image); written
atomically."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import skimage.draw
import skimage.io

from jaxerode import meshes, outputs
from jaxerode import scene as sc
from jaxerode._files import atomic_write

# ---------------------------------------------------------------------------------------------
# Atomic files (``jaxerode._files.atomic_write``).


def write_json(path: str, data: dict) -> None:
    """``data`` as indented JSON at ``path``, atomically."""

    def w(tmp):
        with open(tmp, "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")

    atomic_write(path, w, make_dirs=True)


def write_text(path: str, text: str) -> None:
    """``text`` at ``path``, atomically."""

    def w(tmp):
        with open(tmp, "w") as f:
            f.write(text)

    atomic_write(path, w, make_dirs=True)


def write_png(path: str, image: np.ndarray) -> None:
    """An 8-bit RGB (or grey) image at ``path``, atomically."""
    atomic_write(path, lambda tmp: skimage.io.imsave(tmp, image, check_contrast=False), make_dirs=True)


# ---------------------------------------------------------------------------------------------
# TOML out.


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else json.dumps(k)


def dumps_toml(raw: dict) -> str:
    """A scene dict as TOML text: top-level sections as ``[section]``, lists of tables as
    ``[[name]]``, deeper tables inline."""
    lines = []
    scalars = {k: v for k, v in raw.items() if not isinstance(v, dict) and not _table_list(v)}
    for k, v in scalars.items():
        lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in raw.items():
        if isinstance(v, dict):
            lines += ["", f"[{_key(k)}]"] + [f"{_key(a)} = {_value(b)}" for a, b in v.items()]
        elif _table_list(v):
            for entry in v:
                lines += ["", f"[[{_key(k)}]]"] + [f"{_key(a)} = {_value(b)}" for a, b in entry.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


def _table_list(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _body_index(scene: sc.Scene, name: str) -> int:
    for i, b in enumerate(scene.bodies):
        if b.name == name:
            return i
    raise KeyError(name)


def fitted_scene(raw: dict, scene: sc.Scene, values: dict, out_dir: str, stem: str = "fitted") -> dict:
    """``raw`` (the scene as parsed TOML) with the fitted ``values`` written in (maps go to
    ``.npy`` files beside it, named from ``stem``); returns the new dict."""
    import copy

    raw = copy.deepcopy(raw)

    def body_tables(law, only=None):
        for i, info in enumerate(scene.bodies):
            has = {"erosion": info.erodes, "acid": info.reacts}.get(law, law in info.laws)
            if has and (only is None or info.name == only):
                yield i, info, raw["bodies"][i].setdefault(law, {})

    for name, value in values.items():
        parts = name.split(".")
        if parts[0] == "bodies" and parts[-1] == "speed":
            raw["bodies"][_body_index(scene, parts[1])]["speed"] = float(value)
            continue
        if parts[0] in ("erosion", "acid") and parts[1] in ("heat", "heat_capacity", "temperature"):
            raw.setdefault("acid", {})[parts[1]] = float(value)
            continue
        if parts[0] in ("erosion", "acid", *(law.name for law in scene.config.laws)) or parts[0] == "bodies":
            law, const, only = (
                (parts[0], parts[1], None) if parts[0] != "bodies" else (parts[2], parts[3], parts[1])
            )
            for _, info, table in body_tables(law, only):
                if const == "tau_c_map":
                    cells = tuple(info.cells)
                    arr = np.asarray(value, float)[tuple(slice(0, n) for n in cells)]
                    arr = np.where(
                        arr >= 0.5 * sc.PROTECTED_TAU_C, 0.0, arr
                    )  # protect regions stay in the scene
                    file = f"{stem}.{info.name}.tau_c.npy"
                    atomic_write(
                        os.path.join(out_dir, file), lambda tmp, a=arr: _save_npy(tmp, a), make_dirs=True
                    )
                    table["tau_c"] = {"file": file}
                else:
                    table[const] = float(value)
            continue
        if parts[0] == "sediment":
            raw.setdefault("sediment", {})[parts[1]] = float(value)
        elif parts[0] == "rigid":
            raw.setdefault("rigid", {})[parts[1]] = float(value)
        elif parts[0] == "fields":
            for f in raw.get("fields", []):
                if f.get("name") == parts[1]:
                    f["kappa"] = float(value)
        elif parts[0] == "fluid":
            if parts[1] == "viscosity":
                raw.setdefault("fluid", {})["viscosity"] = float(value)
            else:
                key = {"buoyancy_density": "alpha", "buoyancy_temperature": "beta"}[parts[1]]
                raw.setdefault("buoyancy", {})[key] = float(value)
    return raw


def _save_npy(path: str, array: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.save(f, array)


def raw_scene(path_or_name: str) -> tuple[dict, str]:
    """A scene file (or built-in name) as the dict TOML gives, and the folder its files are in."""
    import importlib.resources
    import tomllib

    if os.path.isfile(path_or_name):
        with open(path_or_name, "rb") as f:
            return tomllib.load(f), os.path.dirname(os.path.abspath(path_or_name))
    data = (importlib.resources.files("jaxerode") / "scenes" / f"{path_or_name}.toml").read_bytes()
    return tomllib.loads(data.decode("utf-8")), os.fspath(importlib.resources.files("jaxerode") / "scenes")


# ---------------------------------------------------------------------------------------------
# Pictures.


def loss_curve(history, size=(240, 400)) -> np.ndarray:
    """An RGB picture of ``log10(loss)`` against iteration (white background, black axes, blue
    curve; the range is printed in the report)."""
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    pad = 20
    img[pad : h - pad, pad] = 0
    img[h - pad, pad : w - pad] = 0
    y = np.log10(np.maximum(np.asarray(history, float), 1e-300))
    if len(y) < 2:
        return img
    lo, hi = float(y.min()), float(y.max())
    hi = hi if hi > lo else lo + 1.0
    xs = pad + (np.arange(len(y)) / (len(y) - 1)) * (w - 2 * pad - 1)
    ys = (h - pad) - (y - lo) / (hi - lo) * (h - 2 * pad - 1)
    for i in range(len(y) - 1):
        rr, cc = skimage.draw.line(int(ys[i]), int(xs[i]), int(ys[i + 1]), int(xs[i + 1]))
        img[np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)] = (30, 90, 200)
    return img


def _edges(inside: np.ndarray) -> np.ndarray:
    """The cells of a mask on its boundary (inside, with a neighbour outside)."""
    pad = np.pad(inside, 1, mode="edge")
    out = np.zeros_like(inside)
    for axis in (0, 1):
        for shift in (1, -1):
            out |= inside & ~np.roll(pad, shift, axis)[1:-1, 1:-1]
    return out


def points_field(points, bodies, slot: int) -> np.ndarray:
    """A field on body ``slot``'s grid, 1 at the cells holding one of the world ``points`` and -1
    elsewhere (3D: the middle slice across the last axis only, as :func:`outlines` shows it), for
    drawing a ``"points"`` target."""
    from .targets import body_frame

    frame = body_frame(bodies, slot)
    local = (
        (np.asarray(points, float) - np.asarray(frame.translation))
        @ np.asarray(frame.rotation)
        / float(frame.scale)
    )
    idx = np.floor((local - np.asarray(bodies.origin[slot])) / np.asarray(bodies.spacing[slot])).astype(int)
    shape = np.asarray(bodies.shape)
    ok = np.all((idx >= 0) & (idx < shape), axis=1)
    if len(shape) == 3:
        ok &= idx[:, 2] == shape[2] // 2
    out = -np.ones(tuple(shape))
    out[tuple(idx[ok].T)] = 1.0
    return out


def outlines(
    target, fit, start=None, crop: bool = True, scale: int | None = None, target_is_edge: bool = False
) -> np.ndarray:
    """Target, fit and start as one RGB picture. Each is a field positive inside (``-phi`` of a
    level set on a body grid: 2D as x right and y up, 3D by its middle slice across the last axis;
    or a silhouette mask minus 1/2, already in image orientation). The target's inside is filled
    light red, its outline red, the fit's outline green, the start's grey; with ``crop`` the
    picture is cropped to the shapes (a margin of 3 cells) and enlarged to about 400 pixels. With
    ``target_is_edge`` the target is drawn as the cells where it is positive (points on a surface,
    :func:`points_field`), not filled."""

    def image(field):
        f = np.asarray(field, float)
        if f.ndim == 3:
            f = f[:, :, f.shape[2] // 2]
        return (f.T[::-1] if crop else f) > 0

    t, f = image(target), image(fit)
    s = image(start) if start is not None else np.zeros_like(t)
    if crop:
        rows, cols = np.nonzero(t | f | s)
        if rows.size:
            r0, r1 = max(rows.min() - 3, 0), min(rows.max() + 4, t.shape[0])
            c0, c1 = max(cols.min() - 3, 0), min(cols.max() + 4, t.shape[1])
            t, f, s = t[r0:r1, c0:c1], f[r0:r1, c0:c1], s[r0:r1, c0:c1]
    scale = scale or max(1, 400 // max(t.shape))
    up = lambda m: np.kron(m, np.ones((scale, scale), bool))  # noqa: E731
    t, f, s = up(t), up(f), up(s)
    img = np.full(t.shape + (3,), 255, np.uint8)
    if not target_is_edge:
        img[t] = (250, 215, 215)
    img[_edges(s)] = (140, 140, 140)
    img[t if target_is_edge else _edges(t)] = (210, 40, 40)
    img[_edges(f)] = (30, 150, 50)
    return img


def write_loss_plot(path: str, history) -> str:
    """The loss against iteration (log scale, labelled axes) as a PNG: with matplotlib where it
    is installed (the ``plot`` extra), else a plain picture of the curve (no labels). Returns what
    was drawn: ``"matplotlib"`` or ``"plain"``."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        write_png(path, loss_curve(history))
        return "plain"
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.semilogy(range(len(history)), np.maximum(np.asarray(history, float), 1e-300), "o-", ms=3)
    ax.set_xlabel("solver iteration")
    ax.set_ylabel("loss 0.5 |r|^2 (body cells^2)")
    ax.set_title("jaxerode fit")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()

    def w(tmp):
        fig.savefig(tmp, format="png")

    atomic_write(path, w)
    plt.close(fig)
    return "matplotlib"


def write_shape(bodies, slot: int, path_stem: str) -> str:
    """The body's surface: an OBJ mesh in 3D, an SVG outline in 2D (world coordinates); returns the
    path written."""
    phi, grid, frame = outputs.body_view(bodies, slot)
    if phi.ndim == 3:
        path = path_stem + ".obj"
        meshes.export_mesh(meshes.marching_cubes(phi, grid, frame), path)
        return path
    curves = meshes.contours(phi, grid, frame)
    pts = np.concatenate(curves) if curves else np.zeros((1, 2))
    lo, hi = pts.min(0), pts.max(0)
    margin = 0.1 * float(max(hi - lo)) + 1e-9
    path = path_stem + ".svg"
    meshes.write_svg(curves, path, ((lo[0] - margin, lo[1] - margin), (hi[0] + margin, hi[1] + margin)))
    return path
