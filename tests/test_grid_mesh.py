"""Voxel grids, the .npz file, automatic boxes, marching cubes and mesh / point files."""

import re

import numpy as np
import pytest
import trimesh

import ibmgpu
from ibmgpu import Volume, VoxelGrid
from ibmgpu.mesh import scalar_to_mesh
from ibmgpu.synthetic import Box, Sphere, make_scene, ring_cameras


def test_voxel_centres_follow_the_convention():
    grid = VoxelGrid((1.0, 2.0, 3.0), 0.5, (2, 3, 4))
    centres = grid.centers()
    assert centres.shape == (2, 3, 4, 3)
    np.testing.assert_allclose(centres[1, 2, 3], [1.0 + 1.5 * 0.5, 2.0 + 2.5 * 0.5, 3.0 + 3.5 * 0.5])
    np.testing.assert_array_equal(grid.world_to_index(centres[1, 2, 3]), [1, 2, 3])


def test_from_bbox_resolution_is_along_the_longest_side():
    grid = VoxelGrid.from_bbox((0, 0, 0), (2.0, 1.0, 0.55), 20)
    assert grid.shape == (20, 10, 6) and grid.voxel_size == pytest.approx(0.1)
    lo, hi = grid.bbox
    assert np.all(hi >= np.array([2.0, 1.0, 0.55]) - 1e-12)
    assert VoxelGrid.from_bbox((0, 0, 0), (1, 1, 1), np.int32(4)) == VoxelGrid.from_bbox((0, 0, 0), (1, 1, 1), 4.0)


@pytest.mark.parametrize("resolution", [np.nan, np.inf, True, 0, -3, 2.5, "8", None, [8]])
def test_from_bbox_refuses_a_bad_resolution(resolution):
    with pytest.raises(ibmgpu.InputError, match=r"resolution must be a positive integer \(voxels along"):
        VoxelGrid.from_bbox((0, 0, 0), (1, 1, 1), resolution)


@pytest.mark.parametrize(
    ("lo", "hi", "message"),
    [
        ((0, 0, np.nan), (1, 1, 1), "the bbox corner lo must be 3 finite numbers"),
        ((0, 0, 0), (1, np.inf, 1), "the bbox corner hi must be 3 finite numbers"),
        ((0, 0, 0), (1, 1), "the bbox corner hi must be 3 finite numbers"),
        ("abc", (1, 1, 1), "the bbox corner lo must be 3 finite numbers"),
        ((1, 1, 1), (0, 0, 0), r"hi > lo on every axis \(corners swapped\?\)"),
        ((0, 0, 0), (1, 1, 0), "hi > lo on every axis"),
        ((-1e308, 0, 0), (1e308, 1, 1), "too large for float64"),
    ],
)
def test_from_bbox_refuses_bad_corners(lo, hi, message):
    with pytest.raises(ibmgpu.InputError, match=message):
        VoxelGrid.from_bbox(lo, hi, 8)


@pytest.mark.parametrize(
    ("origin", "voxel_size", "shape", "message"),
    [
        ((np.nan, 0, 0), 1.0, (2, 2, 2), "origin must be 3 finite numbers"),
        ((0, np.inf, 0), 1.0, (2, 2, 2), "origin must be 3 finite numbers"),
        (None, 1.0, (2, 2, 2), "origin must be 3 finite numbers"),
        ((0, 0, 0), np.nan, (2, 2, 2), "voxel_size must be a positive finite number"),
        ((0, 0, 0), np.inf, (2, 2, 2), "voxel_size must be a positive finite number"),
        ((0, 0, 0), -0.1, (2, 2, 2), "voxel_size must be a positive finite number"),
        ((0, 0, 0), "0.1", (2, 2, 2), "voxel_size must be a positive finite number"),
        ((0, 0, 0), True, (2, 2, 2), "voxel_size must be a positive finite number"),
        ((0, 0, 0), 1.0, (2, np.nan, 2), "shape must be 3 positive integers"),
        ((0, 0, 0), 1.0, (2, True, 2), "shape must be 3 positive integers"),
        ((0, 0, 0), 1.0, (2, 2.5, 2), "shape must be 3 positive integers"),
        ((0, 0, 0), 1.0, 8, "shape must be 3 positive integers"),
        ((0, 0, 0), 1.0, (2, 2), "shape must be 3 positive integers"),
    ],
)
def test_voxel_grid_refuses_bad_fields(origin, voxel_size, shape, message):
    with pytest.raises(ibmgpu.InputError, match=message):
        VoxelGrid(origin, voxel_size, shape)


