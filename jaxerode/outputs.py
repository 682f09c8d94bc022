"""What a run writes: frame files, previews, body meshes and outlines, checkpoints, the summary.

Host-side NumPy on states fetched from the device; nothing here is jitted into the step or
differentiated. One numbering for every per-frame file: ``<stem>_<frame:05d>.<ext>`` with the frame
counted from 0 (the initial state). :class:`OutputFolder` owns a run's folder: a lock against two
runs in one folder, the refusal to mix two scenes' outputs, the clean-up of a killed run's
temporary files, and atomic writes. The on-disk formats are documented in ``docs/scenes.md``.
"""

from __future__ import annotations

import functools
import glob
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np

from . import bodies as solid
from . import _world as world
from ._files import atomic_write
from ._frame import Frame
from ._grid import Grid
from .laws import surface_laws
from .scene import Scene, SceneError


CHECKPOINT = "checkpoint.npz"
SUMMARY = "summary.json"
LOCK = ".jaxerode.lock"
# The folders and files a run writes; --overwrite removes these and nothing else.
VTK_DIR = "vtk"
PVD = "series.pvd"
VIDEO = "preview.gif"
OUTPUT_DIRS = ("frames", "preview", "meshes", "contours", VTK_DIR)
OUTPUT_FILES = (SUMMARY, CHECKPOINT, PVD, VIDEO)


def frame_name(stem: str, frame: int, ext: str) -> str:
    """The file name of frame ``frame`` (0 is the initial state): ``<stem>_<frame:05d>.<ext>``."""
    return f"{stem}_{frame:05d}.{ext}"


# ---------------------------------------------------------------------------------------------
# Files.


def _save_npz(path: str, arrays: dict, compress: bool) -> None:
    def write(tmp):
        with open(tmp, "wb") as f:
            (np.savez_compressed if compress else np.savez)(f, **arrays)

    atomic_write(path, write)


def _save_json(path: str, data: dict) -> None:
    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1)
            f.write("\n")

    atomic_write(path, write)


def _leaf_name(path) -> str:
    parts = []
    for k in path:
        if isinstance(k, jax.tree_util.GetAttrKey):
            parts.append(k.name)
        elif isinstance(k, jax.tree_util.SequenceKey):
            parts.append(str(k.idx))
        elif isinstance(k, jax.tree_util.DictKey):
            parts.append(str(k.key))
        else:
            parts.append(str(k))
    return ".".join(parts)


def save_checkpoint(path: str, state: world.State, meta: dict) -> None:
    """Write every leaf of ``state`` (named by its path: ``u.0``, ``scalars.smoke``, ``t``, ...) and
    ``meta`` (JSON, under ``__meta__``) to ``path`` atomically."""
    leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(state))[0]
    arrays = {_leaf_name(p): np.asarray(x) for p, x in leaves}
    arrays["__meta__"] = np.asarray(json.dumps(meta))
    _save_npz(path, arrays, compress=False)


def load_checkpoint(path: str, template: world.State) -> tuple[world.State, dict]:
    """Read a checkpoint into the structure, shapes and dtypes of ``template``; returns ``(state, meta)``.

    Raises :class:`~jaxerode.scene.SceneError` when the file does not fit the template.
    """
    with np.load(path) as data:
        leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
        out = []
        for p, ref in leaves:
            name = _leaf_name(p)
            if name not in data:
                raise SceneError(f"{path}: checkpoint has no {name!r}; it was written by a different scene")
            x = data[name]
            if x.shape != ref.shape:
                raise SceneError(
                    f"{path}: checkpoint leaf {name!r} has shape {x.shape}, the scene needs {ref.shape}"
                )
            out.append(jnp.asarray(x, ref.dtype))
        meta = json.loads(str(data["__meta__"])) if "__meta__" in data else {}
    return jax.tree_util.tree_unflatten(treedef, out), meta


def _cell_velocity(host: world.State, grid) -> list[np.ndarray]:
    """MAC faces averaged to cell centres, one array per axis (length/s)."""
    out = []
    for a, ua in enumerate(host.u):
        ua = np.asarray(ua)
        if grid.periodic[a]:
            out.append(0.5 * (ua + np.roll(ua, -1, axis=a)))
        else:
            n = ua.shape[a]
            out.append(0.5 * (np.take(ua, range(1, n), axis=a) + np.take(ua, range(n - 1), axis=a)))
    return out


