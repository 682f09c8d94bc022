"""Meshes in and out of level sets: mesh -> signed distance -> marching cubes round trips, the
winding-number sign, files, frames, and 2D contours, against analytic and independent answers."""

import inspect
import os
import xml.etree.ElementTree as ET

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import jaxerode.meshes
from jaxerode import meshes, _shapes as shapes
from jaxerode._frame import Frame
from jaxerode._grid import Grid


def _centres(grid):
    axes = [o + (np.arange(n) + 0.5) * h for o, n, h in zip(grid.origin, grid.shape, grid.spacing)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def _hausdorff(a: trimesh.Trimesh, b: trimesh.Trimesh, n=60000):
    """Symmetric Hausdorff distance estimated from dense surface samples of both meshes (vertices
    included, so corners count)."""
    pa = np.concatenate([trimesh.sample.sample_surface(a, n, seed=1)[0], a.vertices])
    pb = np.concatenate([trimesh.sample.sample_surface(b, n, seed=2)[0], b.vertices])
    return max(cKDTree(pb).query(pa)[0].max(), cKDTree(pa).query(pb)[0].max())


GRID64 = Grid((64, 64, 64), 2.6 / 64, origin=(-1.3, -1.3, -1.3))


def _test_meshes():
    box = trimesh.creation.box((1.6, 1.1, 2.0))
    box.apply_translation([0.013, -0.021, 0.007])  # faces off the cell centres
    return {
        "icosphere": trimesh.creation.icosphere(subdivisions=3, radius=1.0),
        "box": box,
        "torus": trimesh.creation.torus(major_radius=0.8, minor_radius=0.35),
    }


@pytest.fixture(scope="module")
def round_trips():
    out = {}
    for name, mesh in _test_meshes().items():
        phi = meshes.mesh_to_sdf(mesh, GRID64)
        out[name] = (mesh, phi, meshes.marching_cubes(phi, GRID64))
    return out


@pytest.mark.parametrize("name", ["icosphere", "box", "torus"])
def test_mesh_sdf_marching_cubes_round_trip(round_trips, name):
    mesh, phi, back = round_trips[name]
    assert phi.shape == GRID64.shape and phi.dtype == np.float64
    assert back.is_watertight and back.is_winding_consistent
    assert back.volume > 0
    assert abs(back.volume / mesh.volume - 1) < 0.01
    assert _hausdorff(mesh, back) < GRID64.spacing[0]


def test_sdf_of_an_icosphere_matches_the_sphere_near_its_surface():
    g = Grid((40, 40, 40), 2.4 / 40, origin=(-1.2, -1.2, -1.2))
    h = g.spacing[0]
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    phi = meshes.mesh_to_sdf(mesh, g)
    exact = np.linalg.norm(_centres(g), axis=-1) - 1.0
    # the facets lie within 0.0008 of the sphere: 1.3% of a cell
    near = np.abs(exact) < 2 * h
    assert np.abs(phi - exact)[near].max() < 0.03 * h
    # farther out, the distance is carried from the band: an upper bound, a fraction of a cell high
    assert np.abs(phi - exact).max() < 0.3 * h
    assert np.all(np.sign(phi[np.abs(exact) > 0.05 * h]) == np.sign(exact[np.abs(exact) > 0.05 * h]))


def test_sdf_of_a_box_mesh_is_the_exact_box_distance(monkeypatch):
    """Twelve triangles, whose closest features at the cells are faces, edges and corners: the band
    must reproduce the analytic box distance to rounding, and farther cells bound it from above."""
    g = Grid((30, 24, 28), 0.1, origin=(-1.5, -1.2, -1.4))
    half = np.array([0.73, 0.52, 0.61])
    centre = np.array([0.05, -0.07, 0.02])
    mesh = trimesh.creation.box(2 * half)
    mesh.apply_translation(centre)
    phi = meshes.mesh_to_sdf(mesh, g)
    exact = np.asarray(shapes.box(jnp.asarray(_centres(g)), centre, half))
    band = np.abs(exact) <= 3 * 0.1
    np.testing.assert_allclose(phi[band], exact[band], atol=1e-12)
    far = ~band
    assert np.all(np.abs(phi[far]) >= np.abs(exact[far]) - 1e-12)
    assert np.all(np.abs(phi[far]) <= np.abs(exact[far]) + 0.3 * 0.1)
    np.testing.assert_array_equal(np.sign(phi), np.sign(exact))
    # the work is cut into chunks of pairs, big triangles' boxes into slabs: the answer is the same
    monkeypatch.setattr(meshes, "_CHUNK", 300)
    np.testing.assert_array_equal(meshes.mesh_to_sdf(mesh, g), phi)


def test_sign_at_a_sharp_tip_comes_from_the_vertex_pseudonormal():
    """Above the tip of a thin cone the closest point is the apex, and a side face's normal can
    point away from the cell (the apex's normal cone is far wider than 90 degrees): only the
    angle-weighted pseudonormal gets the sign right there."""
    cone = trimesh.creation.cone(radius=0.12, height=1.6, sections=24)
    cone.apply_translation([0.0, 0.0, -0.9])
    g = Grid((32, 32, 48), 0.05, origin=(-0.8, -0.8, -1.2))
    phi = meshes.mesh_to_sdf(cone, g)
    # a convex solid is the intersection of its faces' half-spaces
    x = _centres(g)
    planes = np.einsum("fi,...i->...f", cone.face_normals, x) - np.sum(
        cone.face_normals * cone.triangles[:, 0], 1
    )
    support = planes.max(axis=-1)
    clear = np.abs(support) > 1e-9
    np.testing.assert_array_equal((phi < 0)[clear], (support < 0)[clear])
    assert np.sum((support < 0) & clear) > 0


def test_winding_number_sign_agrees_with_the_watertight_sign(round_trips):
    for name in ("torus", "box"):
        mesh, phi, _ = round_trips[name]
        robust = meshes.mesh_to_sdf(mesh, GRID64, robust=True)
        np.testing.assert_array_equal(np.sign(robust), np.sign(phi))
        np.testing.assert_array_equal(np.abs(robust), np.abs(phi))


def test_winding_numbers_match_exact_solid_angle_sums():
    mesh = trimesh.creation.torus(major_radius=0.8, minor_radius=0.35)
    rng = np.random.default_rng(3)
    p = rng.uniform(-1.3, 1.3, (300, 3))
    w = meshes.winding_numbers(mesh, p)
    # independent exact sum: Oosterom-Strackee through numpy's own vector ops
    t = mesh.vertices[mesh.faces][None] - p[:, None, None, :]
    a, b, c = t[:, :, 0], t[:, :, 1], t[:, :, 2]
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    num = np.einsum("pti,pti->pt", a, np.cross(b, c))
    den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    exact = (2 * np.arctan2(num, den)).sum(axis=1) / (4 * np.pi)
    assert np.abs(w - exact).max() < 0.05
    q = np.hypot(np.hypot(p[:, 0], p[:, 1]) - 0.8, p[:, 2])  # distance to the torus' core circle
    clear = np.abs(q - 0.35) > 0.02
    np.testing.assert_array_equal((np.abs(w) > 0.5)[clear], (q < 0.35)[clear])


def test_a_mesh_with_a_hole_needs_robust_and_then_works(tmp_path):
    full = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    keep = full.triangles_center[:, 2] < 0.93  # cut a cap off the top
    holed = trimesh.Trimesh(full.vertices, full.faces[keep], process=False)
    holed.remove_unreferenced_vertices()
    path = tmp_path / "holed.ply"
    meshes.export_mesh(holed, path)
    loaded = meshes.load_mesh(path)
    open_edges = np.sum(np.unique(loaded.edges_sorted, axis=0, return_counts=True)[1] == 1)
    assert open_edges > 0
    with pytest.raises(
        ValueError, match=rf"holed\.ply.*not watertight: {open_edges} boundary edges.*robust=True"
    ):
        meshes.mesh_to_sdf(loaded, GRID64)
    phi = meshes.mesh_to_sdf(loaded, GRID64, robust=True)
    r = np.linalg.norm(_centres(GRID64), axis=-1)
    # away from the hole, the sign is the sphere's
    away = (_centres(GRID64)[..., 2] < 0.6) & (np.abs(r - 1) > 0.05)
    np.testing.assert_array_equal((phi < 0)[away], (r < 1)[away])
    back = meshes.marching_cubes(phi, GRID64)
    assert back.is_watertight  # the level set closes the hole
    assert abs(back.volume / full.volume - 1) < 0.03


def test_mesh_to_sdf_rejects_bad_input():
    with pytest.raises(ValueError, match="grid must be 3D"):
        meshes.mesh_to_sdf(trimesh.creation.box(), Grid((8, 8), 0.1))
    with pytest.raises(ValueError, match="does not come within"):
        far = trimesh.creation.box()
        far.apply_translation([50.0, 0.0, 0.0])
        meshes.mesh_to_sdf(far, GRID64)
    flipped = trimesh.creation.icosphere(subdivisions=2)
    flipped.invert()  # inside out: read the right way round
    phi = meshes.mesh_to_sdf(flipped, GRID64)
    assert phi[32, 32, 32] < 0 and phi[0, 0, 0] > 0


# ---------------------------------------------------------------------------------------------
# Files.


@pytest.mark.parametrize("ext", [".obj", ".stl", ".ply", ".glb"])
def test_export_and_load_round_trip_through_every_format(tmp_path, ext):
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=24, minor_sections=12)
    path = tmp_path / f"torus{ext}"
    meshes.export_mesh(mesh, path)
    assert sorted(os.listdir(tmp_path)) == [f"torus{ext}"]  # no temporary file left behind
    back = meshes.load_mesh(path)
    assert back.is_watertight
    np.testing.assert_allclose(back.volume, mesh.volume, rtol=1e-5)
    assert back.metadata["file_path"] == str(path)


