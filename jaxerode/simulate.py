"""The outer loop of a scene: frames, adaptive substeps, outputs and checkpoints.

Plain Python around one jitted function; nothing here is differentiated (use ``jaxerode.rollout``
for that). Per output frame of ``frame_dt`` seconds the loop picks the number of substeps from the
stability bounds of :mod:`jaxerode.timestep` (the rule ``fitting`` repeats) and takes them in a
single call whose step count is a traced argument (``lax.fori_loop``), so a change of ``n`` never
recompiles. The on-disk formats are documented in ``docs/scenes.md``.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import bodies as solid
from . import world
from .files import atomic_write
from .frame import Frame
from .grid import Grid
from .phenomena import sediment as sediment_law
from .scene import Scene, SceneError, check_fixed_dt
from .timestep import (  # noqa: F401 (the bounds are physics; simulate.* keeps their old names)
    _fluid_substeps,
    _phenomena,
    advance,
    levelset_limit,
    levelset_rates,
    settling_bound,
    speed_bound,
    substeps,
    surface_speeds,
)

CHECKPOINT = "checkpoint.npz"
SUMMARY = "summary.json"


class SimulationError(RuntimeError):
    """A run that went unstable: a NaN or infinity in a field, or a CFL number past the limit.

    Attributes:
        field: the field that failed (``velocity``, ``pressure``, a scalar name or ``bodies``).
        step: the step at which it failed (counting from 0, like ``State.step`` before the step).
    """

    def __init__(self, message: str, field: str, step: int):
        super().__init__(message)
        self.field = field
        self.step = step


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
    ``meshes/<name>_<frame:04d>.<mesh_format>`` (none for a body with no surface left); in 2D one
    SVG of every body's contours, ``contours/frame_<frame:04d>.svg``. Returns the paths written."""
    from . import meshes

    if host.bodies is None or not scene.bodies:
        return []
    g = scene.config.grid
    written = []
    if g.ndim == 2:
        path = os.path.join(out_dir, "contours", f"frame_{frame:04d}.svg")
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
        path = os.path.join(out_dir, "meshes", f"{info.name}_{frame:04d}.{scene.output.mesh_format}")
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


class _Progress:
    """One status line on stderr, redrawn with a carriage return."""

    def __init__(self, total: int, enabled: bool, stream=None):
        self.total, self.enabled = total, enabled
        self.stream = stream or sys.stderr
        self.width = 0

    def show(self, text: str) -> None:
        if not self.enabled:
            return
        self.stream.write("\r" + text.ljust(self.width))
        self.stream.flush()
        self.width = max(self.width, len(text))

    def frame(self, k, t, steps, ms_per_step, eta_s) -> None:
        filled = int(20 * k / max(self.total, 1))
        eta = f"{int(eta_s) // 60}:{int(eta_s) % 60:02d}" if math.isfinite(eta_s) else "?"
        self.show(
            f"frame {k:>{len(str(self.total))}}/{self.total} [{'#' * filled}{'.' * (20 - filled)}] "
            f"t={t:.3f} s  steps {steps}  {ms_per_step:.1f} ms/step  ETA {eta}"
        )

    def close(self) -> None:
        if self.enabled and self.width:
            self.stream.write("\n")
            self.stream.flush()
            self.width = 0


# ---------------------------------------------------------------------------------------------
# The loop.


def sediment_fluxes(host: world.State, scene: Scene) -> tuple[float, float]:
    """The suspended sediment's mass flow (mass/s, mass/(length s) in 2D) through the domain's sides
    at this instant: ``(into the domain through the inflows, out through the open sides)``.

    An inflow carries its ``values`` entry for the field at the boundary faces' normal velocity; an
    open side carries the next cell's concentration at the outward velocity (inflow through an open
    side counts as negative outflow), plus the settling flux ``S u_s`` where gravity points out of it.
    """
    config = scene.config
    sed, g = config.sediment, config.grid
    S = np.asarray(host.scalars[sed.field], np.float64)
    gravity = np.asarray(scene.params.gravity, np.float64)
    gnorm = float(np.linalg.norm(gravity)) or 1.0
    into = out = 0.0
    for a in range(g.ndim):
        if g.periodic[a]:
            continue
        area = math.prod(h for b, h in enumerate(g.spacing) if b != a)
        u = np.asarray(host.u[a], np.float64)
        for end, side in enumerate(config.boundaries[a]):
            face = np.take(u, -1 if end else 0, axis=a)
            inward = -face if end else face  # normal velocity into the domain
            if side.kind == "inflow":
                value = dict(side.values).get(sed.field, 0.0)
                into += float(np.sum(value * inward)) * area
            elif side.kind == "open":
                cell = np.take(S, -1 if end else 0, axis=a)
                out -= float(np.sum(cell * inward)) * area
                down = gravity[a] / gnorm
                if (down > 0) == bool(end) and down != 0:
                    w = np.asarray(
                        sediment_law.settling_speed(
                            jnp.asarray(cell), jnp.asarray(gravity), scene.params.sediment, sed.hindered
                        ),
                        np.float64,
                    )
                    out += float(np.sum(cell * w)) * abs(down) * area
    return into, out