def test_index_space_and_padding_follow_the_convention(rng):
    grid = VoxelGrid((1.0, -2.0, 0.5), 0.25, (4, 5, 6))
    ijk = rng.integers(0, grid.shape, size=(20, 3))
    np.testing.assert_allclose(grid.index_to_world(ijk), grid.origin + (ijk + 0.5) * grid.voxel_size)
    np.testing.assert_allclose(grid.to_index_space(grid.from_index_space(ijk + 0.25)), ijk + 0.25)
    np.testing.assert_array_equal(grid.world_to_index(grid.index_to_world(ijk)), ijk)
    np.testing.assert_allclose(grid.bbox[1], grid.from_index_space(grid.shape))
    padded = grid.padded(2)
    assert padded.shape == (8, 9, 10) and padded.voxel_size == grid.voxel_size
    np.testing.assert_allclose(padded.index_to_world(ijk + 2), grid.index_to_world(ijk))


def test_occupied_bbox_bounds_the_occupied_voxels(rng):
    grid = VoxelGrid(np.array([1.0, -2.0, 0.5]), 0.25, (9, 7, 5))
    assert Volume(grid, np.zeros(grid.shape, bool)).occupied_bbox() is None
    occupancy = np.zeros(grid.shape, bool)
    occupancy[tuple(rng.integers(0, grid.shape, size=(6, 3)).T)] = True
    indices = np.argwhere(occupancy)
    lo, hi = Volume(grid, occupancy).occupied_bbox()
    np.testing.assert_allclose(lo, grid.origin + indices.min(axis=0) * grid.voxel_size)
    np.testing.assert_allclose(hi, grid.origin + (indices.max(axis=0) + 1) * grid.voxel_size)


def test_npz_round_trip_and_keys(tmp_path, rng):
    grid = VoxelGrid((-1.0, 0.5, 2.0), 0.25, (4, 5, 6))
    volume = Volume(
        grid,
        rng.random(grid.shape) > 0.5,
        rng.integers(0, 256, (*grid.shape, 3), dtype=np.uint8),
        rng.random(grid.shape).astype(np.float32),
    )
    volume.save(tmp_path / "v.npz")
    with np.load(tmp_path / "v.npz") as data:
        assert set(data.files) == {"occupancy", "origin", "voxel_size", "colors", "score"}
        assert data["occupancy"].dtype == bool and data["origin"].dtype == np.float64
        assert data["voxel_size"].dtype == np.float64 and data["voxel_size"].shape == ()
    loaded = Volume.load(tmp_path / "v.npz")
    assert loaded.grid == grid
    for name in ("occupancy", "colors", "score"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(volume, name))
    assert [p.name for p in tmp_path.iterdir()] == ["v.npz"]  # no temporary left behind
    np.savez(tmp_path / "bad.npz", occupancy=np.zeros((2, 2, 2), bool))
    with pytest.raises(ValueError, match=r"bad\.npz.*missing keys"):
        Volume.load(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="occupancy must be bool"):
        Volume(grid, np.zeros(grid.shape, np.uint8))


def test_common_view_box_contains_what_all_cameras_see():
    cameras = ring_cameras(8, radius=3.0, width=64, height=48)
    lo, hi = ibmgpu.common_view_box(cameras)
    # the origin (the ring's target) is seen by all; the box's corners bound the frusta's intersection
    assert np.all(lo < 0) and np.all(hi > 0)
    samples = np.random.default_rng(0).uniform(lo - 0.5, hi + 0.5, (20000, 3))
    seen_by_all = np.ones(len(samples), bool)
    for camera in cameras:
        planes = camera.frustum_planes()
        seen_by_all &= np.all(samples @ planes[:, :3].T + planes[:, 3] >= 0, axis=1)
    assert seen_by_all.any()
    inside = np.all((samples >= lo - 1e-9) & (samples <= hi + 1e-9), axis=1)
    assert np.all(inside[seen_by_all])


