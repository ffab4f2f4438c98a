"""Fused points a user can mesh (issue 16, point 5): normals from the depth maps, repeats merged per cell, no
background-coloured rim along the outlines, downscaled views; each checked against the analytic truth or a run
without the change computed here."""

from __future__ import annotations

import numpy as np
import pytest

import ibmgpu
from ibmgpu.errors import InputError
from ibmgpu.mesh import save_points
from ibmgpu.stereo import fuse_depth_maps, grouped_median, merge_points, plane_sweep, sweep_masks


def test_merge_points_averages_each_cell():
    """Two cells of three and one points: their means, rounded mean colours and normalised mean normals (NaN normals
    left out; a cell with none gets NaN); cells in the order of their first point."""
    points = np.array([[0.9, 0.1, 0.1], [0.2, 0.2, 0.2], [0.3, 0.1, 0.4], [0.8, 0.2, 0.3], [1.5, 0.5, 0.5]])
    colours = np.array([[10, 20, 30], [200, 0, 0], [0, 0, 0], [11, 21, 31], [5, 5, 5]], np.uint8)
    normals = np.array([[0, 0, 1.0], [1.0, 0, 0], [np.nan] * 3, [0, 0, 1.0], [np.nan] * 3])
    merged, colour, normal = merge_points(points, colours, normals, 0.5)  # cells from the lowest corner (0.2, ...)
    np.testing.assert_allclose(merged[0], points[[0, 3]].mean(axis=0))
    np.testing.assert_allclose(merged[1], points[[1, 2]].mean(axis=0))
    np.testing.assert_allclose(merged[2], points[4])
    assert colour.tolist() == [[10, 20, 30], [100, 0, 0], [5, 5, 5]]
    np.testing.assert_allclose(normal[0], [0, 0, 1])
    np.testing.assert_allclose(normal[1], [1, 0, 0])
    assert np.isnan(normal[2]).all()


def test_grouped_median_is_numpys_median_per_group(rng):
    """The fused colours' median of each point's own and agreeing views (rows in any order, groups of 1 to ~25
    rows, even and odd counts) equals NumPy's median of each group, rounded."""
    group = np.concatenate([np.arange(40), rng.integers(0, 40, 500)])
    values = rng.integers(0, 256, (len(group), 3)).astype(np.uint8)
    order = rng.permutation(len(group))
    medians = grouped_median(group[order], values[order], 40)
    truth = np.array([np.rint(np.median(values[group == k].astype(np.float64), axis=0)) for k in range(40)])
    assert medians.dtype == np.uint8 and np.array_equal(medians, truth)


def test_fused_normals_are_the_surface_normals_and_repeats_merge(torus_maps):
    """Exact depth maps of a torus (24 views): the fused points carry their maps' normals (median angle to the
    analytic normal under 2 degrees, all outward), and the default merge keeps one point per pixel's footprint of
    surface: fewer points than the unmerged fusion, each cell nearer the surface than half a footprint."""
    torus, maps, images = torus_maps
    raw = fuse_depth_maps(maps, images, tolerance=0.01, min_confidence=0, merge_spacing=0)
    fused = fuse_depth_maps(maps, images, tolerance=0.01, min_confidence=0)
    points, normals, spacing = fused[0], fused.normals, fused.choices["merge_spacing"]
    has = np.isfinite(normals).all(axis=1)
    cosine = np.sum(normals[has] * torus.normal(points[has]), axis=1)
    angle = np.degrees(np.arccos(np.clip(cosine, -1, 1)))
    distance = np.abs(torus.sdf(points))
    print(fused.notes[-1], f"normals: {has.mean():.3f} found, median angle {np.median(angle):.2f} deg; |sdf| p90 "
          f"{np.quantile(distance, 0.9) / spacing:.3f} cells")  # fmt: skip
    assert "merge_spacing" in fused.choices["chosen"] and fused.notes[-1].startswith("fusion merged")
    assert len(points) < 0.6 * len(raw[0]) and has.mean() > 0.95
    assert np.median(angle) < 2.0 and np.all(cosine > 0)
    assert np.quantile(distance, 0.9) < 0.5 * spacing