def frame_arrays(host: world.State, scene: Scene, frame: int) -> dict[str, np.ndarray]:
    """The arrays of one frame file (see docs/scenes.md, "Frame files")."""
    out = {"t": np.asarray(host.t), "step": np.asarray(host.step), "frame": np.asarray(frame)}
    fields = scene.output.fields
    for name in scene.config.scalar_names:
        if name in fields:
            out[name] = np.asarray(host.scalars[name])
    if "pressure" in fields:
        out["pressure"] = np.asarray(host.pressure)
    if "velocity" in fields:
        for a, uc in enumerate(_cell_velocity(host, scene.config.grid)):
            out[f"u_{'xyz'[a]}"] = uc
        for a, ua in enumerate(host.u):
            out[f"face_{'xyz'[a]}"] = np.asarray(ua)
    if "bodies" in fields and host.bodies is not None:
        b = host.bodies
        for info in scene.bodies:
            i, pre = info.slot, f"bodies/{info.name}/"
            out[pre + "phi"] = np.asarray(b.phi[i])
            out[pre + "density"] = np.asarray(b.density[i])
            out[pre + "spacing"] = np.asarray(b.spacing[i])
            out[pre + "origin"] = np.asarray(b.origin[i])
            out[pre + "rotation"] = np.asarray(b.frame.rotation[i])
            out[pre + "translation"] = np.asarray(b.frame.translation[i])
            out[pre + "scale"] = np.asarray(b.frame.scale[i])
            out[pre + "velocity"] = np.asarray(b.velocity[i])
            out[pre + "angular_velocity"] = np.asarray(b.angular_velocity[i])
            out[pre + "active"] = np.asarray(b.active[i])
    if host.bubbles is not None:
        alive = np.asarray(host.bubbles.alive)
        out["bubbles/x"] = np.asarray(host.bubbles.x)[alive]
        out["bubbles/age"] = np.asarray(host.bubbles.age)[alive]
    return out


# ---------------------------------------------------------------------------------------------
# Bodies: their grids, meshes, contours and mass properties on the host.


def body_view(bodies: solid.Bodies, slot: int) -> tuple[np.ndarray, Grid, Frame]:
    """One body of a (host) stack: its phi (local length, the stack's shape), its grid in local
    coordinates and its frame (local -> world)."""
    b = jax.device_get(bodies)
    grid = Grid(
        b.shape, tuple(np.asarray(b.spacing[slot], np.float64)), tuple(np.asarray(b.origin[slot], np.float64))
    )
    frame = jax.tree.map(lambda a: np.asarray(a[slot], np.float64), b.frame)
    return np.asarray(b.phi[slot], np.float64), grid, frame


def _domain_bounds(grid) -> tuple[tuple[float, float], tuple[float, float]]:
    """The world rectangle a preview shows: the domain's first two axes."""
    lo = grid.origin[:2]
    return (lo[0], lo[1]), (lo[0] + grid.size[0], lo[1] + grid.size[1])


@functools.partial(jax.jit, static_argnames=("config",))
def _solid_phi(t, bodies, config):
    """Signed distance of every solid (obstacles and bodies) at the fluid's cell centres."""
    return world.obstacle_fields(config, t, jnp.result_type(float), bodies)[0]


@functools.partial(jax.jit, static_argnames=("config",))
def _bodies_phi(bodies, config):
    """Signed distance of the union of the bodies at the fluid's cell centres (world length)."""
    return solid.union_distance(bodies, config.grid.cell_centres(jnp.result_type(float)))[0]


@functools.partial(jax.jit, static_argnames=("method",))
def _mass_properties(bodies, method):
    return solid.mass_properties(bodies, method)


def body_contours(host: world.State, scene: Scene) -> list[np.ndarray]:
    """The bodies' outlines as world polylines, as the previews draw them: in 2D each body's zero
    level on its own grid; in 3D the zero level of the union of the bodies on the fluid grid, seen
    along z as the preview is (its minimum along z for ``projection = "max"``, else the middle slice)."""
    from . import meshes  # scikit-image and trimesh: only for scenes with bodies

    if host.bodies is None or not scene.bodies:
        return []
    active = np.asarray(host.bodies.active)
    g = scene.config.grid
    if g.ndim == 2:
        curves = []
        for info in scene.bodies:
            if active[info.slot]:
                phi, grid, frame = body_view(host.bodies, info.slot)
                curves += meshes.contours(phi, grid, frame)
        return curves
    phi = np.asarray(_bodies_phi(host.bodies, config=scene.config), np.float64)
    flat = -_flatten(-phi, scene)  # a silhouette is the minimum of phi where the preview takes a maximum
    return meshes.contours(flat, Grid(g.shape[:2], g.spacing[:2], g.origin[:2]))