def _record(host: world.State, scene: Scene, frame: int, n: int, dt: float, peak: float, ls_peak=0.0) -> dict:
    vol = scene.config.grid.cell_volume
    extra = {}
    if scene.bodies:
        extra = {"levelset_cfl": float(ls_peak), "bodies": body_records(host, scene)}
    sed = scene.config.sediment
    if sed is not None:
        into, out = sediment_fluxes(host, scene)
        extra["sediment"] = {
            "suspended_mass": float(np.sum(host.scalars[sed.field], dtype=np.float64) * vol),
            "ground_mass": sum(
                (extra["bodies"][b.name]["mass"] for b in scene.bodies if b.slot in sed.ground), 0.0
            ),
            "inflow_rate": into,
            "outflow_rate": out,
        }
    if host.bubbles is not None:
        b = host.bubbles
        extra["bubbles"] = {"alive": int(np.sum(b.alive)), "born": int(b.born), "dropped": int(b.dropped)}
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
        "integrals": {
            name: float(np.sum(host.scalars[name], dtype=np.float64) * vol)
            for name in scene.config.scalar_names
        },
        **extra,
    }


def _nan_error(host: world.State, scene: Scene, frame: int, t0: float, step0: int, dt: float):
    """The SimulationError for the field that first went non-finite, or None."""
    names = world.field_names(scene.config)
    steps = np.asarray(host.nan_step)
    bad = [(int(s), i) for i, s in enumerate(steps) if s >= 0]
    if not bad:
        return None
    first = min(s for s, _ in bad)
    # On a tie a scalar is the likelier cause: within a step the fields drive the buoyancy, which
    # drives the velocity, which drives the pressure.
    order = list(range(2, len(names))) + [0, 1]
    hits = [names[i] for i in order if steps[i] == first]
    also = f" (also {', '.join(hits[1:])} in that step)" if len(hits) > 1 else ""
    t = t0 + (first - step0 + 1) * dt
    return SimulationError(
        f"field {hits[0]!r} became NaN or infinite at step {first} (frame {frame}, t = {t:.4g} s){also}",
        hits[0],
        first,
    )


def _motion_text(scene: Scene, info, slot: int, state: world.State) -> tuple[str, str]:
    """What moves a body's surface, for messages: ``("bodies[0].speed = -3", "the speed")``, or with
    erosion or deposition the fastest surface speed they give on ``state`` and the constant to lower."""
    path = info.path if info is not None else f"slot {slot}"
    speed = float(np.asarray(scene.params.body_speed)[slot])
    erodes = info is not None and info.erodes
    ground = info is not None and info.ground and _phenomena(scene.config)
    reacts = info is not None and info.reacts and scene.config.acid is not None
    if not (erodes or ground or reacts):
        return f"{path}.speed = {speed:g}", "the speed"
    causes = ([f"{path}.speed = {speed:g}"] if speed else []) + [f"{path}.erosion"] * erodes
    causes += ["deposition on it (ground = true)"] * ground + [f"{path}.acid"] * reacts
    top = float(surface_speeds(scene.config, scene.params, state)[slot])
    if erodes:
        lower = f"{path}.erosion.k"
    elif reacts:
        lower = f"{path}.acid.A"
    else:
        lower = "the sediment's settling speed (sediment.radius)"
    return f"{' and '.join(causes)}: surface speed up to {top:.3g}", lower


def _failing_step(state: world.State, params: world.Params, at: int, limit, config: world.Config):
    """What step ``at`` (counting from ``state.step``) moved the surfaces with: the bodies at its
    start and the flow and suspension at its end (erosion and deposition read those), recomputed
    (``limit`` as the frame loop passes it, so nothing recompiles)."""
    one = jnp.asarray(1, jnp.int32)
    before = advance(state, params, jnp.asarray(at - int(state.step), jnp.int32), limit, config=config)[0]
    after = advance(before, params, one, limit, config=config)[0]
    return eqx.tree_at(lambda s: s.bodies, after, before.bodies)