def test_a_glb_scene_loads_as_one_mesh(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box((1.0, 1.0, 1.0)), node_name="a")
    scene.add_geometry(
        trimesh.creation.box((0.5, 0.5, 0.5)),
        node_name="b",
        transform=trimesh.transformations.translation_matrix([3, 0, 0]),
    )
    path = tmp_path / "scene.glb"
    scene.export(path)
    mesh = meshes.load_mesh(path)
    np.testing.assert_allclose(mesh.volume, 1.0 + 0.125, rtol=1e-6)
    np.testing.assert_allclose(mesh.bounds, [[-0.5, -0.5, -0.5], [3.25, 0.5, 0.5]], atol=1e-6)


def test_file_errors_name_the_path(tmp_path):
    with pytest.raises(ValueError, match=r"no such file .*absent\.stl"):
        meshes.load_mesh(tmp_path / "absent.stl")
    with pytest.raises(ValueError, match=r"shape\.xyz.*extension '\.xyz'"):
        meshes.load_mesh(tmp_path / "shape.xyz")
    with pytest.raises(ValueError, match=r"out\.fbx.*extension '\.fbx'"):
        meshes.export_mesh(trimesh.creation.box(), tmp_path / "out.fbx")
    with pytest.raises(ValueError, match=r"nowhere.*does not exist"):
        meshes.export_mesh(trimesh.creation.box(), tmp_path / "nowhere" / "out.obj")
    junk = tmp_path / "junk.glb"
    junk.write_bytes(b"this is not a binary glTF file")
    with pytest.raises(ValueError, match=r"cannot read .*junk\.glb"):
        meshes.load_mesh(junk)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing here\n")
    with pytest.raises(ValueError, match=r"empty\.obj"):
        meshes.load_mesh(empty)