def test_the_outline_rim_is_gone(tmp_path):
    """A textured sphere on a black backdrop, silhouettes by threshold (which reach 3 px past the outline): the
    sweep's reference masks eroded by that padding leave far fewer dark (backdrop-coloured) fused points than
    sweeping with the silhouettes as they are, computed here, and fewer points off the surface; the choice is
    logged."""
    from ibmgpu.pipelines import Execution, scene_silhouettes, scene_stereo
    from ibmgpu.silhouettes import SilhouetteOptions
    from ibmgpu.synthetic import make_scene

    synthetic = make_scene("sphere", 12, width=120, height=90, texture_frequency=20.0)
    scene = ibmgpu.load_scene(synthetic.write(tmp_path / "scene", masks=False))
    options = SilhouetteOptions(method="threshold", level=0.05)
    lines = []
    run = scene_stereo(scene, silhouettes=options, fuse={}, execution=Execution(log=lines.append), n_planes=48)
    masks, _ = scene_silhouettes(scene, options)
    images = list(run.images)
    before = [
        plane_sweep(scene.cameras, images, ref=m.ref, sources=ibmgpu.pipelines.nearest_views(scene.cameras, m.ref, 2),
                    depth_range=(float(m.depths.min()), float(m.depths.max())), masks=masks, n_planes=48)
        for m in run.maps
    ]  # fmt: skip
    old = fuse_depth_maps(before, images)
    voxel = synthetic.grid(48).voxel_size

    def dark_and_off(fused):
        points, colours, _ = fused
        return np.mean(colours.max(axis=1) < 40), np.mean(np.abs(synthetic.solid.sdf(points)) > 2 * voxel)

    (dark, off), (old_dark, old_off) = dark_and_off(run.fused), dark_and_off(old)
    print(f"dark {old_dark:.4f} -> {dark:.4f}, off the surface {old_off:.4f} -> {off:.4f}")
    assert any("reference masks eroded by 3 px" in line for line in lines)  # the threshold's dilation 10 - erosion 7
    assert dark < 0.5 * old_dark and off <= old_off


def test_sweep_masks_erode_and_keep_what_would_vanish():
    """A 20 x 20 square eroded by a padding of 3 px on every side; a 3 x 3 mask it would empty is kept whole, and
    the line names its view; no padding: the masks as they are."""
    square = np.zeros((40, 40), bool)
    square[10:30, 10:30] = True
    tiny = np.zeros((40, 40), bool)
    tiny[5:8, 5:8] = True
    (eroded, kept), line = sweep_masks([square, tiny], padding=3)
    rows, cols = np.nonzero(eroded)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (13, 26, 13, 26)
    assert np.array_equal(kept, tiny) and "views [1] kept whole" in line and "eroded by 3 px" in line
    (same, _), line = sweep_masks([square, tiny], padding=0)
    assert np.array_equal(same, square) and "follow the outline" in line


def test_downscaled_scene_projects_like_its_images(shared_data):
    """--max-image-size's scene: views larger than the bound resized to it, each camera scaled with its image so a
    world point lands where the resized image shows it (u' = s (u + 0.5) - 0.5); a bound above every view changes
    nothing; a bound below 16 px is refused."""
    scene = ibmgpu.load_scene(shared_data / "dinoSparseRing")
    small, line = scene.downscaled(320)
    assert small.images[3].shape == (240, 320, 3) and small.cameras[3].image_size == (320, 240)
    assert "16 of 16 views downscaled to a longer side of 320 px" in line
    X = np.array([[-0.02, 0.02, -0.02], [0.0, 0.05, -0.03]])
    full, _ = scene.cameras[3].project(X)
    half, _ = small.cameras[3].project(X)
    np.testing.assert_allclose(half, 0.5 * (full + 0.5) - 0.5, atol=1e-9)
    assert scene.downscaled(640) == (scene, None)
    with pytest.raises(InputError, match="max_image_size"):
        scene.downscaled(8)