def test_silhouette_box_contains_the_solid_and_is_tight():
    solid = Box(center=(0.1, -0.2, 0.05), half_size=(0.5, 0.3, 0.4))
    scene = make_scene(solid, 8)
    lo, hi = ibmgpu.silhouette_box(scene.cameras, list(scene.masks))
    true_lo, true_hi = solid.bbox()
    assert np.all(lo <= true_lo + 1e-9) and np.all(hi >= true_hi - 1e-9)
    assert np.all(hi - lo < 2.0 * (true_hi - true_lo))
    empty = [np.zeros_like(m) for m in scene.masks]
    with pytest.raises(ValueError, match="mask 0 is empty"):
        ibmgpu.silhouette_box(scene.cameras, empty)


def test_sphere_mesh_is_closed_outward_and_has_the_right_volume():
    grid = VoxelGrid.from_bbox((-1.2, -1.2, -1.2), (1.2, 1.2, 1.2), 48)
    sphere = Sphere(radius=1.0)
    mesh = scalar_to_mesh(sphere.sdf(grid.centers()), grid, 0.0, inside="below")
    assert mesh.is_watertight and mesh.is_winding_consistent
    true_volume = 4 / 3 * np.pi
    assert 0.98 * true_volume < mesh.volume < 1.02 * true_volume  # positive volume = outward normals
    np.testing.assert_allclose(np.linalg.norm(mesh.vertices, axis=1), 1.0, atol=0.01)
    occupancy_mesh = Volume(grid, sphere.occupancy(grid)).to_mesh(smooth_iterations=10)
    assert occupancy_mesh.is_watertight and 0.9 * true_volume < occupancy_mesh.volume < 1.1 * true_volume


def test_mesh_touching_the_grid_border_still_closes():
    grid = VoxelGrid((0.0, 0.0, 0.0), 1.0, (3, 3, 3))
    mesh = Volume(grid, np.ones(grid.shape, bool)).to_mesh()
    assert mesh.is_watertight and mesh.volume > 0
    assert len(Volume(grid, np.zeros(grid.shape, bool)).to_mesh().faces) == 0


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_mesh_files_round_trip(tmp_path, suffix):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    ibmgpu.save_mesh(mesh, tmp_path / f"m{suffix}")
    loaded = trimesh.load(tmp_path / f"m{suffix}", force="mesh")
    assert len(loaded.faces) == len(mesh.faces)
    assert loaded.volume == pytest.approx(mesh.volume, rel=1e-5)
    with pytest.raises(ValueError, match="unknown format"):
        ibmgpu.save_mesh(mesh, tmp_path / "m.stl")


def test_coloured_points_ply(tmp_path, rng):
    points = rng.normal(size=(50, 3))
    colors = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    ibmgpu.save_points(points, tmp_path / "p.ply", colors)
    cloud = trimesh.load(tmp_path / "p.ply")
    np.testing.assert_allclose(cloud.vertices, points, rtol=1e-6)
    np.testing.assert_array_equal(cloud.colors[:, :3], colors)


def test_occupancy_meshes_are_manifold_even_with_diagonal_voxels(rng):
    grid = VoxelGrid((0.0, 0.0, 0.0), 1.0, (12, 12, 12))
    occupancy = rng.random(grid.shape) > 0.6  # many voxels touching only along edges or corners
    mesh = Volume(grid, occupancy).to_mesh()
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def test_vertex_colours_come_from_the_views():
    from ibmgpu.mesh import vertex_colors_from_views
    from ibmgpu.synthetic import texture

    scene = make_scene("sphere", 10, width=96, height=72, shading=False)
    grid = scene.grid(40)
    volume = ibmgpu.visual_hull(scene.cameras, scene.masks, grid)
    mesh = volume.to_mesh(smooth_iterations=10)
    colors = vertex_colors_from_views(mesh, volume, scene.cameras, scene.images)
    # compare with the texture at the nearest point of the true sphere
    truth = texture(mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True) * 0.5) * 255
    error = np.abs(colors.astype(float) - truth).mean(axis=1)
    assert np.median(error) < 25