# ---------------------------------------------------------------------------------------------
# Marching cubes in the world.


def test_marching_cubes_through_a_frame_scales_and_moves_the_body():
    g = Grid((40, 40, 40), 0.05, origin=(-1.0, -1.0, -1.0))
    x = _centres(g)
    phi = np.asarray(shapes.box(jnp.asarray(x), (0.0, 0.0, 0.0), (0.6, 0.35, 0.45)))
    local = meshes.marching_cubes(phi, g)
    fr = Frame.make(3, translation=[2.0, -1.0, 0.5], rotation=[0.4, -0.3, 0.9], scale=1.7)
    world = meshes.marching_cubes(phi, g, fr)
    assert world.volume > 0 and world.is_watertight
    np.testing.assert_allclose(world.volume, 1.7**3 * local.volume, rtol=1e-5)
    np.testing.assert_allclose(world.center_mass, [2.0, -1.0, 0.5], atol=1e-4)
    np.testing.assert_allclose(
        world.vertices, np.asarray(fr.to_world(jnp.asarray(local.vertices))), atol=1e-10
    )
    with pytest.raises(ValueError, match="single 3D frame"):
        stacked = Frame(
            jnp.stack([fr.rotation] * 2), jnp.stack([fr.translation] * 2), jnp.stack([fr.scale] * 2)
        )
        meshes.marching_cubes(phi, g, stacked)