def test_points_file_keeps_the_normals(tmp_path):
    """save_points with normals: a binary PLY whose vertices read back with their colours (trimesh) and whose nx ny
    nz are the normals (NaN as 0 0 0)."""
    import trimesh

    rng = np.random.default_rng(4)
    points = rng.random((30, 3))
    normals = rng.normal(size=(30, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals[7] = np.nan
    colours = rng.integers(0, 256, (30, 3)).astype(np.uint8)
    save_points(points, tmp_path / "p.ply", colours, normals=normals)
    cloud = trimesh.load(tmp_path / "p.ply")
    np.testing.assert_allclose(cloud.vertices, points)
    assert np.array_equal(np.asarray(cloud.colors)[:, :3], colours)
    data = (tmp_path / "p.ply").read_bytes()
    body = data[data.index(b"end_header\n") + len(b"end_header\n") :]
    rows = np.frombuffer(body, dtype=[("p", "<f8", 3), ("n", "<f4", 3), ("c", "u1", 4)])
    np.testing.assert_allclose(rows["n"], np.nan_to_num(normals), atol=1e-6)


# ---- the verbs' meshes of volumes: one surface, smoothed, no specks (issue 16, point 5) ---------------------------


def test_a_colouring_is_written_as_one_surface_not_a_shell(tmp_path):
    """Voxel colouring keeps a shell of coloured voxels; its mesh is the surface of the shell with the inside no view
    sees behind it: one watertight piece enclosing that inside (its volume the enclosed voxels'), where the shell's own
    marching-cubes mesh (computed here) encloses only the shell between its two walls."""
    import trimesh

    from ibmgpu.photo import voxel_coloring
    from ibmgpu.pipelines import write_volume
    from ibmgpu.synthetic import make_scene

    scene = make_scene("dented_box", 8, width=128, height=96, elevation_deg=40, shading=False)
    grid = scene.grid(32)
    coloured = voxel_coloring(scene.cameras, list(scene.views.images), grid, masks=list(scene.views.masks))
    summary = write_volume(coloured, tmp_path / "c.ply")
    mesh = trimesh.load(tmp_path / "c.ply")
    shell = coloured.to_mesh()
    voxel = grid.voxel_size
    enclosed = coloured.enclosed().sum() * voxel**3
    print(
        summary, f"mesh volume {mesh.volume:.4f} (enclosed voxels {enclosed:.4f}; the shell's mesh {shell.volume:.4f})"
    )
    assert coloured.enclosed().sum() > 2 * coloured.n_occupied  # the inside behind the shell
    assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1
    assert abs(mesh.volume - enclosed) < 0.15 * enclosed and mesh.volume > 2 * abs(shell.volume)


def test_volume_meshes_lose_their_specks_and_their_staircase(tmp_path):
    """A sphere's hull plus a 2-voxel speck beside it: the written mesh is one piece (the speck dropped and said),
    smoothed by the default Taubin steps, nearer the true sphere than unsmoothed (computed here)."""
    from ibmgpu.grid import Volume
    from ibmgpu.mesh import volume_surface
    from ibmgpu.pipelines import write_volume
    from ibmgpu.synthetic import make_scene
    from ibmgpu.visual_hull import visual_hull

    scene = make_scene("sphere", 24, width=160, height=120)
    grid = scene.grid(48)
    hull = visual_hull(scene.cameras, list(scene.views.masks), grid)
    occupancy = hull.occupancy.copy()
    occupancy[1:3, 1, 1] = True  # in a corner of the grid, away from the sphere
    summary = write_volume(Volume(grid, occupancy), tmp_path / "h.ply")
    smooth, raw = volume_surface(hull), volume_surface(hull, 0)
    error = {name: np.median(np.abs(scene.solid.sdf(np.asarray(m.vertices)))) / grid.voxel_size
             for name, m in (("smoothed", smooth), ("raw", raw))}  # fmt: skip
    print(summary, error)
    assert "1 specks dropped" in summary and "10 Taubin steps" in summary
    assert error["smoothed"] < error["raw"]
