"""Target shapes for fitting, brought onto a body's grid (host side: numpy, trimesh, scikit-image).

A target says what one body should look like at one time: a signed distance on the body's own grid
(from a mesh, or from a ``.npy``/``.npz`` array of distances or of occupancy), or a silhouette seen
by a :class:`Camera` (from a PNG). Every 3D shape ends up as a signed distance on the body grid, in
the body's LOCAL length units at its cell centres (cell ``i`` at ``origin + (i + 1/2) spacing``),
negative inside, so that the losses of :mod:`fitting.losses` compare it cell by cell with the
simulated ``phi``.

Image convention (shared by :class:`Camera`, :func:`load_silhouette` and
:func:`fitting.losses.silhouette`): an image is ``(rows, cols)``; row 0 is the TOP of the picture
and column 0 its LEFT, so an array written to a PNG looks as the camera sees the scene.
"""

from __future__ import annotations

import dataclasses
import math
import os

import jax
import numpy as np
import scipy.ndimage
import trimesh

from jaxerode import meshes
from jaxerode.bodies import Bodies
from jaxerode import Grid

MESH_EXTENSIONS = (".obj", ".stl", ".ply", ".glb", ".off")
FIELD_EXTENSIONS = (".npy", ".npz")
IMAGE_EXTENSIONS = (".png",)
KINDS = ("sdf", "silhouette", "points", "pose")
SVG_EXTENSIONS = (".svg",)


# ---------------------------------------------------------------------------------------------
# Cameras.


def _pair(value, name, cast=float):
    try:
        out = tuple(cast(v) for v in value)
    except TypeError:
        raise ValueError(f"Camera {name} must be 2 numbers, got {value!r}") from None
    if len(out) != 2:
        raise ValueError(f"Camera {name} must be 2 numbers, got {value!r}")
    return out