def test_marching_cubes_closes_solids_at_the_grid_edge_and_handles_no_surface():
    g = Grid((20, 16, 12), 0.1)
    ground = np.asarray(shapes.ground(jnp.asarray(_centres(g)), 0.52))
    slab = meshes.marching_cubes(ground, g)
    assert slab.is_watertight and slab.is_winding_consistent
    # the slab under y = 0.52, less the chamfers marching cubes cuts along its 15 units of edges
    # (about h^2 / 8 of area each)
    np.testing.assert_allclose(slab.volume, 2.0 * 0.52 * 1.2, rtol=0.025)
    np.testing.assert_allclose(slab.bounds, [[0.0, 0.0, 0.0], [2.0, 0.52, 1.2]], atol=1e-5)
    empty = meshes.marching_cubes(np.ones(g.shape), g)
    assert len(empty.faces) == 0
    # a solid filling the grid is the grid's box, its 19.2 units of edges chamfered by marching cubes
    # across the corner quarter-cells (h^2 / 8 of area each) and its 8 corners, where the chamfers
    # meet, giving back h^3 / 12 each
    full = meshes.marching_cubes(-np.ones(g.shape), g)
    np.testing.assert_allclose(full.bounds, [[0.0, 0.0, 0.0], [2.0, 1.6, 1.2]], atol=1e-6)
    np.testing.assert_allclose(full.volume, 2.0 * 1.6 * 1.2 - 19.2 * 0.1**2 / 8 + 8 * 0.1**3 / 12, rtol=1e-9)
    with pytest.raises(ValueError, match=r"phi has shape \(20, 16\)"):
        meshes.marching_cubes(np.ones((20, 16)), g)
    holed = ground.copy()
    holed[3, 4, 5] = np.nan
    with pytest.raises(ValueError, match="phi holds 1 NaN or infinite values"):
        meshes.marching_cubes(holed, g)


def test_marching_cubes_matches_the_uncropped_scikit_image_surface():
    """Cropping and masking are only a speed-up: the triangles are those of a plain run."""
    import skimage.measure

    g = Grid((48, 40, 44), 0.05, origin=(-1.2, -1.0, -1.1))
    x = _centres(g)
    phi = np.asarray(
        shapes.smooth_union(
            shapes.sphere(jnp.asarray(x), (-0.3, 0.0, 0.0), 0.45),
            shapes.torus(jnp.asarray(x), (0.3, 0.1, 0.0), 0.4, 0.15),
            0.1,
        )
    )
    mesh = meshes.marching_cubes(phi, g)
    v, f, _, _ = skimage.measure.marching_cubes(phi.astype(np.float32), 0.0, allow_degenerate=False)
    plain = trimesh.Trimesh(np.asarray(g.origin) + (v + 0.5) * 0.05, f)
    assert len(mesh.faces) == len(plain.faces)
    np.testing.assert_allclose(mesh.volume, plain.volume, rtol=1e-6)
    np.testing.assert_allclose(np.sort(mesh.vertices, axis=0), np.sort(plain.vertices, axis=0), atol=1e-6)


# ---------------------------------------------------------------------------------------------
# 2D.


def _disc_field(g, centre, r):
    return np.linalg.norm(_centres(g) - np.asarray(centre), axis=-1) - r


def _length(c):
    return np.linalg.norm(np.diff(c, axis=0), axis=1).sum()


def _area(c):
    return 0.5 * np.sum(c[:-1, 0] * c[1:, 1] - c[1:, 0] * c[:-1, 1])


def test_contours_of_a_disc():
    g = Grid((80, 60), 1 / 40, origin=(-1.0, -0.5))
    r = 0.4
    (c,) = meshes.contours(_disc_field(g, (0.1, 0.2), r), g)
    assert np.array_equal(c[0], c[-1])
    np.testing.assert_allclose(_length(c), 2 * np.pi * r, rtol=0.01)
    np.testing.assert_allclose(np.linalg.norm(c - [0.1, 0.2], axis=1), r, atol=0.005)
    assert _area(c) > 0  # counter-clockwise around the solid
    fr = Frame.make(2, translation=[3.0, 1.0], rotation=0.7, scale=2.5)
    (w,) = meshes.contours(_disc_field(g, (0.1, 0.2), r), g, fr)
    np.testing.assert_allclose(_length(w), 2.5 * _length(c), rtol=1e-12)
    np.testing.assert_allclose(w, np.asarray(fr.to_world(jnp.asarray(c))), atol=1e-12)
    # a disc with a hole: the hole runs clockwise
    ring = np.maximum(_disc_field(g, (0.1, 0.2), r), -_disc_field(g, (0.1, 0.2), 0.2))
    areas = sorted(_area(c) for c in meshes.contours(ring, g))
    assert areas[0] < 0 < areas[1]
    # a solid on the grid's edge is closed along it
    (floor,) = meshes.contours(np.asarray(shapes.ground(jnp.asarray(_centres(g)), -0.1)), g)
    np.testing.assert_allclose(_area(floor), 2.0 * 0.4, rtol=1e-3)
    assert meshes.contours(np.ones(g.shape), g) == []