def body_records(host: world.State, scene: Scene) -> dict:
    """Per body: world volume (length^d), mass and centre of mass (world length), equations (3)-(5)."""
    if host.bodies is None or not scene.bodies:
        return {}
    mp = jax.device_get(_mass_properties(host.bodies, method=scene.output.mass_properties))
    return {
        b.name: {
            "volume": float(mp.volume[b.slot]),
            "mass": float(mp.mass[b.slot]),
            "centre": [float(c) for c in mp.centre[b.slot]],
        }
        for b in scene.bodies
    }


def write_body_outputs(host: world.State, scene: Scene, out_dir: str, frame: int) -> list[str]:
    """The frame's body files: in 3D one mesh per active body (marching cubes in world coordinates)
    ``meshes/<name>_<frame:05d>.<mesh_format>`` (none for a body with no surface left); in 2D one
    SVG of every body's contours, ``contours/frame_<frame:05d>.svg``. Returns the paths written."""
    from . import meshes

    if host.bodies is None or not scene.bodies:
        return []
    g = scene.config.grid
    written = []
    if g.ndim == 2:
        path = os.path.join(out_dir, "contours", frame_name("frame", frame, "svg"))
        meshes.write_svg(body_contours(host, scene), path, _domain_bounds(g))
        return [path]
    active = np.asarray(host.bodies.active)
    for info in scene.bodies:
        if not active[info.slot]:
            continue
        phi, grid, fr = body_view(host.bodies, info.slot)
        mesh = meshes.marching_cubes(phi, grid, fr)
        if len(mesh.faces) == 0:
            continue
        path = os.path.join(out_dir, "meshes", frame_name(info.name, frame, scene.output.mesh_format))
        meshes.export_mesh(mesh, path)
        written.append(path)
    return written


# ---------------------------------------------------------------------------------------------
# Previews.

# Colour maps as evenly spaced control points (matplotlib's inferno and viridis at tenths, a
# blue-white-red diverging map for signed fields); linear in between.
_COLORMAPS = {
    "inferno": [
        "000004",
        "160b39",
        "420a68",
        "6a176e",
        "932667",
        "bc3754",
        "dd513a",
        "f37819",
        "fca50a",
        "f6d746",
        "fcffa4",
    ],
    "viridis": [
        "440154",
        "482878",
        "3e4989",
        "31688e",
        "26828e",
        "1f9e89",
        "35b779",
        "6ece58",
        "b5de2b",
        "fde725",
    ],
    "gray": ["000000", "ffffff"],
    "coolwarm": ["3b4cc0", "7b9ff9", "c0d4f5", "dddddd", "f2cbb7", "ee8468", "b40426"],
}
_SOLID_GREY = np.array([128.0, 128.0, 128.0])
# The bodies' outlines on the previews (a colour none of the colour maps produces).
CONTOUR_COLOR = (0, 255, 255)
# Bubbles (paper 7) on the previews.
BUBBLE_COLOR = (255, 255, 255)


def draw_bubbles(img: np.ndarray, x: np.ndarray, bounds, size: int, color=BUBBLE_COLOR) -> np.ndarray:
    """Dots of ``size`` x ``size`` pixels at the world points ``x`` (``(n, d)``, the first two axes
    drawn, y up) on a copy of the preview ``img`` showing ``bounds``; points outside are skipped."""
    out = np.array(img)
    if len(x) == 0:
        return out
    (x0, y0), (x1, y1) = bounds
    rows, cols = out.shape[:2]
    c = np.floor((x[:, 0] - x0) / (x1 - x0) * cols - 0.5 * (size - 1)).astype(np.int64)
    r = np.floor((y1 - x[:, 1]) / (y1 - y0) * rows - 0.5 * (size - 1)).astype(np.int64)
    for dr in range(size):
        for dc in range(size):
            rr, cc = r + dr, c + dc
            ok = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
            out[rr[ok], cc[ok]] = color
    return out