def test_from_bbox_refuses_a_box_too_small_for_float64():
    with pytest.raises(ibmgpu.InputError, match=r"the bbox .* is too small for float64 at resolution 16"):
        VoxelGrid.from_bbox([0] * 3, [1e-320] * 3, 16)  # subnormal extent: its voxels came out NaN / wrong
    with pytest.raises(ibmgpu.InputError, match="below float64's resolution at the box's coordinates"):
        VoxelGrid.from_bbox([1e6] * 3, [1e6 + 1e-7] * 3, 16)
    assert VoxelGrid.from_bbox([0] * 3, [1e-300] * 3, 16).shape == (16, 16, 16)  # tiny but normal is fine


@pytest.mark.parametrize(
    ("origin", "voxel_size", "message"),
    [
        ((0, 0, 0), 1e-320, "voxel_size 1e-320 is below float64's normal range"),
        ((1e308, 0, 0), 1.0, r"below float64's resolution at the box's coordinates \(up to 1e\+308\)"),
        ((1.75e308, 0, 0), 1e306, r"the grid's box from .* overflows float64"),
        ((0, 0, 0), 1e307, r"the grid's box from .* overflows float64"),
    ],
)
def test_voxel_grid_refuses_a_box_float64_cannot_hold(origin, voxel_size, message):
    with pytest.raises(ibmgpu.InputError, match=message):
        VoxelGrid(origin, voxel_size, (20, 2, 2))


def _grid_arrays(**changes):
    arrays = {"occupancy": np.ones((2, 3, 4), bool), "origin": np.zeros(3), "voxel_size": np.float64(0.5)}
    arrays.update(changes)
    return {key: value for key, value in arrays.items() if value is not None}


@pytest.mark.parametrize(
    ("write", "message"),
    [
        (lambda p: p.write_bytes(_npz_bytes()[:-40]), r"not a readable grid file: truncated or corrupt"),
        (lambda p: p.write_bytes(_npz_bytes()[:100]), r"not a readable grid file: truncated or corrupt"),
        (lambda p: p.write_text("hello"), r"not a grid file \(\.npz, as Volume\.save writes"),
        (lambda p: p.write_bytes(b""), r"not a grid file \(\.npz"),
        (lambda p: np.save(open(p, "wb"), np.zeros(3)), r"a single-array \.npy file, not a grid file"),
        (lambda p: np.savez(p, **_grid_arrays(voxel_size=np.ones(2))), r"voxel_size must be one number, got shape"),
        (lambda p: np.savez(p, **_grid_arrays(voxel_size=np.array("0.5"))), r"voxel_size must be one number, got an"),
        (lambda p: np.savez(p, **_grid_arrays(voxel_size=np.float64(1e-320))), r"voxel_size 1e-320 is below float64"),
        (lambda p: np.savez(p, **_grid_arrays(origin=np.full(3, 1e308))), r"below float64's resolution"),
        (lambda p: np.savez(p, **_grid_arrays(origin=np.array(["0", "0", "0"]))), r"origin must be 3 numbers, got an"),
        (lambda p: np.savez(p, **_grid_arrays(occupancy=np.full((2, 3, 4), 0.5))), r"occupancy must be bool \(or"),
        (lambda p: np.savez(p, **_grid_arrays(occupancy=np.full((2, 3, 4), "a"))), r"occupancy must be bool .* <U1"),
        (lambda p: np.savez(p, **_grid_arrays(occupancy=np.full((2, 3, 4), 2))), r"int64 with other values"),
        (lambda p: np.savez(p, **_grid_arrays(occupancy=np.zeros((2, 3, 4), object))), r"array of Python objects"),
        (lambda p: np.savez(p, **_grid_arrays(colors=np.zeros((2, 3, 4, 3), object))), r"colors is an array of Pyth"),
        (lambda p: np.savez(p, **_grid_arrays(score=np.zeros((2, 3)))), r"score must have shape \(2, 3, 4\)"),
        (lambda p: np.savez(p, **_grid_arrays(origin=None)), r"missing keys \['origin'\]"),
        (lambda p: p.mkdir(), r"is a folder, not a grid file"),
        (lambda p: None, r"grid file not found"),
    ],
    ids=["truncated-end", "truncated", "text", "empty", "npy", "voxel-size-shape", "voxel-size-text", "subnormal",
         "huge-origin", "origin-text", "float-occupancy", "text-occupancy", "int-occupancy", "object-occupancy",
         "object-colors", "score-shape", "missing", "folder", "not-found"],
)  # fmt: skip
def test_bad_grid_files_are_format_errors_naming_the_file(tmp_path, write, message):
    path = tmp_path / "v.npz"
    write(path)
    with pytest.raises(ibmgpu.SceneFormatError, match=rf"^{re.escape(str(path))}: .*{message}"):
        Volume.load(path)