def test_write_svg_is_parseable_and_flips_y(tmp_path):
    g = Grid((80, 60), 1 / 40, origin=(-1.0, -0.5))
    curves = meshes.contours(_disc_field(g, (0.1, 0.2), 0.4), g)
    curves.append(np.array([[-0.9, -0.4], [0.9, -0.4]]))  # an open polyline
    path = tmp_path / "body.svg"
    bounds = ((-1.0, -0.5), (1.0, 1.0))
    meshes.write_svg(curves, path, bounds)
    assert sorted(os.listdir(tmp_path)) == ["body.svg"]
    root = ET.parse(path).getroot()
    assert root.tag.endswith("svg") and root.get("viewBox") == "0 0 2 1.5"
    (p,) = [e for e in root.iter() if e.tag.endswith("path")]
    subpaths = p.get("d").split("M")[1:]
    assert len(subpaths) == 2 and subpaths[0].strip().endswith("Z") and not subpaths[1].strip().endswith("Z")
    pts = np.array(
        [[float(v) for v in s.split(",")] for s in subpaths[0].replace("Z", "").replace("L", "").split()]
    )
    # back to the world: x = X + xmin, y = ymax - Y
    world = np.stack([pts[:, 0] - 1.0, 1.0 - pts[:, 1]], -1)
    np.testing.assert_allclose(world, curves[0][:-1], atol=1e-6)
    with pytest.raises(ValueError, match="bounds"):
        meshes.write_svg(curves, path, ((0, 0), (0, 1)))


def test_draw_contours_marks_the_circle_and_nothing_else():
    g = Grid((80, 60), 1 / 40, origin=(-1.0, -0.5))
    centre, r = np.array([0.1, 0.2]), 0.4
    curves = meshes.contours(_disc_field(g, centre, r), g)
    bounds = ((-1.0, -0.5), (1.0, 1.0))
    img = np.zeros((120, 160, 3), np.uint8)  # 2 pixels per cell, as preview_scale = 2 would give
    img[..., 2] = 40
    out = meshes.draw_contours(img, curves, bounds, color=(255, 0, 0))
    assert out is not img and np.all(img[..., 0] == 0)
    changed = np.any(out != img, axis=-1)
    rows, cols = np.nonzero(changed)
    pix = 2.0 / 160  # world size of a pixel
    # pixel centres, with row 0 at the top (y = 1.0) as in outputs.preview_image
    xy = np.stack([-1.0 + (cols + 0.5) * pix, 1.0 - (rows + 0.5) * pix], -1)
    assert np.all(np.abs(np.linalg.norm(xy - centre, axis=1) - r) < 0.75 * pix * np.sqrt(2))
    assert changed.sum() > 0.9 * 2 * np.pi * r / pix  # the whole circle, without gaps
    np.testing.assert_array_equal(out[changed], np.broadcast_to([255, 0, 0], (changed.sum(), 3)))
    # y up: the top of the circle, (0.1, 0.6), is in row (1.0 - 0.6) / pix = 32, the bottom in row 96
    col = int((0.1 + 1.0) / pix)
    assert changed[31:34, col].any() and changed[95:98, col].any()
    assert not changed[:30].any() and not changed[99:].any()
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        meshes.draw_contours(np.zeros((4, 4)), curves, bounds)


def test_public_functions_have_docstrings():
    missing = [
        name
        for name, obj in vars(jaxerode.meshes).items()
        if not name.startswith("_")
        and inspect.isfunction(obj)
        and obj.__module__ == "jaxerode.meshes"
        and not (obj.__doc__ or "").strip()
    ]
    assert not missing, missing
