"""Meshes in and out of level sets (paper 4.1: a solid body is a level set on a grid of its own).

Host side (numpy, trimesh, scikit-image), outside jit: a mesh file becomes a body's signed
distance (:func:`load_mesh`, :func:`mesh_to_sdf`), and a body's level set becomes a mesh or, in 2D,
polylines for files and previews (:func:`marching_cubes`, :func:`export_mesh`, :func:`contours`,
:func:`write_svg`, :func:`draw_contours`).

Coordinates: a body's grid is in the body's local coordinates (cell ``i`` centred at
``origin + (i + 1/2) * spacing``); a :class:`~jaxerode.Frame` places it in the world. Mesh
vertices given to :func:`mesh_to_sdf` are local; the meshes and polylines that come out are in world
coordinates. Signed distance: negative inside, positive outside, length units.
"""

from __future__ import annotations

import itertools
import os
import xml.etree.ElementTree as ET

import numpy as np
import scipy.ndimage
import skimage.measure
import trimesh

from ._files import atomic_write
from ._grid import Grid

MESH_FORMATS = (".obj", ".stl", ".ply", ".glb")

# Exact distances are computed for the cells within this many cells of the surface; the sign can
# be carried from the band to the rest of the grid only if the band is thicker than a cell diagonal
# (sqrt(3) cells), so that no surface passes between a far cell and its nearest band cell.
_BAND = 3.0
_MIN_BAND = 1.8
# Pairs (cell, triangle) evaluated at once: small enough that numpy's temporaries stay in cache
# (measured 2.5 times faster than chunks of 2^20 pairs).
_CHUNK = 1 << 16
# The permissions a new file gets (mkstemp's are owner-only); read once, as os.umask can only be
# read by setting it.


# ---------------------------------------------------------------------------------------------
# Files.


def _file_label(mesh) -> str:
    meta = mesh.metadata or {}
    name = meta.get("file_path") or meta.get("file_name")
    return f"mesh {name!r}" if name else "mesh"


def _extension(path, what: str) -> str:
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in MESH_FORMATS:
        raise ValueError(f"{what}: {os.fspath(path)!r} has extension {ext!r}; expected one of {MESH_FORMATS}")
    return ext