def _vector3(value, name):
    try:
        out = tuple(float(v) for v in value)
    except TypeError:
        raise ValueError(f"Camera {name} must be 3 numbers, got {value!r}") from None
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise ValueError(f"Camera {name} must be 3 finite numbers, got {value!r}")
    return out


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole or parallel-projection camera; hashable, so it can be a static argument of ``jit``.

    Build one with :meth:`orthographic` or :meth:`perspective`, not directly. Image convention:
    ``pixels = (rows, cols)``, row 0 at the top of the picture, column 0 at its left.

    Attributes:
        kind: ``"orthographic"`` or ``"perspective"``.
        pixels: ``(rows, cols)``.
        ndim: dimension of the scene (2 or 3).
        axis: viewing axis of an orthographic 3D camera (0, 1 or 2); ``None`` for 2D and perspective.
        lo, hi: world box of an orthographic image, ``(left, bottom)`` and ``(right, top)`` edges
            in the image's (horizontal, vertical) world axes (length).
        position, look_at, up: pinhole, aimed point and up hint of a perspective camera (world).
        fov_deg: vertical field of view of a perspective camera (degrees, across the rows).
    """

    kind: str
    pixels: tuple[int, int]
    ndim: int
    axis: int | None = None
    lo: tuple[float, float] | None = None
    hi: tuple[float, float] | None = None
    position: tuple[float, float, float] | None = None
    look_at: tuple[float, float, float] | None = None
    up: tuple[float, float, float] | None = None
    fov_deg: float | None = None

    @staticmethod
    def orthographic(axis, lo, hi, pixels) -> Camera:
        """A parallel projection along world ``axis`` (0, 1, 2), or the 2D plane itself (``None``).

        The image spans the world box ``lo``..``hi`` (length; each 2 numbers, the outer edges of
        the first and last pixels) in the image's two world axes ``(horizontal, vertical)``:
        the remaining axes in increasing order, so ``axis=2`` -> (x, y), ``axis=1`` -> (x, z),
        ``axis=0`` -> (y, z), and in 2D (x, y). Columns run along the horizontal axis (column 0 at
        ``lo[0]``), rows along the vertical one with row 0 at the TOP (``hi[1]``). Rays point along
        ``-(e_h x e_v)`` (toward -z for ``axis=2``, +y for ``axis=1``, -x for ``axis=0``), so the
        picture is what a right-handed camera sees, never a mirror image.
        """
        rows, cols = _pair(pixels, "pixels", int)
        if rows < 1 or cols < 1:
            raise ValueError(f"Camera pixels must be positive, got {pixels!r}")
        lo, hi = _pair(lo, "lo"), _pair(hi, "hi")
        if not all(math.isfinite(v) for v in lo + hi) or not (hi[0] > lo[0] and hi[1] > lo[1]):
            raise ValueError(f"Camera box must have finite lo < hi, got lo={lo!r}, hi={hi!r}")
        if axis is None:
            ndim = 2
        else:
            if axis not in (0, 1, 2):
                raise ValueError(f"Camera axis must be 0, 1, 2 (3D) or None (2D), got {axis!r}")
            ndim, axis = 3, int(axis)
        return Camera("orthographic", (rows, cols), ndim, axis=axis, lo=lo, hi=hi)

    @staticmethod
    def perspective(position, look_at, fov_deg, pixels, up=(0.0, 1.0, 0.0)) -> Camera:
        """A pinhole camera at world ``position`` aimed at ``look_at`` (3D only, length units).

        ``fov_deg`` is the vertical field of view (degrees, across the rows); pixels are square,
        so the horizontal one follows from ``cols / rows``. The picture's up is ``up`` made
        orthogonal to the viewing direction; right is ``forward x up``.
        """
        rows, cols = _pair(pixels, "pixels", int)
        if rows < 1 or cols < 1:
            raise ValueError(f"Camera pixels must be positive, got {pixels!r}")
        p, a, u = _vector3(position, "position"), _vector3(look_at, "look_at"), _vector3(up, "up")
        f = np.subtract(a, p)
        if np.linalg.norm(f) == 0:
            raise ValueError(f"Camera position and look_at coincide: {p!r}")
        if np.linalg.norm(np.cross(f, u)) < 1e-9 * np.linalg.norm(f) * max(np.linalg.norm(u), 1e-300):
            raise ValueError(f"Camera up {u!r} is parallel to the viewing direction {tuple(f)!r}")
        fov = float(fov_deg)
        if not 0 < fov < 180:
            raise ValueError(f"Camera fov_deg must be in (0, 180), got {fov_deg!r}")
        return Camera("perspective", (rows, cols), 3, position=p, look_at=a, up=u, fov_deg=fov)

    def image_axes(self) -> tuple[int, int]:
        """The world axes (horizontal, vertical) of an orthographic image."""
        if self.kind != "orthographic":
            raise ValueError("Camera.image_axes: only an orthographic camera has image axes")
        if self.ndim == 2:
            return 0, 1
        h, v = (a for a in range(3) if a != self.axis)
        return h, v

    def _pixel_coordinates(self):
        """Horizontal and vertical world coordinates of the pixel centres, each ``(rows, cols)``."""
        rows, cols = self.pixels
        u = self.lo[0] + (np.arange(cols) + 0.5) * (self.hi[0] - self.lo[0]) / cols
        v = self.hi[1] - (np.arange(rows) + 0.5) * (self.hi[1] - self.lo[1]) / rows  # row 0 on top
        return np.broadcast_to(u[None, :], (rows, cols)), np.broadcast_to(v[:, None], (rows, cols))

    def pixel_points(self) -> np.ndarray:
        """World points of the pixel centres of a 2D camera, ``(rows, cols, 2)`` (length)."""
        if self.ndim != 2:
            raise ValueError("Camera.pixel_points is for 2D cameras; a 3D camera has rays()")
        u, v = self._pixel_coordinates()
        return np.stack([u, v], -1)

    def project(self, points) -> np.ndarray:
        """Fractional ``(row, col)`` of world ``points`` ``(..., ndim)`` (length) in the image,
        pixel centres at whole numbers, row 0 at the top; NaN behind a perspective camera."""
        points = np.asarray(points, np.float64)
        rows, cols = self.pixels
        if self.kind == "orthographic":
            h, v = self.image_axes()
            col = (points[..., h] - self.lo[0]) / (self.hi[0] - self.lo[0]) * cols - 0.5
            row = (self.hi[1] - points[..., v]) / (self.hi[1] - self.lo[1]) * rows - 0.5
            return np.stack([row, col], -1)
        p = np.asarray(self.position)
        forward = _unit(np.subtract(self.look_at, p))
        right = _unit(np.cross(forward, self.up))
        up = np.cross(right, forward)
        half = math.tan(math.radians(self.fov_deg) / 2)
        d = points - p
        depth = d @ forward
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(depth > 0, (d @ right) / depth, np.nan) / (half * cols / rows)
            y = np.where(depth > 0, (d @ up) / depth, np.nan) / half
        return np.stack([(1.0 - y) * rows / 2 - 0.5, (x + 1.0) * cols / 2 - 0.5], -1)

    def rays(self):
        """Per-pixel rays of a 3D camera, ``origin + t * direction`` for ``t_near <= t <= t_far``.

        Returns numpy ``(origins, directions, t_near, t_far)``: origins and unit directions
        ``(rows, cols, 3)`` (world length), ``t_near`` and ``t_far`` ``(rows, cols)`` (length).
        Orthographic: origins on the plane through 0 along ``axis``, the range unbounded
        (``-inf``, ``inf``), to be clipped to whatever is looked at. Perspective: origins at the
        pinhole, ``t`` from 0 to ``inf``.
        """
        rows, cols = self.pixels
        if self.ndim != 3:
            raise ValueError("Camera.rays is for 3D cameras; a 2D camera has pixel_points()")
        if self.kind == "orthographic":
            h, v = self.image_axes()
            u, w = self._pixel_coordinates()
            origins = np.zeros((rows, cols, 3))
            origins[..., h], origins[..., v] = u, w
            direction = -np.cross(np.eye(3)[h], np.eye(3)[v])
            directions = np.broadcast_to(direction, (rows, cols, 3)).copy()
            t_near, t_far = np.full((rows, cols), -np.inf), np.full((rows, cols), np.inf)
            return origins, directions, t_near, t_far
        p = np.asarray(self.position)
        forward = _unit(np.subtract(self.look_at, p))
        right = _unit(np.cross(forward, self.up))
        up = np.cross(right, forward)
        half = math.tan(math.radians(self.fov_deg) / 2)
        y = (1.0 - 2.0 * (np.arange(rows) + 0.5) / rows) * half  # row 0 on top
        x = (2.0 * (np.arange(cols) + 0.5) / cols - 1.0) * half * cols / rows
        directions = _unit(forward + x[None, :, None] * right + y[:, None, None] * up)
        origins = np.broadcast_to(p, (rows, cols, 3)).copy()
        return origins, directions, np.zeros((rows, cols)), np.full((rows, cols), np.inf)


# ---------------------------------------------------------------------------------------------
# Silhouettes from images.


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# A target image larger than this is refused from its header, before decoding: a PNG of a few
# bytes can declare billions of pixels (a decompression bomb) that the decoder would allocate.
MAX_IMAGE_PIXELS = 2**26  # 64 Mpixel, e.g. 8192 x 8192


def _one_line(text) -> str:
    return " ".join(str(text).split())


def png_size(path) -> tuple[int, int]:
    """The ``(rows, cols)`` a PNG file declares in its header, read without decoding the pixels.

    Raises ``ValueError`` naming the file if it is missing, is not a PNG, or declares no pixels or
    more than ``MAX_IMAGE_PIXELS``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"read_image: no such file {path!r}")
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise ValueError(f"read_image: cannot read {path!r}: {_one_line(e.strerror or e)}") from None
    if head[:8] != _PNG_SIGNATURE:
        raise ValueError(
            f"read_image: {path!r} is not a PNG file (its first bytes are not the PNG signature)"
        )
    if len(head) < 24 or head[12:16] != b"IHDR":
        raise ValueError(f"read_image: {path!r} is not a valid PNG file (no IHDR header after the signature)")
    cols, rows = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if not 0 < rows * cols <= MAX_IMAGE_PIXELS:
        raise ValueError(
            f"read_image: {path!r} declares {cols} x {rows} pixels; a target image has 1 to "
            f"{MAX_IMAGE_PIXELS} pixels ({MAX_IMAGE_PIXELS // 2**20} Mpixel)"
        )
    return rows, cols