def colormap(values: np.ndarray, name: str, low: float, high: float) -> np.ndarray:
    """Map ``values`` linearly from [low, high] onto a colour map; returns uint8 RGB (``shape + (3,)``)."""
    pts = np.array([[int(c[i : i + 2], 16) for i in (0, 2, 4)] for c in _COLORMAPS[name]], float)
    s = np.clip((np.nan_to_num(values, nan=low) - low) / (high - low), 0.0, 1.0) * (len(pts) - 1)
    i = np.minimum(np.floor(s).astype(int), len(pts) - 2)
    f = (s - i)[..., None]
    return ((1 - f) * pts[i] + f * pts[i + 1]).round().astype(np.uint8)


def preview_field(host: world.State, scene: Scene) -> np.ndarray:
    """The 2D array drawn in a preview, indexed ``[x, y]``: the field itself in 2D; in 3D its maximum
    along z (``projection = "max"``) or its middle z slice (``"mid"``, and always for pressure)."""
    name, g = scene.output.preview, scene.config.grid
    if name == "pressure":
        f = np.asarray(host.pressure)
    elif name in ("speed", "vorticity"):
        uc = _cell_velocity(host, g)
        if name == "speed":
            f = np.sqrt(sum(c * c for c in uc))
        else:
            f = np.gradient(uc[1], g.spacing[0], axis=0) - np.gradient(uc[0], g.spacing[1], axis=1)
    else:
        f = np.asarray(host.scalars[name])
    return _flatten(f, scene)