def _levelset_error(
    scene: Scene, frame: int, step: int, peak, dt, needed=None, state: world.State | None = None
) -> SimulationError:
    """The SimulationError for a body surface past its level-set CFL bound (``peak`` at ``dt``), or
    one whose bound needs ``needed`` steps per frame, more than ``time.max_substeps``. ``state``
    (default the initial one) is where the surface speeds are measured to find the body."""
    settings = scene.config.bodies
    state = scene.state if state is None else state
    rates = levelset_rates(scene.config, scene.params, state)
    slot = int(np.argmax(rates))
    info = next((b for b in scene.bodies if b.slot == slot), None)
    name = info.name if info is not None else f"slot {slot}"
    what, lower = _motion_text(scene, info, slot, state)
    if needed is not None:
        return SimulationError(
            f"body {name!r} moves its surface too fast at step {step} (frame {frame}): {what} "
            f"needs {needed} steps per frame to keep its level-set CFL number within "
            f"solids.cfl = {settings.cfl:g} with solids.max_substeps = {settings.max_substeps}, over "
            f"time.max_substeps = {scene.max_substeps}; lower {lower}, or raise solids.max_substeps",
            "bodies",
            step,
        )
    return SimulationError(
        f"body {name!r} is moving its surface too fast at step {step} (frame {frame}): level-set CFL "
        f"number {peak:.3g} is over solids.cfl = {settings.cfl:g} with solids.max_substeps = "
        f"{settings.max_substeps} ({what} at dt = {dt:.4g}); lower {lower} or "
        "time.dt, or raise solids.max_substeps",
        "bodies",
        step,
    )