def read_image(path) -> np.ndarray:
    """Decode a PNG target: ``(rows, cols)`` or ``(rows, cols, channels)``, the file's own dtype.

    The header is checked first (:func:`png_size`); a file that cannot be decoded (corrupt,
    truncated) raises ``ValueError`` with a one-line message naming it.
    """
    import warnings

    import skimage.io

    path = os.fspath(path)
    rows, cols = png_size(path)
    try:
        with warnings.catch_warnings():
            try:
                from PIL.Image import DecompressionBombWarning

                # PIL only warns between its two limits; that is a bomb all the same.
                warnings.simplefilter("error", DecompressionBombWarning)
            except ImportError:  # another imageio backend: the header check above still holds
                pass
            image = np.asarray(skimage.io.imread(path))
    except MemoryError:
        raise ValueError(
            f"read_image: {path!r} ({cols} x {rows} pixels): out of memory decoding it"
        ) from None
    except Exception as e:  # noqa: BLE001 (PIL and imageio raise many types for a malformed file)
        raise ValueError(f"read_image: cannot read {path!r} as an image: {_one_line(e)[:200]}") from None
    if image.shape[:2] != (rows, cols):
        raise ValueError(
            f"read_image: {path!r} decodes to shape {image.shape}, its header says {rows} x {cols} pixels"
        )
    return image


def _as_unit_float(image: np.ndarray) -> np.ndarray:
    if image.dtype == bool:
        return image.astype(np.float64)
    if np.issubdtype(image.dtype, np.integer):
        return image.astype(np.float64) / np.iinfo(image.dtype).max
    return image.astype(np.float64)


def load_silhouette(path, camera: Camera | None = None, threshold: float = 0.5) -> np.ndarray:
    """A binary silhouette from a PNG: ``(rows, cols)`` float64, 1 = solid, 0 = empty.

    Rule: intensities are scaled to [0, 1] (integers by their type's maximum). If the image has an
    alpha channel (grey+alpha or RGBA) that is not everywhere opaque, solid is where
    ``alpha > threshold`` whatever the colours; otherwise solid is where the luminance
    (ITU-R 709 weights, 0.2125 R + 0.7154 G + 0.0721 B) is ``< threshold``: dark on light.
    Row 0 is the top of the picture (see :class:`Camera`).

    Raises ``ValueError`` naming the file if it is missing, unreadable (see :func:`read_image`: a
    corrupt file, or one past ``MAX_IMAGE_PIXELS``), not 2D grey/RGB(A), or its size differs from
    ``camera.pixels``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"load_silhouette: no such file {path!r}")
    try:
        image = read_image(path)
    except ValueError as e:
        raise ValueError(f"load_silhouette: {str(e).removeprefix('read_image: ')}") from None
    image = _as_unit_float(image)
    if image.ndim == 2:
        grey, alpha = image, None
    elif image.ndim == 3 and image.shape[-1] in (1, 2, 3, 4):
        channels = image.shape[-1]
        colour = image[..., : 1 if channels <= 2 else 3]
        alpha = image[..., -1] if channels in (2, 4) else None
        grey = colour[..., 0] if colour.shape[-1] == 1 else colour @ np.array([0.2125, 0.7154, 0.0721])
    else:
        raise ValueError(f"load_silhouette: {path!r} has array shape {image.shape}; expected grey or RGB(A)")
    if camera is not None and grey.shape != tuple(camera.pixels):
        raise ValueError(
            f"load_silhouette: {path!r} is {grey.shape[0]} x {grey.shape[1]} pixels (rows x cols), "
            f"the camera expects {camera.pixels[0]} x {camera.pixels[1]}"
        )
    if alpha is not None and alpha.min() < 1.0:
        solid = alpha > threshold
    else:
        solid = grey < threshold
    return solid.astype(np.float64)


# ---------------------------------------------------------------------------------------------
# Signed distances on a body grid.


def _check_slot(bodies: Bodies, slot, what: str) -> int:
    if not isinstance(slot, (int, np.integer)) or not 0 <= int(slot) < bodies.capacity:
        raise ValueError(f"{what}: slot must be an index below the capacity {bodies.capacity}, got {slot!r}")
    return int(slot)


def _in_box(points, bodies: Bodies, slot: int) -> np.ndarray:
    """Which world ``points`` lie inside body ``slot``'s grid box."""
    frame = body_frame(bodies, slot)
    local = (
        (np.asarray(points, np.float64) - np.asarray(frame.translation))
        @ np.asarray(frame.rotation)
        / float(frame.scale)
    )
    lo = np.asarray(bodies.origin[slot], np.float64)
    hi = lo + np.asarray(bodies.shape) * np.asarray(bodies.spacing[slot], np.float64)
    return np.all((local >= lo) & (local <= hi), axis=1)