def load_mesh(path) -> trimesh.Trimesh:
    """Read a triangle mesh from an OBJ, STL, PLY or GLB file (vertices in the file's length units).

    A GLB scene is flattened into one mesh (each node's transform applied). Vertices that coincide
    are welded, whatever their texture coordinates or normals, so that a closed surface split by
    its material seams reads as watertight. The file's path is kept in ``mesh.metadata["file_path"]``
    for the messages of :func:`mesh_to_sdf`.

    Raises ``ValueError`` naming the file if it is missing, has another extension, cannot be
    parsed, or holds no triangles.
    """
    path = os.fspath(path)
    ext = _extension(path, "load_mesh")
    if not os.path.isfile(path):
        raise ValueError(f"load_mesh: no such file {path!r}")
    try:
        mesh = trimesh.load(path, file_type=ext[1:], force="mesh", process=True)
    except Exception as e:  # trimesh raises many types for a malformed file
        raise ValueError(f"load_mesh: cannot read {path!r} as {ext[1:].upper()}: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"load_mesh: {path!r} holds no triangles")
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    mesh.metadata["file_path"] = path
    return mesh


def export_mesh(mesh: trimesh.Trimesh, path) -> None:
    """Write ``mesh`` to ``path`` as OBJ, PLY, STL or GLB, by its extension, atomically.

    Raises ``ValueError`` naming the path for any other extension or a missing folder.
    """
    path = os.fspath(path)
    ext = _extension(path, "export_mesh")
    atomic_write(path, lambda tmp: mesh.export(tmp, file_type=ext[1:]))


# ---------------------------------------------------------------------------------------------
# Mesh -> signed distance.


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _sub(u, v):
    return (u[0] - v[0], u[1] - v[1], u[2] - v[2])


def _closest_points(p, a, b, c):
    """Closest points on triangles ``(a, b, c)`` to points ``p``, pairwise; each argument a tuple of
    three coordinate arrays (components apart, so every operation is on contiguous arrays).

    Ericson, Real-Time Collision Detection 5.1.5: the Voronoi region of the point decides between a
    vertex, an edge and the face. Returns the squared distances, the closest points (a tuple of
    coordinates) and the region's feature: 0 the face, 1, 2, 3 the vertices a, b, c, 4, 5, 6 the
    edges ab, bc, ca.
    """
    ab, ac = _sub(b, a), _sub(c, a)
    ap, bp, cp = _sub(p, a), _sub(p, b), _sub(p, c)
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    def ratio(num, den):
        return num / np.where(den != 0, den, 1.0)

    in_a = (d1 <= 0) & (d2 <= 0)
    in_b = (d3 >= 0) & (d4 <= d3)
    in_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    in_c = (d6 >= 0) & (d5 <= d6)
    in_ca = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    in_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    # barycentric weights (of b and c) of the closest point in each region, the first match wins
    conds = [in_a, in_b, in_ab, in_c, in_ca, in_bc]
    denom = ratio(1.0, va + vb + vc)
    t_bc = ratio(d4 - d3, (d4 - d3) + (d5 - d6))
    v = np.select(conds, [0.0, 1.0, ratio(d1, d1 - d3), 0.0, 0.0, 1.0 - t_bc], vb * denom)
    w = np.select(conds, [0.0, 0.0, 0.0, 1.0, ratio(d2, d2 - d6), t_bc], vc * denom)
    feature = np.select(conds, [1, 2, 4, 3, 6, 5], 0).astype(np.int8)
    q = tuple(a[i] + v * ab[i] + w * ac[i] for i in range(3))
    r = _sub(p, q)
    return _dot(r, r), q, feature


def _cell_ranges(lo, hi, grid: Grid):
    """Index ranges ``[start, stop)`` per axis of the cells whose centres lie in boxes ``[lo, hi]``."""
    o = np.asarray(grid.origin)
    h = np.asarray(grid.spacing)
    n = np.asarray(grid.shape)
    start = np.clip(np.ceil((lo - o) / h - 0.5), 0, n).astype(np.int64)
    stop = np.clip(np.floor((hi - o) / h - 0.5) + 1, 0, n).astype(np.int64)
    return start, np.maximum(stop, start)


def _ragged_pairs(start, stop):
    """All (triangle, cell) pairs with the cell in the triangle's index box ``[start, stop)``:
    the triangle of each pair and the cell's index per axis."""
    ext = (stop - start).astype(np.int32)
    count = np.prod(ext, axis=1, dtype=np.int64)
    tri = np.repeat(np.arange(len(count)), count)
    first = np.cumsum(count) - count
    k = (np.arange(tri.size) - first[tri]).astype(np.int32)
    e = ext[tri]
    # unravel k within each triangle's own box (C order), then offset into the grid
    kz = k % e[:, 2]
    ky = (k // e[:, 2]) % e[:, 1]
    kx = k // (e[:, 2] * e[:, 1])
    s = start[tri]
    return tri, (kx + s[:, 0], ky + s[:, 1], kz + s[:, 2])


def _split_boxes(start, stop, limit):
    """Cut the index boxes of more than ``limit`` cells into slabs along axis 0, so that one large
    triangle does not make one huge chunk. Returns the box -> triangle map and the new boxes."""
    ext = stop - start
    count = np.prod(ext, axis=1)
    owner = np.arange(len(start))
    big = np.nonzero(count > limit)[0]
    if big.size == 0:
        return owner, start, stop
    keep = np.ones(len(start), bool)
    keep[big] = False
    owners, starts, stops = [owner[keep]], [start[keep]], [stop[keep]]
    for t in big:
        rows = max(1, limit // int(ext[t, 1] * ext[t, 2]))
        lo = np.arange(start[t, 0], stop[t, 0], rows)
        s = np.repeat(start[t][None], len(lo), axis=0)
        e = np.repeat(stop[t][None], len(lo), axis=0)
        s[:, 0] = lo
        e[:, 0] = np.minimum(lo + rows, stop[t, 0])
        owners.append(np.full(len(lo), t))
        starts.append(s)
        stops.append(e)
    return np.concatenate(owners), np.concatenate(starts), np.concatenate(stops)


def _chunks_by_count(count, limit):
    """Split consecutive items into runs whose counts add up to at most ``limit`` (one item may exceed it)."""
    bounds, total, begin = [], 0, 0
    for i, c in enumerate(count):
        if total and total + c > limit:
            bounds.append((begin, i))
            begin, total = i, 0
        total += c
    bounds.append((begin, len(count)))
    return bounds


def _centres(grid: Grid) -> np.ndarray:
    """Cell centres of ``grid`` as float64 numpy, ``(cells, d)`` in C order, whatever JAX's precision."""
    axes = [o + (np.arange(n) + 0.5) * h for o, n, h in zip(grid.origin, grid.shape, grid.spacing)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, grid.ndim)


def _band_distances(vertices, faces, grid: Grid, width: float):
    """Exact squared distance, closest point, triangle and feature for each cell within ``width``
    of the surface (the rest stay at infinity)."""
    # zero-area triangles add no surface (their edges are their neighbours'), and no sign: skip them
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    ids = np.nonzero(np.any(np.cross(v1 - v0, v2 - v0) != 0, axis=1))[0]
    tris = vertices[faces[ids]]
    start, stop = _cell_ranges(tris.min(axis=1) - width, tris.max(axis=1) + width, grid)
    box_tri, start, stop = _split_boxes(start, stop, _CHUNK)
    count = np.prod(stop - start, axis=1)
    # a cell within width of a triangle is within width of its circumscribing ball: a cheap first cut
    mid = tris.mean(axis=1)
    reach = (np.sqrt(((tris - mid[:, None]) ** 2).sum(-1).max(axis=1)) + width) ** 2
    corner = [tuple(np.ascontiguousarray(tris[:, k, i]) for i in range(3)) for k in range(3)]
    axes = [o + (np.arange(n) + 0.5) * h for o, n, h in zip(grid.origin, grid.shape, grid.spacing)]
    ncell = int(np.prod(grid.shape))
    best = np.full(ncell, np.inf)
    closest = np.zeros((3, ncell))
    which = np.zeros(ncell, np.int64)
    feature = np.zeros(ncell, np.int8)
    for begin, end in _chunks_by_count(count, _CHUNK):
        box, idx = _ragged_pairs(start[begin:end], stop[begin:end])
        if box.size == 0:
            continue
        tri = box_tri[box + begin]
        p = tuple(axes[i][idx[i]] for i in range(3))
        near = sum((p[i] - mid[tri, i]) ** 2 for i in range(3)) <= reach[tri]
        tri = tri[near]
        p = tuple(c[near] for c in p)
        cell = np.ravel_multi_index(tuple(i[near] for i in idx), grid.shape)
        d2, q, f = _closest_points(p, *(tuple(c[tri] for c in k) for k in corner))
        np.minimum.at(best, cell, d2)
        # pairs that attain their cell's minimum (ties: any one of them is a closest point)
        win = d2 <= best[cell]
        cw = cell[win]
        for i in range(3):
            closest[i, cw] = q[i][win]
        which[cw] = tri[win]
        feature[cw] = f[win]
    inside_band = best <= width * width
    best[~inside_band] = np.inf
    return best, closest.T, ids[which], feature, inside_band


def _pseudonormal_sign(mesh, points, closest, which, feature):
    """Sign of ``(p - q) . n`` with ``n`` the angle-weighted pseudonormal of the closest feature
    (Baerentzen and Aanaes 2005): correct at any distance from a closed, consistently wound mesh."""
    fn = mesh.face_normals
    # vertex pseudonormals: face normals weighted by the face's angle at the vertex
    vn = np.zeros((len(mesh.vertices), 3))
    np.add.at(vn, mesh.faces.ravel(), (mesh.face_angles[:, :, None] * fn[:, None, :]).reshape(-1, 3))
    # edge pseudonormals: the sum of the two faces' normals
    fe = mesh.faces_unique_edges
    en = np.zeros((len(mesh.edges_unique), 3))
    np.add.at(en, fe.ravel(), np.repeat(fn, 3, axis=0))
    t = which
    n = fn[t]
    for k in range(3):
        on_vertex = feature == k + 1
        n[on_vertex] = vn[mesh.faces[t[on_vertex], k]]
        on_edge = feature == k + 4
        n[on_edge] = en[fe[t[on_edge], k]]
    return np.where(np.einsum("ij,ij->i", points - closest, n) < 0, -1.0, 1.0)


def _solid_angles(p, a, b, c):
    """Solid angles of triangles ``(a, b, c)`` seen from points ``p``, pairwise, each a tuple of
    coordinate arrays (Van Oosterom and Strackee 1983:
    ``tan(Omega / 2) = a.(b x c) / (|a||b||c| + (a.b)|c| + (b.c)|a| + (c.a)|b|)``, with ``a, b, c``
    relative to ``p``). Signed: positive when the triangle winds counter-clockwise seen from ``p``.
    """
    a, b, c = _sub(a, p), _sub(b, p), _sub(c, p)
    la, lb, lc = (np.sqrt(_dot(v, v)) for v in (a, b, c))
    bxc = (b[1] * c[2] - b[2] * c[1], b[2] * c[0] - b[0] * c[2], b[0] * c[1] - b[1] * c[0])
    den = la * lb * lc + _dot(a, b) * lc + _dot(b, c) * la + _dot(c, a) * lb
    return 2.0 * np.arctan2(_dot(a, bxc), den)


def _kd_order(x):
    """A permutation of the ``2^k`` points ``x`` after which every aligned run of ``2^j`` points is a
    node of a balanced kd-tree: each node is split at its median along its longest extent, so runs
    are compact clusters."""
    n = len(x)
    order = np.arange(n)
    size = n
    while size > 1:
        idx = order.reshape(-1, size)
        pts = x[idx]  # (nodes, size, 3)
        axis = np.argmax(pts.max(axis=1) - pts.min(axis=1), axis=1)
        key = np.take_along_axis(pts, axis[:, None, None], axis=2)[..., 0]
        order = np.take_along_axis(idx, np.argsort(key, axis=1, kind="stable"), axis=1).ravel()
        size //= 2
    return order


_LEAF = 8
_FANOUT = 8


def winding_numbers(mesh: trimesh.Trimesh, points, beta: float = 2.0) -> np.ndarray:
    """Generalised winding number of ``mesh`` at ``points`` (``(n, 3)``, the mesh's length units).

    ``w(p) = sum over triangles of Omega(p) / (4 pi)`` (Jacobson, Kavan and Sorkine-Hornung 2013):
    1 inside a closed outward-wound surface, 0 outside, and a smooth value in between near holes,
    so ``|w| > 1/2`` is an inside test that tolerates holes, gaps and overlapping parts.

    Evaluated as Barill et al. (2018) do, by a Barnes-Hut tree: a balanced kd-tree over the
    triangles' centroids gives clusters of 8, 64, 512, ... triangles; a cluster farther than ``beta``
    times its radius from a point counts through its dipole, ``A . (c - p) / (4 pi |c - p|^3)``
    with ``A`` its area vector and ``c`` its area centroid, the others are opened, down to exact
    solid angles for the leaves. The far-field error is a small fraction of each far cluster's
    share (of order ``1 / beta^2``), far from the 1/2 margin that decides the sign. Cost about
    points times log(triangles), vectorised over (point, cluster) pairs level by level.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    tris = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)]
    out = np.zeros(len(pts))
    if len(tris) == 0 or len(pts) == 0:
        return out
    sizes = [_LEAF]
    while sizes[-1] < len(tris):
        sizes.append(sizes[-1] * _FANOUT)
    # pad with degenerate triangles at the last vertex (zero area, zero solid angle) to a power of
    # the fanout, then sort into a kd-tree whose aligned runs are the clusters
    pad = sizes[-1] - len(tris)
    tris = np.concatenate([tris, np.broadcast_to(tris[-1, :1], (pad, 3, 3))])
    tris = tris[_kd_order(tris.mean(axis=1))]
    area_vec = 0.5 * np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area = np.linalg.norm(area_vec, axis=-1)
    mid = tris.mean(axis=1)
    levels = []  # per level, coarse first: (centre, dipole, radius) of each cluster
    for size in reversed(sizes):
        k = len(tris) // size
        a = area.reshape(k, size)
        tot = a.sum(axis=1)
        plain = mid.reshape(k, size, 3).mean(axis=1)
        centre = np.where(
            tot[:, None] > 0,
            np.einsum("km,kmi->ki", a, mid.reshape(k, size, 3)) / np.maximum(tot, 1e-300)[:, None],
            plain,
        )
        dipole = area_vec.reshape(k, size, 3).sum(axis=1)
        radius = np.linalg.norm(tris.reshape(k, size * 3, 3) - centre[:, None], axis=-1).max(axis=1)
        levels.append((centre, dipole, radius))
    corners = [tuple(np.ascontiguousarray(tris[:, j, i]) for i in range(3)) for j in range(3)]
    step = max(1, _CHUNK // (4 * _FANOUT * _LEAF)) * 16
    for s in range(0, len(pts), step):
        p = pts[s : s + step]
        pt = np.arange(len(p))
        cl = np.zeros(len(p), np.int64)
        w = np.zeros(len(p))
        for depth, (centre, dipole, radius) in enumerate(levels):
            r = centre[cl] - p[pt]
            dist = np.sqrt(np.einsum("ij,ij->i", r, r))
            far = dist > beta * radius[cl]
            dip = np.einsum("ij,ij->i", dipole[cl[far]], r[far]) / dist[far] ** 3
            w += np.bincount(pt[far], dip, minlength=len(p))
            pt, cl = pt[~far], cl[~far]
            if depth + 1 < len(levels):  # open the near clusters
                pt = np.repeat(pt, _FANOUT)
                cl = (cl[:, None] * _FANOUT + np.arange(_FANOUT)).ravel()
        # the near leaves, exactly
        pt = np.repeat(pt, _LEAF)
        tri = (cl[:, None] * _LEAF + np.arange(_LEAF)).ravel()
        q = tuple(np.ascontiguousarray(p[pt, i]) for i in range(3))
        om = _solid_angles(q, *(tuple(c[tri] for c in k) for k in corners))
        w = w * (1.0 / (4 * np.pi)) + np.bincount(pt, om, minlength=len(p)) / (4 * np.pi)
        out[s : s + step] = w
    return out


def _open_edges(mesh) -> str:
    """How the mesh fails to be closed: its boundary and non-manifold edges, in words."""
    _, count = np.unique(np.asarray(mesh.edges_sorted), axis=0, return_counts=True)
    boundary, nonmanifold = int(np.sum(count == 1)), int(np.sum(count > 2))
    parts = [f"{boundary} boundary edges (edges of only one triangle)"]
    if nonmanifold:
        parts.append(f"{nonmanifold} edges shared by more than two triangles")
    return " and ".join(parts)


def mesh_to_sdf(mesh: trimesh.Trimesh, grid: Grid, robust: bool = False, band: float = _BAND) -> np.ndarray:
    """Signed distance of ``mesh`` at the cell centres of ``grid`` (length units; numpy float64,
    shape ``grid.shape``; negative inside).

    The mesh's vertices are in the body's local coordinates, those of ``grid``. Scheme:

    * Unsigned distance: exact point-to-triangle distance (Ericson 5.1.5) for every cell within
      ``band`` cells (of the largest spacing) of the surface, found through each triangle's
      bounding box, so the cost is about the surface area in cells times ``band``. A farther cell
      takes the exact distance to the triangle that holds the closest point of its nearest band
      cell (closest-point propagation through scipy's Euclidean distance transform): an upper
      bound on the distance, exact when the two cells' closest points share a triangle, and
      otherwise too large by a fraction of a cell (under a quarter of a cell for a sphere of 20
      cells' radius). The surface should lie inside the grid: parts outside it are seen only by
      the band cells near the grid's edge.
    * Sign: with ``robust=False`` the mesh must be closed (every edge shared by exactly two
      triangles) and consistently wound; the band's sign is that of the angle-weighted pseudonormal
      at the closest point (Baerentzen and Aanaes 2005), exact at any distance; an inside-out mesh
      (negative volume) is read the right way round. With ``robust=True`` the band's sign is the
      generalised winding number's (:func:`winding_numbers`, inside where ``|w| > 1/2``), which
      tolerates holes, gaps and self-intersections. Far cells take the sign of their nearest band
      cell, which is exact for a closed surface when the band is thicker than a cell diagonal; across
      a hole the sign flips where the winding number crosses 1/2, so phi jumps there: reinitialise
      the level set to make it a distance again.

    Raises ``ValueError`` for a grid that is not 3D, a mesh without triangles, a mesh that does not
    come within ``band`` cells of any cell, or (with ``robust=False``) a mesh that is not closed,
    naming its file and the number of open edges.
    """
    if grid.ndim != 3:
        raise ValueError(f"mesh_to_sdf: grid must be 3D, got shape {grid.shape}")
    if not band >= _MIN_BAND:
        raise ValueError(f"mesh_to_sdf: band must be at least {_MIN_BAND} cells, got {band!r}")
    label = _file_label(mesh)
    if len(mesh.faces) == 0:
        raise ValueError(f"mesh_to_sdf: {label} has no triangles")
    flip = False
    if not robust:
        if not mesh.is_watertight:
            raise ValueError(
                f"mesh_to_sdf: {label} is not watertight: {_open_edges(mesh)}; its inside is "
                "undefined. Repair it, or pass robust=True to take the sign from the generalised "
                "winding number"
            )
        if not mesh.is_winding_consistent:
            raise ValueError(
                f"mesh_to_sdf: {label} is closed but its triangles are not consistently wound; fix it "
                "(trimesh.repair.fix_normals) or pass robust=True"
            )
        flip = mesh.volume < 0
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    width = band * max(grid.spacing)
    d2, closest, which, feature, in_band = _band_distances(vertices, faces, grid, width)
    if not in_band.any():
        raise ValueError(
            f"mesh_to_sdf: {label} (bounds {vertices.min(0).tolist()} to {vertices.max(0).tolist()}) does "
            f"not come within {band} cells of any cell of the grid (origin {grid.origin}, size {grid.size})"
        )
    centres = _centres(grid)
    if robust:
        w = winding_numbers(mesh, centres[in_band])
        band_sign = np.where(np.abs(w) > 0.5, -1.0, 1.0)
    else:
        band_sign = _pseudonormal_sign(
            mesh, centres[in_band], closest[in_band], which[in_band], feature[in_band]
        )
        if flip:
            band_sign = -band_sign
    sign = np.zeros(len(centres))
    sign[in_band] = band_sign
    dist = np.sqrt(d2)
    far = ~in_band
    if far.any():
        nearest = scipy.ndimage.distance_transform_edt(
            far.reshape(grid.shape), sampling=grid.spacing, return_distances=False, return_indices=True
        )
        src = np.ravel_multi_index(tuple(nearest), grid.shape).ravel()[far]
        # the exact distance to the triangle that holds the band cell's closest point: no more
        # than the distance to that point, and equal to the true distance when the closest point
        # of the far cell lies on the same triangle
        tri = which[src]
        pts = centres[far]
        d2_far = np.empty(len(pts))
        for s in range(0, len(pts), _CHUNK):
            t = vertices[faces[tri[s : s + _CHUNK]]]
            p = tuple(pts[s : s + _CHUNK, i] for i in range(3))
            d2_far[s : s + _CHUNK] = _closest_points(
                p, *(tuple(t[:, k, i] for i in range(3)) for k in range(3))
            )[0]
        dist[far] = np.sqrt(d2_far)
        sign[far] = sign[src]
    return (sign * dist).reshape(grid.shape)


# ---------------------------------------------------------------------------------------------
# Level set -> mesh, polylines.


def _frame_affine(frame, ndim: int):
    """``(A, t)`` with ``x_world = A x_local + t`` for a single (unstacked) frame; identity if None."""
    if frame is None:
        return np.eye(ndim), np.zeros(ndim)
    r = np.asarray(frame.rotation, np.float64)
    t = np.asarray(frame.translation, np.float64)
    s = np.asarray(frame.scale, np.float64)
    if r.shape != (ndim, ndim) or t.shape != (ndim,) or s.shape != ():
        raise ValueError(
            f"frame must be a single {ndim}D frame, got rotation {r.shape}, translation {t.shape}, "
            f"scale {s.shape}"
        )
    return s * r, t


def _check_field(phi, grid: Grid, ndim: int, what: str) -> np.ndarray:
    phi = np.asarray(phi, np.float64)
    if grid.ndim != ndim:
        raise ValueError(f"{what}: grid must be {ndim}D, got shape {grid.shape}")
    if phi.shape != grid.shape:
        raise ValueError(f"{what}: phi has shape {phi.shape}, grid.shape is {grid.shape}")
    bad = int(np.sum(~np.isfinite(phi)))
    if bad:
        raise ValueError(f"{what}: phi holds {bad} NaN or infinite values")
    return phi


def _cropped(phi: np.ndarray, grid: Grid, level: float):
    """The part of ``phi`` that holds the surface ``phi = level``, and its crossing cubes.

    A cube of ``2^d`` neighbouring cell centres holds surface when its corners lie on both sides
    of ``level``. The grid is seen with one ghost layer outside ``level`` around it, so a solid that
    reaches the grid's edge is closed on the grid's outer faces. Returns ``(crop, mask, offset)``: the field over the
    bounding box of those cubes (ghost layers included where needed), a mask of ``crop``'s shape that
    marks their corners for scikit-image, and the cell index of ``crop[0, ...]``; ``None`` if there
    is no surface.
    """
    inside = np.pad(phi <= level, 1)
    if not inside.any():
        return None
    n = inside.shape
    any_in = np.zeros(tuple(k - 1 for k in n), bool)
    all_in = np.ones_like(any_in)
    for corner in itertools.product((0, 1), repeat=phi.ndim):
        v = inside[tuple(slice(c, k - 1 + c) for c, k in zip(corner, n))]
        any_in |= v
        all_in &= v
    cubes = any_in & ~all_in
    lo, hi = [], []
    for a in range(phi.ndim):
        idx = np.nonzero(cubes.any(axis=tuple(b for b in range(phi.ndim) if b != a)))[0]
        # padded cube i spans padded cells i and i + 1, that is cells i - 1 and i
        lo.append(int(idx[0]) - 1)
        hi.append(int(idx[-1]) + 1)
    pad = [(int(a < 0), int(b > k)) for a, b, k in zip(lo, hi, phi.shape)]
    crop = phi[tuple(slice(max(a, 0), min(b, k)) for a, b, k in zip(lo, hi, phi.shape))]
    if any(p for pair in pad for p in pair):
        # ghosts mirror the edge cells across level, so a solid that reaches the grid's edge is
        # closed on the edge's faces, half a cell beyond the last centres; the floor keeps them out
        crop = np.pad(crop, pad, mode="edge")
        floor = 1e-6 * min(grid.spacing)
        for axis, (before, after) in enumerate(pad):
            for side in [0] * before + [-1] * after:
                # v -> level + max(|v - level|, floor) is idempotent: corner ghosts may be seen twice
                ghost = crop[(slice(None),) * axis + (side,)]
                ghost[...] = level + np.maximum(np.abs(ghost - level), floor)
    # Mark each crossing cube at both its lowest and its highest corner: scikit-image (0.26) reads a
    # cube's mask at its highest corner, and marking both keeps this right if that ever changes.
    # Crop element j is padded cell lo + 1 + j, the lowest corner of padded cube lo + 1 + j.
    mask = np.zeros(crop.shape, bool)
    mask[tuple(slice(0, -1) for _ in lo)] = cubes[tuple(slice(a + 1, b) for a, b in zip(lo, hi))]
    mask[tuple(slice(1, None) for _ in lo)] |= cubes[tuple(slice(a + 1, b) for a, b in zip(lo, hi))]
    return crop, mask, np.asarray(lo, np.float64)


def marching_cubes(phi, grid: Grid, frame=None, level: float = 0.0) -> trimesh.Trimesh:
    """The surface ``phi = level`` of a 3D body field as a triangle mesh in world coordinates.

    ``phi`` (``grid.shape``, length units) lives at the cell centres of ``grid`` (the body's local
    coordinates); ``frame`` (:class:`~jaxerode.Frame`, identity if None) maps the vertices to
    the world. Lewiner marching cubes (scikit-image, in float32), linear interpolation along cell
    edges, run only over the cubes whose corners straddle ``level`` (cropped to their bounding box,
    masked within it): about 15 ms for a sphere of 28 cells' radius on a 160 x 80 x 160 grid. A
    solid that reaches the grid's edge is closed on the grid's outer faces by a ghost layer that
    mirrors the edge cells across ``level``. Degenerate triangles are dropped; faces wind
    counter-clockwise seen from outside, so normals point out and the volume is positive. No
    surface (phi above ``level`` everywhere) gives an empty mesh.
    """
    phi = _check_field(phi, grid, 3, "marching_cubes")
    A, t = _frame_affine(frame, 3)
    cropped = _cropped(phi, grid, level)
    if cropped is None:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
    crop, mask, offset = cropped
    # 'descent' (the solid is the side of lower values) winds the faces outward, right-handed
    verts, faces, _, _ = skimage.measure.marching_cubes(
        crop.astype(np.float32), level, gradient_direction="descent", allow_degenerate=False, mask=mask
    )
    h = np.asarray(grid.spacing)
    local = np.asarray(grid.origin) + (verts + offset + 0.5) * h
    world = local @ A.T + t
    if np.linalg.det(A) < 0:  # a reflection turns the winding inside out
        faces = faces[:, ::-1]
    return trimesh.Trimesh(world, faces, process=False)


def contours(phi, grid: Grid, frame=None, level: float = 0.0) -> list[np.ndarray]:
    """The curves ``phi = level`` of a 2D body field as polylines in world coordinates.

    Each is a ``(k, 2)`` array of world points; closed curves repeat their first point at the end.
    Marching squares (scikit-image ``find_contours``), linear along cell edges, at the cell centres
    of ``grid`` (the body's local coordinates, mapped by ``frame``; identity if None). A solid that
    reaches the grid's edge is closed along the grid's outer faces, as in :func:`marching_cubes`.
    Curves run counter-clockwise around the solid (positive shoelace area), holes clockwise. No
    curve gives an empty list.
    """
    phi = _check_field(phi, grid, 2, "contours")
    A, t = _frame_affine(frame, 2)
    cropped = _cropped(phi, grid, level)
    if cropped is None:
        return []
    crop, _, offset = cropped
    # 'low' winds around the low (solid) side counter-clockwise in (x, y) = (row, column)
    lines = skimage.measure.find_contours(crop, level, positive_orientation="low")
    h, o = np.asarray(grid.spacing), np.asarray(grid.origin)
    out = [(o + (c + offset + 0.5) * h) @ A.T + t for c in lines]
    if np.linalg.det(A) < 0:
        out = [c[::-1] for c in out]
    return out


def _check_bounds(bounds, what: str):
    b = np.asarray(bounds, np.float64)
    if b.shape != (2, 2) or not np.all(np.isfinite(b)) or not np.all(b[1] > b[0]):
        raise ValueError(
            f"{what}: bounds must be ((xmin, ymin), (xmax, ymax)) with max > min, got {bounds!r}"
        )
    return b


def write_svg(
    curves,
    path,
    bounds,
    stroke: str = "black",
    stroke_width: float | None = None,
    fill: str = "none",
    width_px: int = 800,
) -> None:
    """Write polylines (world coordinates) to an SVG file, atomically.

    ``bounds = ((xmin, ymin), (xmax, ymax))`` is the world rectangle the picture shows (length
    units); the view box is in world units with y up, as in the previews. ``stroke_width`` is in
    world units (default: 1/400 of the picture's width); ``width_px`` sets the picture's nominal
    size. Closed curves become closed paths, so ``fill`` paints the solid (with holes, by the
    even-odd rule).
    """
    b = _check_bounds(bounds, "write_svg")
    (x0, y0), (x1, y1) = b
    w, h = x1 - x0, y1 - y0
    sw = w / 400 if stroke_width is None else float(stroke_width)
    svg = ET.Element(
        "svg",
        xmlns="http://www.w3.org/2000/svg",
        width=f"{int(width_px)}",
        height=f"{max(1, round(width_px * h / w))}",
        viewBox=f"0 0 {w:.9g} {h:.9g}",
    )
    group = ET.SubElement(
        svg, "g", fill=fill, stroke=stroke, **{"stroke-width": f"{sw:.6g}", "fill-rule": "evenodd"}
    )
    d = []
    for c in curves:
        c = np.asarray(c, np.float64)
        if c.ndim != 2 or c.shape[1] != 2:
            raise ValueError(f"write_svg: each curve must be a (k, 2) array, got shape {c.shape}")
        if len(c) < 2:
            continue
        closed = len(c) > 2 and np.array_equal(c[0], c[-1])
        pts = c[:-1] if closed else c
        # y up in the world, down in SVG
        xy = " L".join(f"{x - x0:.7g},{y1 - y:.7g}" for x, y in pts)
        d.append(f"M{xy}{' Z' if closed else ''}")
    if d:
        ET.SubElement(group, "path", d=" ".join(d))
    tree = ET.ElementTree(svg)
    path = os.fspath(path)
    atomic_write(path, lambda tmp: tree.write(tmp, encoding="utf-8", xml_declaration=True))


def draw_contours(image, curves, bounds, color=(255, 255, 255)) -> np.ndarray:
    """Polylines (world coordinates) drawn on a copy of an RGB image, one pixel wide.

    ``image`` is ``(H, W, 3)`` uint8 showing the world rectangle ``bounds = ((xmin, ymin), (xmax,
    ymax))`` the way :func:`jaxerode.outputs.preview_image` does: row 0 at the top (largest y),
    column 0 at the left (smallest x), each pixel an equal share of the extent. Each segment is
    sampled at least twice per pixel and every pixel it passes through is set to ``color``;
    points outside the image are skipped. Returns the new image.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"draw_contours: image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    b = _check_bounds(bounds, "draw_contours")
    rows, cols = img.shape[:2]
    (x0, y0), (x1, y1) = b
    out = img.copy()
    rgb = np.asarray(color, np.uint8)
    for c in curves:
        c = np.asarray(c, np.float64)
        if c.ndim != 2 or c.shape[1] != 2:
            raise ValueError(f"draw_contours: each curve must be a (k, 2) array, got shape {c.shape}")
        if len(c) == 0:
            continue
        # continuous pixel coordinates: pixel (r, k) covers [k, k + 1) x [r, r + 1)
        px = np.stack([(c[:, 0] - x0) / (x1 - x0) * cols, (y1 - c[:, 1]) / (y1 - y0) * rows], -1)
        if len(px) == 1:
            samples = px
        else:
            seg = np.diff(px, axis=0)
            n = np.ceil(2 * np.abs(seg).max(axis=1)).astype(np.int64) + 1
            s = np.repeat(np.arange(len(seg)), n)
            frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(np.maximum(n - 1, 1), n)
            samples = px[s] + frac[:, None] * seg[s]
        k = np.floor(samples[:, 0]).astype(np.int64)
        r = np.floor(samples[:, 1]).astype(np.int64)
        ok = (k >= 0) & (k < cols) & (r >= 0) & (r < rows)
        out[r[ok], k[ok]] = rgb
    return out