def run(
    scene: Scene,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    progress: bool = True,
    frames: int | None = None,
) -> dict:
    """Simulate ``scene`` and write its frames, previews, checkpoint and summary under ``out_dir``.

    Args:
        scene: a scene from :func:`jaxerode.scene.load_scene`.
        out_dir: output folder (created; existing files of an earlier run are overwritten).
        resume: continue from ``out_dir/checkpoint.npz`` (the last complete frame) when it exists.
        progress: draw a progress line on stderr.
        frames: simulate up to this many frames instead of ``scene.frames``.

    Returns the summary (also written to ``out_dir/summary.json``).

    Raises:
        SimulationError: a field went NaN or infinite, or the CFL number passed ``time.max_cfl``,
            or a frame needed more than ``time.max_substeps`` steps, or a body's level-set CFL
            number passed ``solids.cfl``.
        SceneError: ``resume`` found a checkpoint of a different scene.
    """
    wall0 = time.perf_counter()
    total = scene.frames if frames is None else int(frames)
    if total < 1:
        raise ValueError(f"run: frames must be >= 1, got {frames!r}")
    config, params = scene.config, scene.params
    out_dir = os.fspath(out_dir)
    frame_dir, preview_dir = os.path.join(out_dir, "frames"), os.path.join(out_dir, "preview")
    ckpt = os.path.join(out_dir, CHECKPOINT)
    resuming = resume and os.path.exists(ckpt)
    if scene.dt is not None and not resuming:  # parse_scene checked it, but a Scene may be assembled by hand
        check_fixed_dt(scene.source, scene.dt, scene.frame_dt, config, scene.state, params, scene.bodies)
    os.makedirs(frame_dir, exist_ok=True)
    if scene.output.preview is not None:
        os.makedirs(preview_dir, exist_ok=True)
    if scene.bodies:
        os.makedirs(os.path.join(out_dir, "contours" if config.grid.ndim == 2 else "meshes"), exist_ok=True)
    dtype = scene.state.pressure.dtype

    def write_frame(host, k):
        stem = f"frame_{k:05d}"
        _save_npz(os.path.join(frame_dir, stem + ".npz"), frame_arrays(host, scene, k), compress=True)
        if scene.output.preview is not None:
            _save_png(os.path.join(preview_dir, stem + ".png"), preview_image(host, scene))
        write_body_outputs(host, scene, out_dir, k)

    def meta(done, records):
        return {"frame": done, "fingerprint": scene.fingerprint, "scene": scene.name, "records": records}

    state, done, records, resumed_from = scene.state, 0, [], None
    if resuming:
        state, m = load_checkpoint(ckpt, scene.state)
        if m.get("fingerprint") != scene.fingerprint:
            raise SceneError(
                f"{ckpt}: written by a different scene (or one changed since); "
                "run without --resume to start over"
            )
        done = resumed_from = int(m["frame"])
        records = list(m["records"])[: done + 1]
    else:
        host = jax.device_get(state)
        records.append(_record(host, scene, 0, 0, 0.0, 0.0))
        write_frame(host, 0)
        save_checkpoint(ckpt, state, meta(0, records))

    summary = {
        "scene": scene.name,
        "description": scene.description,
        "source": scene.source,
        "status": "running",
        "grid": {
            "shape": list(config.grid.shape),
            "spacing": list(config.grid.spacing),
            "origin": list(config.grid.origin),
            "periodic": list(config.grid.periodic),
        },
        "fields": list(config.scalar_names),
        "frames": max(total, done),
        "frame_dt": scene.frame_dt,
        "dt": scene.dt,
        "resumed_from": resumed_from,
    }
    if scene.bodies:
        summary["bodies"] = [
            {"name": b.name, "slot": b.slot, "cells": list(b.cells), "speed": b.speed} for b in scene.bodies
        ]
        summary["mass_properties"] = scene.output.mass_properties
    limit = jnp.asarray(scene.max_cfl, dtype)
    bar = _Progress(total, progress)
    steps_run, step_time, compile_time = 0, 0.0, 0.0

    def finish(status, error=None):
        host_step = int(records[-1]["step"]) if records else 0
        summary.update(
            status=status,
            error=error,
            total_steps=host_step,
            steps_this_run=steps_run,
            wall_time_s=time.perf_counter() - wall0,
            compile_time_s=compile_time,
            step_time_s=step_time,
            ms_per_step=1e3 * step_time / steps_run if steps_run else None,
            per_frame=records,
        )
        _save_json(os.path.join(out_dir, SUMMARY), summary)
        return summary

    try:
        if done < total:
            # Compile once up front (zero steps) so the timings below are of stepping alone.
            bar.show("compiling...")
            t0 = time.perf_counter()
            jax.block_until_ready(advance(state, params, jnp.asarray(0, jnp.int32), limit, config=config))
            compile_time = time.perf_counter() - t0
        frame_wall = []
        for k in range(done + 1, total + 1):
            f0 = time.perf_counter()
            speed = speed_bound(config, state, params)
            if not math.isfinite(speed):
                step = int(state.step)
                raise SimulationError(
                    f"field 'velocity' is NaN or infinite at step {step} (frame {k})", "velocity", step
                )
            n = substeps(scene, speed, state)
            if (
                n > scene.max_substeps
                and scene.dt is None
                and _fluid_substeps(scene, speed) <= scene.max_substeps
            ):
                raise _levelset_error(scene, k, int(state.step), None, None, n, state)
            if n > scene.max_substeps:
                raise SimulationError(
                    f"field 'velocity' is blowing up at step {int(state.step)} (frame {k}): max speed "
                    f"{speed:.3g} needs {n} substeps per frame, over time.max_substeps = "
                    f"{scene.max_substeps}",
                    "velocity",
                    int(state.step),
                )
            dt = scene.dt if scene.dt is not None else scene.frame_dt / n
            t0_frame, step0 = (k - 1) * scene.frame_dt, int(state.step)
            # Each frame starts at exactly (k - 1) frame_dt: no round-off drift over long runs.
            state = eqx.tree_at(
                lambda s: (s.dt, s.t), state, (jnp.asarray(dt, dtype), jnp.asarray(t0_frame, dtype))
            )
            s0 = time.perf_counter()
            new, peak, first, ls_peak, ls_first = advance(
                state, params, jnp.asarray(n, jnp.int32), limit, config=config
            )
            host = jax.device_get(new)
            step_time += time.perf_counter() - s0
            steps_run += n
            err = _nan_error(host, scene, k, t0_frame, step0, dt)
            if err is not None:
                raise err
            if int(first) >= 0:
                raise SimulationError(
                    f"field 'velocity' is unstable at step {int(first)} (frame {k}): CFL number "
                    f"{float(peak):.3g} is over time.max_cfl = {scene.max_cfl:g}",
                    "velocity",
                    int(first),
                )
            # The level-set CFL number every substep reached (the step takes up to
            # solids.max_substeps level-set substeps itself; past that bound the surface is wrong).
            ls_bad = host.levelset_cfl is not None and float(host.levelset_cfl) > levelset_limit(config)
            if int(ls_first) >= 0 or ls_bad:
                at = int(ls_first) if int(ls_first) >= 0 else int(host.step) - 1
                peak_ls = max(float(ls_peak), float(host.levelset_cfl))
                raise _levelset_error(
                    scene, k, at, peak_ls, dt, None, _failing_step(state, params, at, limit, config)
                )
            state = new
            records.append(_record(host, scene, k, n, dt, float(peak), float(ls_peak)))
            if k % scene.output.every == 0 or k == total:
                write_frame(host, k)
            save_checkpoint(ckpt, host, meta(k, records))
            frame_wall.append(time.perf_counter() - f0)
            eta = (total - k) * sum(frame_wall) / len(frame_wall)
            bar.frame(k, float(host.t), int(host.step), 1e3 * step_time / steps_run, eta)
        bar.close()
    except SimulationError as e:
        bar.close()
        finish("failed", str(e))
        raise
    except BaseException:
        bar.close()
        raise
    return finish("complete")