def body_grid(bodies: Bodies, slot: int) -> Grid:
    """The body's own grid (local length units) of slot ``slot``, as a :class:`~jaxerode.Grid`."""
    slot = _check_slot(bodies, slot, "body_grid")
    return Grid(
        bodies.shape,
        tuple(np.asarray(bodies.spacing[slot], np.float64)),
        origin=tuple(np.asarray(bodies.origin[slot], np.float64)),
    )


def body_frame(bodies: Bodies, slot: int):
    """The (unstacked) frame of slot ``slot``."""
    slot = _check_slot(bodies, slot, "body_frame")
    return jax.tree.map(lambda a: a[slot], bodies.frame)


def _load_any_mesh(path) -> trimesh.Trimesh:
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext != ".off":
        return meshes.load_mesh(path)  # its own messages name the file
    if not os.path.isfile(path):
        raise ValueError(f"load_mesh: no such file {path!r}")
    try:
        mesh = trimesh.load(path, file_type="off", force="mesh", process=True)
    except Exception as e:
        raise ValueError(f"load_mesh: cannot read {path!r} as OFF: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"load_mesh: {path!r} holds no triangles")
    mesh.merge_vertices()
    mesh.metadata["file_path"] = path
    return mesh


def sdf_from_mesh(path_or_mesh, bodies: Bodies, slot: int, robust: bool = False) -> np.ndarray:
    """A target mesh as a signed distance on body ``slot``'s grid: numpy float64 ``bodies.shape``,
    in the body's LOCAL length units at its cell centres, negative inside.

    ``path_or_mesh`` is a mesh file (OBJ, STL, PLY, GLB, OFF) or a ``trimesh.Trimesh``, its
    vertices in WORLD coordinates; they are mapped into the body's local coordinates by the inverse
    of its frame (rotation, translation, scale), and :func:`jaxerode.meshes.mesh_to_sdf` does the
    rest (exact near the surface; ``robust`` selects its winding-number sign for meshes with
    holes). 3D bodies only.
    """
    slot = _check_slot(bodies, slot, "sdf_from_mesh")
    if bodies.ndim != 3:
        raise ValueError(f"sdf_from_mesh: meshes are 3D, the bodies are {bodies.ndim}D")
    mesh = path_or_mesh if isinstance(path_or_mesh, trimesh.Trimesh) else _load_any_mesh(path_or_mesh)
    frame = body_frame(bodies, slot)
    r = np.asarray(frame.rotation, np.float64)
    t = np.asarray(frame.translation, np.float64)
    s = float(frame.scale)
    local = (np.asarray(mesh.vertices, np.float64) - t) @ r / s  # R^T (x - t) / s, row-wise
    moved = trimesh.Trimesh(local, np.asarray(mesh.faces), process=False)
    moved.metadata.update(mesh.metadata or {})
    return meshes.mesh_to_sdf(moved, body_grid(bodies, slot), robust=robust)


def mesh_surface_points(path_or_mesh) -> tuple[np.ndarray, np.ndarray]:
    """A mesh's vertices (``(P, 3)``, WORLD length) and each one's share of the surface area (a
    third of its triangles' areas, length^2): the points a ``"points"`` target compares the
    simulated level set at, exactly where the mesh is (no mesh-to-grid distance in between)."""
    mesh = path_or_mesh if isinstance(path_or_mesh, trimesh.Trimesh) else _load_any_mesh(path_or_mesh)
    points = np.asarray(mesh.vertices, np.float64)
    areas = np.zeros(len(points))
    np.add.at(areas, np.asarray(mesh.faces).ravel(), np.repeat(np.asarray(mesh.area_faces) / 3.0, 3))
    keep = areas > 0
    return points[keep], areas[keep]


def outline_shares(points, closed: bool) -> np.ndarray:
    """Each point's share of a 2D outline's length (half of its two segments'; ``(P,)``, the
    points' length units): the weights that make a sum over the points an integral over the
    outline. ``closed``: the last point joins the first (not repeated)."""
    ring = np.concatenate([points, points[:1]]) if closed else points
    seg = np.linalg.norm(np.diff(ring, axis=0), axis=-1)
    share = np.zeros(len(ring))
    share[:-1] += 0.5 * seg
    share[1:] += 0.5 * seg
    if closed:
        share[0] += share[-1]
        share = share[:-1]
    return share


def _svg_outlines(path, bounds) -> list[tuple[np.ndarray, bool]]:
    """The outlines of an SVG that ``jaxerode run`` wrote, each ``(points (P, 2) world, closed)``."""
    import re
    import xml.etree.ElementTree as ET

    path = os.fspath(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as e:
        raise ValueError(f"load_svg: cannot read {path!r}: {e}") from None
    (x0, _), (_, y1) = bounds
    out = []
    for node in root.iter():
        if not node.tag.endswith("path"):
            continue
        for sub in re.findall(r"M[^M]*", node.get("d", "")):
            closed = sub.rstrip().endswith("Z")
            nums = re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", sub)
            xy = np.asarray(nums, float).reshape(-1, 2)
            out.append((np.stack([xy[:, 0] + x0, y1 - xy[:, 1]], -1), closed))
    if not out:
        raise ValueError(f"load_svg: {path!r} holds no outline (no <path> with points)")
    return out


def svg_surface_points(path, bounds) -> tuple[np.ndarray, np.ndarray]:
    """The vertices (``(P, 2)``, WORLD length) of the outlines in an SVG that ``jaxerode run``
    wrote (``contours/frame_NNNN.svg``: paths of ``M``/``L`` points, ``Z`` closing, in world units
    with y down from the top of the scene's domain ``bounds = ((xmin, ymin), (xmax, ymax))``),
    and each one's share of the outline's length (half of its two segments'). Raises
    ``ValueError`` naming the file for one it cannot read or one with no outline."""
    outlines = _svg_outlines(path, bounds)
    points = np.concatenate([c for c, _ in outlines])
    shares = np.concatenate([outline_shares(c, closed) for c, closed in outlines])
    return points, shares


def outline_to_sdf(outlines, bodies: Bodies, slot: int) -> np.ndarray:
    """Signed distance of 2D outlines (a list of ``(points (P, 2) WORLD, closed)``) at the cell
    centres of body ``slot``'s grid: numpy float64 ``bodies.shape``, LOCAL length, negative inside.

    The distance is exact (to the nearest segment of any outline); a cell is inside where it lies
    within an odd number of the closed outlines (even-odd rule, so holes are outside). Raises
    ``ValueError`` if no outline is closed (an open curve has no inside)."""
    from skimage.measure import points_in_poly

    slot = _check_slot(bodies, slot, "outline_to_sdf")
    if bodies.ndim != 2:
        raise ValueError(f"outline_to_sdf: outlines are 2D, the bodies are {bodies.ndim}D")
    if not any(closed for _, closed in outlines):
        raise ValueError("outline_to_sdf: no outline is closed, so none has an inside")
    frame = body_frame(bodies, slot)
    r, t = np.asarray(frame.rotation, np.float64), np.asarray(frame.translation, np.float64)
    s = float(frame.scale)
    g = body_grid(bodies, slot)
    axes = [o + (np.arange(n) + 0.5) * h for o, n, h in zip(g.origin, g.shape, g.spacing)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    dist = np.full(len(x), np.inf)
    inside = np.zeros(len(x), bool)
    for points, closed in outlines:
        local = (np.asarray(points, np.float64) - t) @ r / s
        ring = np.concatenate([local, local[:1]]) if closed else local
        a, b = ring[:-1], ring[1:]
        ab = b - a
        # cells x segments; chunked so that a fine grid's table stays small
        for lo in range(0, len(x), 4096):
            p = x[lo : lo + 4096, None, :]
            u = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
            d = np.linalg.norm(p - (a + u[..., None] * ab), axis=-1).min(axis=1)
            dist[lo : lo + 4096] = np.minimum(dist[lo : lo + 4096], d)
        if closed and len(local) >= 3:
            inside ^= points_in_poly(x, local)
    return np.where(inside, -dist, dist).reshape(bodies.shape)


def occupancy_to_sdf(inside, spacing) -> np.ndarray:
    """Approximate signed distance (length units of ``spacing``; negative inside) of a boolean
    occupancy grid, from Euclidean distance transforms between cell centres.

    The surface is taken halfway between an inside and an outside cell: each cell's distance to the
    nearest cell of the other kind, less half the smallest spacing. Exact across a flat face along
    a grid axis; elsewhere within about half a cell (staircase error of the occupancy itself).
    """
    inside = np.asarray(inside, bool)
    h = np.asarray(spacing, np.float64)
    if inside.all() or not inside.any():
        raise ValueError(
            f"occupancy has {'no outside' if inside.all() else 'no inside'} cells: no surface to measure from"
        )
    d_out = scipy.ndimage.distance_transform_edt(~inside, sampling=h)  # outside cells -> nearest inside
    d_in = scipy.ndimage.distance_transform_edt(inside, sampling=h)
    half = 0.5 * float(h.min())
    return np.where(inside, -(d_in - half), d_out - half)


def visual_hull(targets, bodies: Bodies, slot: int) -> np.ndarray:
    """The signed distance (LOCAL length units) on body ``slot``'s grid of the silhouettes'
    visual hull: the cells whose centres every silhouette target's camera sees as solid (nearest
    pixel; a centre outside an image counts as empty).

    The largest shape whose silhouettes are the targets'. Each cell of it is compared with the
    simulation directly, so a fit to it moves every cell at once, where a silhouette's gradient
    reaches first the cells nearest its camera. Within about half a pixel of the true hull.
    """
    slot = _check_slot(bodies, slot, "visual_hull")
    targets = [t for t in targets if t.kind == "silhouette"]
    if not targets:
        raise ValueError("visual_hull needs at least one silhouette target")
    world = np.asarray(bodies.world_points()[slot], np.float64)
    inside = np.ones(world.shape[:-1], bool)
    for t in targets:
        rc = np.rint(t.camera.project(world))
        rows, cols = t.camera.pixels
        ok = np.all(np.isfinite(rc), -1)
        r = np.where(ok, rc[..., 0], -1).astype(int)
        c = np.where(ok, rc[..., 1], -1).astype(int)
        seen = ok & (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
        mask = np.asarray(t.data) > 0.5
        inside &= seen & mask[np.clip(r, 0, rows - 1), np.clip(c, 0, cols - 1)]
    return occupancy_to_sdf(inside, np.asarray(bodies.spacing[slot]))


def frame_bodies(path) -> list[str]:
    """The bodies a frame file of ``jaxerode run`` holds (``bodies/NAME/phi``); empty for other
    ``.npz`` files."""
    with np.load(os.fspath(path), allow_pickle=False) as data:
        return [k.split("/")[1] for k in data.files if k.startswith("bodies/") and k.endswith("/phi")]


def load_pose(path, body: str | None = None) -> np.ndarray:
    """A body's pose in a frame file of ``jaxerode run``: its frame's translation (world length)
    and rotation as the ``(d + 1, d)`` data of a ``"pose"`` target."""
    path = os.fspath(path)
    names = frame_bodies(path)
    if not names:
        raise ValueError(f"{path}: not a frame file of jaxerode run with bodies (no bodies/NAME/phi)")
    if body is None:
        if len(names) != 1:
            raise ValueError(f"{path}: holds bodies {names}; name one (FILE:BODY)")
        body = names[0]
    if body not in names:
        raise ValueError(f"{path}: has no body {body!r}; it holds {names}")
    with np.load(path, allow_pickle=False) as data:
        t = np.asarray(data[f"bodies/{body}/translation"], np.float64)
        r = np.asarray(data[f"bodies/{body}/rotation"], np.float64)
    return np.concatenate([t[None], r])


def frame_time(path) -> float | None:
    """The simulated time (s) of a frame file of ``jaxerode run`` (its ``t``), or None for an
    array file without one."""
    path = os.fspath(path)
    if not path.lower().endswith(".npz") or not os.path.isfile(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return float(data["t"]) if "t" in data.files and frame_bodies(path) else None
    except Exception:
        return None


def load_field(path, bodies: Bodies, slot: int, kind: str = "sdf", body: str | None = None) -> np.ndarray:
    """A target field from a ``.npy``/``.npz`` array on body ``slot``'s grid, as a signed distance
    (numpy float64 ``bodies.shape``, LOCAL length units, negative inside).

    ``kind="sdf"``: the array is already a signed distance in local length units. ``"occupancy"``:
    1 (or True) inside, 0 outside (fractions: inside where > 1/2); converted by
    :func:`occupancy_to_sdf`. A frame file of ``jaxerode run`` (``frames/frame_NNNNN.npz``) gives
    the level set of the body named ``body`` (``bodies/NAME/phi``; the only one if it holds one).
    Another ``.npz`` holding one array uses it; otherwise it must hold one named ``kind`` or
    ``"phi"``.

    Raises ``ValueError`` naming the file for a missing or unreadable file, a shape other than the
    body grid's (both shapes named), non-finite values, or occupancy values outside [0, 1].
    """
    slot = _check_slot(bodies, slot, "load_field")
    if kind not in ("sdf", "occupancy"):
        raise ValueError(f"load_field: kind must be 'sdf' or 'occupancy', got {kind!r}")
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in FIELD_EXTENSIONS:
        raise ValueError(f"load_field: {path!r} has extension {ext!r}; expected one of {FIELD_EXTENSIONS}")
    if not os.path.isfile(path):
        raise ValueError(f"load_field: no such file {path!r}")
    try:
        loaded = np.load(path, allow_pickle=False)
        if ext == ".npz":
            with loaded:
                names = list(loaded.files)
                in_frame = [k.split("/")[1] for k in names if k.startswith("bodies/") and k.endswith("/phi")]
                if in_frame:
                    if body is None and len(in_frame) > 1:
                        raise ValueError(
                            f"load_field: {path!r} is a frame file of bodies {', '.join(in_frame)}; name "
                            f"one ({path}:{in_frame[0]})"
                        )
                    body = in_frame[0] if body is None else body
                    if body not in in_frame:
                        raise ValueError(
                            f"load_field: {path!r} has no body {body!r}; its bodies are {', '.join(in_frame)}"
                        )
                    name = f"bodies/{body}/phi"
                    kind = "sdf"
                elif body is not None:
                    raise ValueError(
                        f"load_field: {path!r} is not a frame file of jaxerode run; it has no bodies"
                    )
                else:
                    name = (
                        names[0] if len(names) == 1 else next((k for k in (kind, "phi") if k in names), None)
                    )
                if name is None:
                    raise ValueError(
                        f"load_field: {path!r} holds arrays {names}; expected one array, or one named "
                        f"{kind!r} or 'phi'"
                    )
                array = np.asarray(loaded[name])
        else:
            array = np.asarray(loaded)
    except ValueError as e:
        if str(e).startswith("load_field"):
            raise
        raise ValueError(f"load_field: cannot read {path!r}: {e}") from e
    except Exception as e:
        raise ValueError(f"load_field: cannot read {path!r}: {e}") from e
    if array.shape != bodies.shape:
        raise ValueError(
            f"load_field: {path!r} has shape {array.shape}; the body grid of slot {slot} has shape "
            f"{bodies.shape}"
        )
    if array.dtype != bool and not np.issubdtype(array.dtype, np.number):
        raise ValueError(f"load_field: {path!r} holds {array.dtype} values, not numbers")
    values = array.astype(np.float64)
    bad = int(np.sum(~np.isfinite(values)))
    if bad:
        raise ValueError(f"load_field: {path!r} holds {bad} NaN or infinite values")
    if kind == "sdf":
        return values
    if values.min() < 0 or values.max() > 1:
        raise ValueError(
            f"load_field: occupancy in {path!r} must lie in [0, 1], got {values.min()} .. {values.max()}"
        )
    try:
        return occupancy_to_sdf(values > 0.5, np.asarray(bodies.spacing[slot]))
    except ValueError as e:
        raise ValueError(f"load_field: {path!r}: {e}") from None


# ---------------------------------------------------------------------------------------------
# Targets.


@dataclasses.dataclass(frozen=True, eq=False)
class Target:
    """One body's wanted shape at one time.

    Attributes:
        time: simulated time at which the body should match (seconds), finite and >= 0.
        slot: body index in the stack.
        kind: ``"sdf"`` (``data`` is a signed distance on the body grid, LOCAL length units) or
            ``"silhouette"`` (``data`` is a ``camera.pixels`` mask, 1 = solid).
        data: numpy array as above; for ``"points"`` the ``(P, d)`` WORLD points of the wanted
            surface (a mesh's vertices, an outline's points).
        camera: the :class:`Camera` of a silhouette; ``None`` for an SDF.
        weight: non-negative factor of this target's residual.
        areas: for ``"points"``, each point's share of the surface (world length^(d-1)).
        distance: for ``"points"``, optionally the wanted surface's signed distance on the body
            grid (LOCAL length, negative inside; :func:`sdf_from_mesh`, :func:`outline_to_sdf`):
            with it the residual is two-sided, the simulated level set at the points and the
            simulated surface against this distance (``fitting.losses.surface_residual``), so
            that a piece of the simulated body the target lacks is seen too.
    """

    time: float
    slot: int
    kind: str
    data: np.ndarray
    camera: Camera | None = None
    weight: float = 1.0
    areas: np.ndarray | None = None
    distance: np.ndarray | None = None

    def __post_init__(self):
        time, weight = float(self.time), float(self.weight)
        if not (math.isfinite(time) and time >= 0):
            raise ValueError(f"Target.time must be a finite time >= 0 (seconds), got {self.time!r}")
        if not (math.isfinite(weight) and weight >= 0):
            raise ValueError(f"Target.weight must be finite and >= 0, got {self.weight!r}")
        if not isinstance(self.slot, (int, np.integer)) or self.slot < 0:
            raise ValueError(f"Target.slot must be a body index >= 0, got {self.slot!r}")
        if self.kind not in KINDS:
            raise ValueError(f"Target.kind must be one of {KINDS}, got {self.kind!r}")
        data = np.asarray(self.data, np.float64)
        if not np.all(np.isfinite(data)):
            raise ValueError("Target.data holds NaN or infinite values")
        if self.kind == "silhouette":
            if self.camera is None:
                raise ValueError("Target.kind 'silhouette' needs a camera")
            if data.shape != tuple(self.camera.pixels):
                raise ValueError(
                    f"Target.data has shape {data.shape}, the camera's pixels are {self.camera.pixels}"
                )
        elif self.kind == "points":
            if data.ndim != 2 or data.shape[1] not in (2, 3) or len(data) == 0:
                raise ValueError(
                    f"Target.data of a 'points' target must be (P, 2) or (P, 3), got {data.shape}"
                )
            areas = np.ones(len(data)) if self.areas is None else np.asarray(self.areas, np.float64)
            if (
                areas.shape != (len(data),)
                or not np.all(np.isfinite(areas))
                or np.any(areas < 0)
                or areas.sum() <= 0
            ):
                raise ValueError(f"Target.areas must be {len(data)} finite shares >= 0, not all 0")
            object.__setattr__(self, "areas", areas)
            if self.distance is not None:
                distance = np.asarray(self.distance, np.float64)
                if distance.ndim != data.shape[1] or not np.all(np.isfinite(distance)):
                    raise ValueError(
                        f"Target.distance must be a finite {data.shape[1]}D grid, got shape {distance.shape}"
                    )
                object.__setattr__(self, "distance", distance)
        elif self.distance is not None:
            raise ValueError(f"Target.distance belongs to a 'points' target, not a {self.kind!r} one")
        elif self.kind == "pose":
            if data.ndim != 2 or data.shape[1] not in (2, 3) or data.shape[0] != data.shape[1] + 1:
                raise ValueError(
                    f"Target.data of a 'pose' target must be (d + 1, d): the frame's translation, then "
                    f"its rotation's rows; got {data.shape}"
                )
            if not np.allclose(data[1:] @ data[1:].T, np.eye(data.shape[1]), atol=1e-5):
                raise ValueError("Target.data of a 'pose' target: its rotation rows are not orthonormal")
        elif data.ndim not in (2, 3):
            raise ValueError(f"Target.data of an 'sdf' target must be a 2D or 3D grid, got {data.shape}")
        object.__setattr__(self, "time", time)
        object.__setattr__(self, "weight", weight)
        object.__setattr__(self, "slot", int(self.slot))
        object.__setattr__(self, "data", data)

    @staticmethod
    def from_file(
        path,
        time: float | None,
        bodies: Bodies,
        slot: int,
        camera: Camera | None = None,
        weight: float = 1.0,
        field_kind: str = "sdf",
        threshold: float = 0.5,
        body: str | None = None,
        mesh_as: str = "points",
        bounds=None,
    ) -> Target:
        """A target from a file, by its extension: a mesh (``.obj .stl .ply .glb .off``, world
        coordinates) -> a ``"points"`` target of its vertices (:func:`mesh_surface_points`;
        ``mesh_as="surface"``: with the mesh's distance on the body grid too, a two-sided
        target; ``mesh_as="sdf"``: :func:`sdf_from_mesh` alone); an outline SVG of ``jaxerode
        run`` (2D; ``bounds`` the scene's domain) -> a ``"points"`` target of its points
        (``mesh_as="surface"``: with :func:`outline_to_sdf`); an array
        (``.npy .npz``, or a frame file of ``jaxerode run`` with its body ``body``) ->
        :func:`load_field` with ``field_kind``; a ``.png`` -> :func:`load_silhouette` (needs
        ``camera``). ``time`` in seconds; None takes a frame file's own time and is an error for
        every other file."""
        path = os.fspath(path)
        slot = _check_slot(bodies, slot, f"Target.from_file({path!r})")
        ext = os.path.splitext(path)[1].lower()
        if time is None:
            time = frame_time(path)
            if time is None:
                raise ValueError(
                    f"Target.from_file: {path!r}: give the time the target shows (FILE@SECONDS); only a "
                    "frame file of jaxerode run carries its own"
                )
        if mesh_as not in ("points", "surface", "sdf", "pose"):
            raise ValueError(
                f"Target.from_file: mesh_as must be 'points', 'surface', 'sdf' or 'pose', got {mesh_as!r}"
            )
        if mesh_as == "pose":
            return Target(time, slot, "pose", load_pose(path, body), None, weight)
        if ext in MESH_EXTENSIONS:
            if mesh_as == "sdf":
                return Target(time, slot, "sdf", sdf_from_mesh(path, bodies, slot), None, weight)
            if bodies.ndim != 3:
                raise ValueError(f"Target.from_file: {path!r}: meshes are 3D, the bodies are {bodies.ndim}D")
            mesh = _load_any_mesh(path)
            points, areas = mesh_surface_points(mesh)
            distance = sdf_from_mesh(mesh, bodies, slot) if mesh_as == "surface" else None
            return Target(time, slot, "points", points, None, weight, areas, distance)
        if ext in SVG_EXTENSIONS:
            if bodies.ndim != 2 or bounds is None:
                raise ValueError(
                    f"Target.from_file: {path!r}: an outline SVG needs a 2D scene and its domain"
                )
            # the outlines of the other bodies are not this one's target
            outlines = [
                (c, closed) for c, closed in _svg_outlines(path, bounds) if _in_box(c, bodies, slot).any()
            ]
            if not outlines:
                raise ValueError(f"Target.from_file: {path!r}: no outline lies on body slot {slot}'s grid")
            points = np.concatenate([c for c, _ in outlines])
            areas = np.concatenate([outline_shares(c, closed) for c, closed in outlines])
            inside = _in_box(points, bodies, slot)
            distance = None
            if mesh_as == "surface":
                try:
                    distance = outline_to_sdf(outlines, bodies, slot)
                except ValueError as e:
                    raise ValueError(f"Target.from_file: {path!r}: {e}") from None
            return Target(time, slot, "points", points[inside], None, weight, areas[inside], distance)
        if ext in FIELD_EXTENSIONS:
            return Target(time, slot, "sdf", load_field(path, bodies, slot, field_kind, body), None, weight)
        if ext in IMAGE_EXTENSIONS:
            if camera is None:
                raise ValueError(f"Target.from_file: the silhouette {path!r} needs a camera")
            if camera.ndim != bodies.ndim:
                raise ValueError(
                    f"Target.from_file: {path!r}: the camera is {camera.ndim}D, the bodies {bodies.ndim}D"
                )
            mask = load_silhouette(path, camera, threshold)
            return Target(time, slot, "silhouette", mask, camera, weight)
        known = MESH_EXTENSIONS + SVG_EXTENSIONS + FIELD_EXTENSIONS + IMAGE_EXTENSIONS
        raise ValueError(f"Target.from_file: {path!r} has extension {ext!r}; expected one of {known}")