def _npz_bytes() -> bytes:
    import io

    buffer = io.BytesIO()
    np.savez_compressed(buffer, **_grid_arrays(occupancy=np.random.default_rng(1).random((8, 8, 8)) > 0.5))
    return buffer.getvalue()


def test_grid_files_take_0_1_integer_occupancy(tmp_path):
    occupancy = np.random.default_rng(2).integers(0, 2, (2, 3, 4)).astype(np.uint8)
    np.savez(tmp_path / "v.npz", **_grid_arrays(occupancy=occupancy, voxel_size=np.array([0.5])))
    loaded = Volume.load(tmp_path / "v.npz")
    assert loaded.occupancy.dtype == bool and np.array_equal(loaded.occupancy, occupancy == 1)
    assert loaded.grid.voxel_size == 0.5


def test_volume_save_to_a_folder_is_an_input_error(tmp_path):
    volume = Volume(VoxelGrid((0, 0, 0), 1.0, (2, 2, 2)), np.zeros((2, 2, 2), bool))
    with pytest.raises(ibmgpu.InputError, match=rf"^{re.escape(str(tmp_path))}: is a folder; give the grid a file"):
        volume.save(tmp_path)


@pytest.mark.parametrize("margin", [float("nan"), -1.0, float("inf"), True, "0.1"])
def test_box_margins_must_be_fractions(margin):
    from ibmgpu.grid import grown_box

    with pytest.raises(ibmgpu.InputError, match="margin must be a fraction"):
        grown_box(np.zeros(3), np.ones(3), margin)


def test_volume_save_needs_npz_and_lets_write_errors_through(tmp_path):
    from ibmgpu.outputs import WriteError

    volume = Volume(VoxelGrid((0, 0, 0), 1.0, (2, 2, 2)), np.zeros((2, 2, 2), bool))
    with pytest.raises(ibmgpu.InputError, match=r"v\.txt: a grid file is an \.npz .*name it v\.npz"):
        volume.save(tmp_path / "v.txt")
    assert not (tmp_path / "v.txt").exists()
    (tmp_path / "file").write_text("")
    with pytest.raises(WriteError) as error:
        volume.save(tmp_path / "file" / "v.npz")  # its folder is a file: an OSError naming the path, not bad input
    assert not isinstance(error.value, ValueError) and "file/v.npz" in str(error.value)


def test_silhouette_box_names_masks_touching_the_border():
    from ibmgpu.grid import silhouette_box
    from ibmgpu.synthetic import make_scene

    scene = make_scene("sphere", 6, width=48, height=36)
    masks = [np.array(mask, bool) for mask in scene.masks]
    lo, hi = silhouette_box(scene.cameras, masks)  # clean masks close the cones
    assert np.all(hi > lo)
    for mask in masks:  # speckle in opposite corners of every view
        mask[0, 0] = mask[-1, -1] = True
    with pytest.raises(
        ibmgpu.InputError,
        match=r"unbounded along axis .: the silhouettes touch the image border in 6 of 6 views \(0, 1, 2, 3, 4, 5\)"
        r".*clean the masks or give the box \(--bbox\)",
    ):
        silhouette_box(scene.cameras, masks)