def _flatten(f: np.ndarray, scene: Scene) -> np.ndarray:
    """A 3D cell array seen along z as the preview settings say; a 2D one as it is."""
    if f.ndim == 2:
        return f
    if scene.output.projection == "max" and scene.output.preview != "pressure":
        return f.max(axis=2)
    return f[:, :, f.shape[2] // 2]


def preview_image(host: world.State, scene: Scene) -> np.ndarray:
    """The preview of a frame: uint8 RGB, y up, obstacles and bodies blended in grey, the bodies'
    outlines (:func:`body_contours`) drawn in ``CONTOUR_COLOR``, ``preview_scale`` pixels per cell."""
    out, g = scene.output, scene.config.grid
    if out.preview is None:
        raise ValueError('preview_image: the scene\'s output.preview is "none"')
    f = preview_field(host, scene)
    if out.preview_range is not None:
        low, high = out.preview_range
    elif out.colormap == "coolwarm":
        m = float(np.nanmax(np.abs(f))) if f.size else 0.0
        low, high = -m, m
    else:
        low, high = float(np.nanmin(f)), float(np.nanmax(f))
    if not high - low > 1e-12 * max(1.0, abs(high)):
        high = low + 1.0  # a uniform field: any range draws it
    rgb = colormap(f, out.colormap, low, high).astype(float)
    if scene.config.obstacles or host.bodies is not None:
        phi = _solid_phi(jnp.asarray(host.t), host.bodies, config=scene.config)
        # Coverage ramps over one cell across the surface, like the solver's fluid fractions.
        cover = _flatten(np.clip(0.5 - np.asarray(phi) / g.min_spacing, 0.0, 1.0), scene)
        rgb = (1 - cover[..., None]) * rgb + cover[..., None] * _SOLID_GREY
    img = np.transpose(rgb, (1, 0, 2))[::-1]  # [x, y] -> rows of y, top row highest
    k = out.preview_scale
    img = np.repeat(np.repeat(img, k, axis=0), k, axis=1).round().astype(np.uint8)
    curves = body_contours(host, scene)
    if curves:
        from .meshes import draw_contours

        img = draw_contours(img, curves, _domain_bounds(g), CONTOUR_COLOR)
    if host.bubbles is not None:
        alive = np.asarray(host.bubbles.alive)
        img = draw_bubbles(img, np.asarray(host.bubbles.x)[alive], _domain_bounds(g), max(1, k // 4))
    return img


def _save_png(path: str, img: np.ndarray) -> None:
    import skimage.io  # only the outer loop needs it

    atomic_write(path, lambda tmp: skimage.io.imsave(tmp, img, check_contrast=False))


# ---------------------------------------------------------------------------------------------
# Progress.


# ---------------------------------------------------------------------------------------------
# The loop.


def frame_record(
    host: world.State, scene: Scene, frame: int, n: int, dt: float, peak: float, ls_peak=0.0
) -> dict:
    """One entry of the summary's ``per_frame``: time, steps, CFL numbers, solver statistics, the
    fields' integrals (field x length^d) and, where present, the bodies' mass properties and each
    surface law's own entries (:meth:`jaxerode.laws.SurfaceLaw.record`: the sediment budget, the
    bubble counts, ...)."""
    vol = scene.config.grid.cell_volume
    extra = {}
    if scene.bodies:
        extra = {"levelset_cfl": float(ls_peak), "bodies": body_records(host, scene)}
    for law in surface_laws(scene.config):
        extra.update(law.record(host, scene, extra.get("bodies", {})))
    return {
        "frame": frame,
        "t": float(host.t),
        "step": int(host.step),
        "substeps": n,
        "dt": dt,
        "cfl": float(host.cfl),
        "max_cfl": peak,
        "pressure_iterations": int(host.pressure_iterations),
        "pressure_residual": float(host.pressure_residual),
        "unconverged_solves": [int(c) for c in np.asarray(host.unconverged)],
        "integrals": {
            name: float(np.sum(host.scalars[name], dtype=np.float64) * vol)
            for name in scene.config.scalar_names
        },
        **extra,
    }


# ---------------------------------------------------------------------------------------------
# The output folder.


class OutputError(RuntimeError):
    """An output folder a run may not write into (another run's lock, another scene's outputs)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


class OutputFolder:
    """A run's output folder (see the module docstring): open with :meth:`open`, write frames and
    checkpoints, and :meth:`close` to release the lock.

    Args:
        scene: the scene whose outputs go here.
        path: the folder (created).
        resume: the run continues the folder's checkpoint (its outputs are kept).
        overwrite: remove another scene's outputs instead of refusing.
    """

    def __init__(
        self, scene: Scene, path: str | os.PathLike, *, resume: bool = False, overwrite: bool = False
    ):
        self.scene, self.path = scene, os.fspath(path)
        self.splits: list[dict] = []  # the bodies' splits so far (the checkpoint carries them)
        self.resume, self.overwrite = resume, overwrite
        self.frames_dir = os.path.join(self.path, "frames")
        self.preview_dir = os.path.join(self.path, "preview")
        self.checkpoint = os.path.join(self.path, CHECKPOINT)
        self.summary = os.path.join(self.path, SUMMARY)
        self._lock = os.path.join(self.path, LOCK)
        self._locked = False

    # -- opening ---------------------------------------------------------------------------

    def open(self) -> "OutputFolder":
        """Create the folder, take its lock, remove stale temporary files and check that it holds
        no other scene's outputs (:class:`OutputError` otherwise). Where the run does not resume,
        the outputs of an earlier run are removed, so no stale frame survives a shorter run."""
        os.makedirs(self.path, exist_ok=True)
        self._take_lock()
        try:
            self._remove_temporaries()
            owner = self._owner()
            if self.resume and owner != self.scene.fingerprint and os.path.exists(self.checkpoint):
                if not self.overwrite:
                    raise OutputError(
                        f"{self.checkpoint}: written by a different scene (or one changed since); "
                        "run without --resume and with --overwrite to start over"
                    )
                self.resume = False
            if owner is not None and owner != self.scene.fingerprint and not self.overwrite:
                raise OutputError(
                    f"{self.path}: holds the outputs of another scene ({self._owner_name()}); "
                    "choose another --out folder, or pass --overwrite to replace them"
                )
            if not self.resume or owner != self.scene.fingerprint:
                self._clear()
            for d in self._dirs():
                os.makedirs(d, exist_ok=True)
        except BaseException:
            self.close()
            raise
        return self

    def _dirs(self) -> list[str]:
        dirs = [self.frames_dir]
        if self.scene.output.preview is not None:
            dirs.append(self.preview_dir)
        if self.scene.bodies:
            dirs.append(os.path.join(self.path, "contours" if self.scene.config.grid.ndim == 2 else "meshes"))
        return dirs

    def _take_lock(self) -> None:
        for _ in range(2):
            try:
                fd = os.open(self._lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    with open(self._lock) as f:
                        pid = int(f.read().strip() or 0)
                except (OSError, ValueError):
                    pid = 0
                if pid and pid != os.getpid() and _pid_alive(pid):
                    raise OutputError(
                        f"{self.path}: another run (process {pid}) is writing here; wait for it or "
                        f"choose another --out folder (remove {self._lock} if that process is not jaxerode)"
                    ) from None
                os.remove(self._lock)  # left by a run that was killed
                continue
            with os.fdopen(fd, "w") as f:
                f.write(f"{os.getpid()}\n")
            self._locked = True
            return
        raise OutputError(f"{self.path}: cannot take the lock {self._lock}")

    def _remove_temporaries(self) -> None:
        """Temporary twins (``.tmp-*``, see :func:`jaxerode._files.atomic_write`) a killed run left."""
        for d in (self.path, *(os.path.join(self.path, n) for n in OUTPUT_DIRS)):
            for tmp in glob.glob(os.path.join(d, ".tmp-*")):
                os.remove(tmp)

    def _owner(self) -> str | None:
        """The fingerprint of the scene whose outputs the folder holds; None when it holds none,
        ``""`` when they are of a scene that cannot be told (an older summary)."""
        for path, read in ((self.summary, self._read_summary), (self.checkpoint, self._read_meta)):
            if os.path.exists(path):
                return read(path).get("fingerprint", "")
        if any(
            os.path.isdir(os.path.join(self.path, d)) and os.listdir(os.path.join(self.path, d))
            for d in OUTPUT_DIRS
        ):
            return ""
        return None

    def _owner_name(self) -> str:
        data = self._read_summary(self.summary) if os.path.exists(self.summary) else {}
        if not data and os.path.exists(self.checkpoint):
            data = self._read_meta(self.checkpoint)
        return f"scene {data['scene']!r}" if data.get("scene") else "unknown scene"

    @staticmethod
    def _read_summary(path) -> dict:
        try:
            with open(path) as f:
                data = json.load(f)
            return data if isinstance(data, dict) else {}
        except (OSError, ValueError):
            return {}

    @staticmethod
    def _read_meta(path) -> dict:
        try:
            with np.load(path) as data:
                return json.loads(str(data["__meta__"])) if "__meta__" in data else {}
        except (OSError, ValueError, KeyError):
            return {}

    def _clear(self) -> None:
        for d in OUTPUT_DIRS:
            shutil.rmtree(os.path.join(self.path, d), ignore_errors=True)
        for name in OUTPUT_FILES:
            p = os.path.join(self.path, name)
            if os.path.exists(p):
                os.remove(p)

    def close(self) -> None:
        """Release the lock (the outputs stay)."""
        if self._locked:
            try:
                os.remove(self._lock)
            except FileNotFoundError:
                pass
            self._locked = False

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    # -- writing ---------------------------------------------------------------------------

    def write_frame(self, host: world.State, frame: int) -> None:
        """Frame ``frame``'s files: its arrays, its preview and its body meshes or outlines."""
        scene = self.scene
        _save_npz(
            os.path.join(self.frames_dir, frame_name("frame", frame, "npz")),
            frame_arrays(host, scene, frame),
            compress=True,
        )
        if scene.output.preview is not None:
            _save_png(
                os.path.join(self.preview_dir, frame_name("frame", frame, "png")), preview_image(host, scene)
            )
        write_body_outputs(host, scene, self.path, frame)
        if scene.output.vtk:
            write_vtk_frame(host, scene, self.path, frame)

    def finish(self) -> list[str]:
        """The files made of every frame at the end of a run (also of a failed one): the
        ``series.pvd`` of the VTK frames and the video of the previews. Returns their paths."""
        out, scene = [], self.scene
        if scene.output.vtk:
            out.append(write_pvd(self.path, scene.frame_dt))
        if scene.output.video and scene.output.preview is not None:
            video = write_video(self.path, scene.output.video_fps)
            if video is not None:
                out.append(video)
        return out

    def save_checkpoint(self, state: world.State, frame: int, records: list) -> None:
        """The state after frame ``frame`` and the summary records so far (``--resume`` reads them)."""
        save_checkpoint(self.checkpoint, state, self.meta(frame, records))

    def meta(self, frame: int, records: list) -> dict:
        return {
            "frame": frame,
            "fingerprint": self.scene.fingerprint,
            "scene": self.scene.name,
            "records": records,
            "splits": list(self.splits),
        }

    def load_checkpoint(self, relayout=None) -> tuple[world.State, int, list] | None:
        """``(state, frame, records)`` of the folder's checkpoint, or None when there is none;
        :class:`~jaxerode.scene.SceneError` when another scene wrote it. Bodies that split before
        the checkpoint are laid out again first (``relayout(scene, split_records) -> scene``), so
        that the checkpoint's bodies fit ``self.scene``."""
        if not os.path.exists(self.checkpoint):
            return None
        with np.load(self.checkpoint) as data:
            early = json.loads(str(data["__meta__"])) if "__meta__" in data else {}
        splits = [r for r in early.get("splits", []) if int(r["frame"]) <= int(early.get("frame", -1))]
        if splits and relayout is not None and early.get("fingerprint") == self.scene.fingerprint:
            self.scene = relayout(self.scene, splits)
            self.splits = list(splits)
        state, m = load_checkpoint(self.checkpoint, self.scene.state)
        if m.get("fingerprint") != self.scene.fingerprint:
            raise SceneError(
                f"{self.checkpoint}: written by a different scene (or one changed since); "
                "run without --resume to start over"
            )
        done = int(m["frame"])
        return state, done, list(m["records"])[: done + 1]

    def write_summary(self, summary: dict) -> None:
        """``summary.json``, atomically."""
        _save_json(self.summary, summary)


# ---------------------------------------------------------------------------------------------
# ParaView: VTK image data per frame and a .pvd series.

_VTK_TYPES = {np.dtype(np.float32): "Float32", np.dtype(np.float64): "Float64", np.dtype(np.uint8): "UInt8"}


def _save_text(path: str, text: str) -> None:
    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)

    atomic_write(path, write)


def _vtk_array(name: str, values: np.ndarray, components: int = 1) -> str:
    """A ``DataArray`` in VTK's inline binary form: base64 of a UInt64 byte count and the raw
    little-endian values (``values`` already in VTK's point order, x fastest)."""
    import base64

    values = np.ascontiguousarray(values)
    if values.dtype not in _VTK_TYPES:
        values = values.astype(np.float64)
    raw = values.astype(values.dtype.newbyteorder("<"), copy=False).tobytes()
    blob = base64.b64encode(np.uint64(len(raw)).tobytes() + raw).decode("ascii")
    return (
        f'<DataArray type="{_VTK_TYPES[values.dtype]}" Name="{name}" NumberOfComponents="{components}" '
        f'format="binary">{blob}</DataArray>'
    )


def _vtk_order(a: np.ndarray) -> np.ndarray:
    """A grid array indexed ``[x, y(, z)]`` in VTK's order (x fastest)."""
    return np.asarray(a).ravel(order="F")


def _vtk_vector(components) -> np.ndarray:
    """Per-axis arrays as VTK 3-vectors (a zero z in 2D), one row per point or cell."""
    comps = [_vtk_order(c) for c in components]
    while len(comps) < 3:
        comps.append(np.zeros_like(comps[0]))
    return np.stack(comps, axis=1)


def _image_data(shape, origin, spacing, direction, cell_arrays=(), point_arrays=(), cells=True) -> str:
    """A VTK ``ImageData`` file's text. With ``cells`` the arrays of ``shape`` live on its cells
    (the points are the cell corners), otherwise on its points."""
    n = [int(s) for s in shape] + [1] * (3 - len(shape))
    ext = " ".join(f"0 {max(k if cells else k - 1, 0)}" for k in n)
    if len(shape) == 2:
        ext = ext.rsplit(" ", 2)[0] + " 0 0"
    o = list(origin) + [0.0] * (3 - len(origin))
    h = list(spacing) + [1.0] * (3 - len(spacing))
    num = lambda xs: " ".join(repr(float(x)) for x in xs)  # noqa: E731
    body = "".join(cell_arrays)
    pts = "".join(point_arrays)
    return (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n'
        f'<ImageData WholeExtent="{ext}" Origin="{num(o)}" Spacing="{num(h)}" Direction="{num(direction)}">\n'
        f'<Piece Extent="{ext}">\n<PointData>{pts}</PointData>\n<CellData>{body}</CellData>\n'
        "</Piece>\n</ImageData>\n</VTKFile>\n"
    )


def _direction(rotation) -> list[float]:
    """A rotation matrix (2x2 or 3x3) as VTK's row-major 3x3 ``Direction``."""
    r = np.eye(3)
    rot = np.asarray(rotation, np.float64)
    r[: rot.shape[0], : rot.shape[1]] = rot
    return list(r.ravel())


def vtk_frame(host: world.State, scene: Scene) -> dict[str, str]:
    """One frame as VTK image data, by part name: ``"fluid"`` (cell data on the fluid grid: every
    scalar field, ``pressure``, the cell-centred ``velocity`` and, with solids, ``solid_phi``, the
    signed distance of the obstacles and bodies, world length) and one part per active body (point
    data at its level set's samples, placed by its frame: ``phi``, world length, and
    ``density``, mass/length^d)."""
    g = scene.config.grid
    cell = [_vtk_array(n, _vtk_order(host.scalars[n])) for n in scene.config.scalar_names]
    cell.append(_vtk_array("pressure", _vtk_order(host.pressure)))
    cell.append(_vtk_array("velocity", _vtk_vector(_cell_velocity(host, g)), 3))
    if scene.config.obstacles or host.bodies is not None:
        phi = np.asarray(_solid_phi(jnp.asarray(host.t), host.bodies, config=scene.config))
        cell.append(_vtk_array("solid_phi", _vtk_order(phi)))
    parts = {"fluid": _image_data(g.shape, g.origin, g.spacing, _direction(np.eye(g.ndim)), cell)}
    if host.bodies is not None:
        active = np.asarray(host.bodies.active)
        for info in scene.bodies:
            if not active[info.slot]:
                continue
            phi, grid, fr = body_view(host.bodies, info.slot)
            rot, s = np.asarray(fr.rotation), float(fr.scale)
            first = np.asarray(grid.origin) + 0.5 * np.asarray(grid.spacing)  # phi lives at cell centres
            origin = s * rot @ first + np.asarray(fr.translation)
            density = np.asarray(host.bodies.density[info.slot])
            pts = [_vtk_array("phi", _vtk_order(s * phi)), _vtk_array("density", _vtk_order(density))]
            parts[info.name] = _image_data(
                phi.shape,
                origin,
                s * np.asarray(grid.spacing),
                _direction(rot),
                point_arrays=pts,
                cells=False,
            )
    return parts


def write_vtk_frame(host: world.State, scene: Scene, out_dir: str, frame: int) -> list[str]:
    """The frame's ``vtk/<part>_<frame:05d>.vti`` files (see :func:`vtk_frame`); the paths."""
    written = []
    os.makedirs(os.path.join(out_dir, VTK_DIR), exist_ok=True)
    for part, text in vtk_frame(host, scene).items():
        path = os.path.join(out_dir, VTK_DIR, frame_name(part, frame, "vti"))
        _save_text(path, text)
        written.append(path)
    return written


def write_pvd(out_dir: str, frame_dt: float) -> str:
    """``series.pvd``: every ``vtk/*.vti`` in ``out_dir`` as a time series (frame k at
    ``k * frame_dt`` seconds), one ``part`` per body and the fluid as part 0, for ParaView."""
    files = sorted(glob.glob(os.path.join(out_dir, VTK_DIR, "*.vti")))
    entries, parts = [], {"fluid": 0}
    for path in files:
        stem = os.path.basename(path)[: -len(".vti")]
        part, _, number = stem.rpartition("_")
        if not number.isdigit():
            continue
        index = parts.setdefault(part, len(parts))
        t = int(number) * frame_dt
        entries.append((t, index, part, f"{VTK_DIR}/{os.path.basename(path)}"))
    lines = ['<?xml version="1.0"?>', '<VTKFile type="Collection" version="1.0">', "<Collection>"]
    for t, index, part, rel in sorted(entries):
        lines.append(f'<DataSet timestep="{t!r}" part="{index}" name="{part}" file="{rel}"/>')
    lines += ["</Collection>", "</VTKFile>", ""]
    path = os.path.join(out_dir, PVD)
    _save_text(path, "\n".join(lines))
    return path


def write_video(out_dir: str, fps: float) -> str | None:
    """``preview.gif``: the run's previews (``preview/frame_*.png``, in frame order) as a looping
    animation at ``fps`` frames per second; None when there are fewer than two."""
    import imageio.v3 as iio  # only the end of a run needs it

    frames = sorted(glob.glob(os.path.join(out_dir, "preview", "frame_*.png")))
    if len(frames) < 2:
        return None
    images = [iio.imread(p)[..., :3] for p in frames]
    path = os.path.join(out_dir, VIDEO)
    duration_ms = 1000.0 / fps
    atomic_write(
        path, lambda tmp: iio.imwrite(tmp, np.stack(images), extension=".gif", duration=duration_ms, loop=0)
    )
    return path
