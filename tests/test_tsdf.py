"""TSDF fusion (Curless & Levoy): kernel parity, the surface from exact depth maps against the analytic truth, the
hull closing what no view measured, the choices, bad input."""

import numpy as np
import pytest

from ibmgpu import backends
from ibmgpu.errors import InputError

# float32 kernels against the float64 reference (3 views on a 20^3 grid, running averages of up to 3 terms): seen
# 1.7e-6 in the distance and 2.1e-7 in the weight (Warp and Taichi on the CPU)
TSDF_ATOL = 1e-5


def look_at_projections(n_views: int, size: float) -> np.ndarray:
    """(V, 3, 4) projections of index space from cameras on a circle around the centre of a ``size``^3 grid."""
    K = np.array([[40.0, 0, 16], [0, 40, 12], [0, 0, 1]])
    Q = np.zeros((n_views, 3, 4))
    centre = np.full(3, size / 2)
    for view in range(n_views):
        a = 0.5 * view
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        C = centre - 2 * size * R[2]
        Q[view] = K @ np.hstack([R, -(R @ C)[:, None]])
    return Q


def test_kernel_matches_the_reference(backend_device):
    backend, device = backend_device
    rng = np.random.default_rng(3)
    Q = look_at_projections(3, 20)
    depth = 40.0 + rng.normal(0, 2, (3, 24, 32))  # the band crosses the grid: updates of both signs and clamps
    depth[:, :3] = np.nan  # rows with no depth
    weights = rng.uniform(0, 1, (3, 24, 32))
    weights[:, :, :2] = 0  # columns with no evidence
    start = (np.clip(rng.normal(0, 0.5, (20, 20, 20)), -1, 1), rng.uniform(0, 2, (20, 20, 20)))
    results = {}
    for name, dev in ((backend, device), ("numpy", "cpu")):
        results[name] = backends.resolve("tsdf_integrate", name, dev)(*start, Q, depth, weights, 3.0, 2.5)
    for index, what in enumerate(("tsdf", "weight")):
        error = np.abs(np.asarray(results[backend][index], np.float64) - results["numpy"][index]).max()
        print(f"{backend} on {device}, {what}: worst error {error:.2e}")
        assert error <= TSDF_ATOL
    tsdf, weight = results["numpy"]
    assert np.any(weight >= 2.5) and np.any(weight == start[1])  # capped somewhere, untouched elsewhere
    assert np.any((tsdf > 0) & (tsdf < 1)) and np.any(tsdf < 0) and np.any(tsdf == 1)


def test_a_block_with_its_offset_is_the_whole_grid_there(backend_device):
    """The contract's offset (a tile's corner): a block of the grid, integrated through the whole grid's
    projections, equals the whole grid's result on that block bit for bit (the same float32 operations per voxel)."""
    backend, device = backend_device
    rng = np.random.default_rng(4)
    Q = look_at_projections(3, 20)
    depth = 40.0 + rng.normal(0, 2, (3, 24, 32))
    weights = rng.uniform(0, 1, (3, 24, 32))
    start = (np.clip(rng.normal(0, 0.5, (20, 20, 20)), -1, 1), rng.uniform(0, 2, (20, 20, 20)))
    integrate = backends.resolve("tsdf_integrate", backend, device)
    whole = [np.asarray(a) for a in integrate(*start, Q, depth, weights, 3.0, 2.5)]
    corner, size = (3, 11, 6), (9, 7, 14)
    block = tuple(slice(c, c + n) for c, n in zip(corner, size, strict=True))
    part = integrate(start[0][block], start[1][block], Q, depth, weights, 3.0, 2.5, offset=corner)
    for index in range(2):
        assert np.array_equal(np.asarray(part[index]), whole[index][block])


@pytest.fixture(scope="module")
def rendered():
    """A torus (no other test fuses it) from one ring of 24 views, its rendered depth maps as exact stereo
    (confidence 1, masked), and its visual hull on a 48^3 grid."""
    from ibmgpu.stereo import DepthMap
    from ibmgpu.synthetic import Torus, scene_truth, textured_scene
    from ibmgpu.visual_hull import visual_hull

    scene = textured_scene(
        Torus(major_radius=0.34, minor_radius=0.13), elevation=35, contrast=1, noise=0, shading=True, frequency=9,
        seed=2,
    )  # fmt: skip
    grid = scene.grid(48, 0.08)
    maps = []
    for view, camera in enumerate(scene.cameras):
        depth = np.where(scene.masks[view], scene.views.depths[view], np.nan).astype(np.float32)
        planes = np.linspace(np.nanmin(depth), np.nanmax(depth), 64)
        maps.append(DepthMap(depth, np.zeros_like(depth), np.ones_like(depth), planes, view, camera))
    hull = visual_hull(scene.cameras, scene.masks, grid)
    return scene, grid, maps, hull, scene_truth(scene, grid)


def test_exact_depth_maps_give_the_true_surface(rendered):
    """Without a hull the mesh is the measured surface only: within a fraction of a voxel of the truth (seen 0.13
    voxels at the 90th percentile; the hull's voxel measure is ~1), covering most of what the views see."""
    from ibmgpu.synthetic import point_accuracy_completeness
    from ibmgpu.tsdf import fuse_tsdf

    scene, grid, maps, _, (truth, seen) = rendered
    lines = []
    result = fuse_tsdf(maps, grid, log=lines.append)
    mesh = result.to_mesh()
    error = np.abs(scene.solid.sdf(np.asarray(mesh.vertices))) / grid.voxel_size
    accuracy, completeness = point_accuracy_completeness(np.asarray(mesh.vertices), grid, truth, seen=seen)
    print(lines, f"p90 |sdf| {np.quantile(error, 0.9):.3f} voxels, completeness {completeness:.3f}")
    assert np.quantile(error, 0.9) <= 0.3
    assert completeness >= 0.85
    assert lines[0].startswith("tsdf: truncation") and result.choices["truncation_voxels"] == pytest.approx(3.0)


def test_the_hull_closes_what_no_view_measured(rendered, tmp_path):
    from ibmgpu.grid import Volume
    from ibmgpu.tsdf import fuse_tsdf, load_choices

    scene, grid, maps, hull, _ = rendered
    result = fuse_tsdf(maps, grid, hull=hull)
    mesh = result.to_mesh()
    assert mesh.is_watertight
    # the measured voxels keep what the views measured; the rest are outside beyond the hull, and inside it on the
    # side of the nearest measured voxel: both sides occur (the unseen core solid, the hull's excess empty)
    assert np.all(result.tsdf[~result.measured & ~hull.occupancy] == 1)
    filled = result.tsdf[~result.measured & hull.occupancy]
    assert np.all(np.isin(filled, (-1, 1))) and np.any(filled == -1) and np.any(filled == 1)
    path = tmp_path / "tsdf.npz"
    result.volume.save(path)
    assert load_choices(path) == pytest.approx(result.choices)
    assert np.array_equal(Volume.load(path).occupancy, result.tsdf < 0)


def test_depths_other_maps_do_not_confirm_weigh_nothing(rendered):
    """Exact maps with one in ten depths pushed 10 voxels too deep: most wrong ones are not confirmed by 2 other
    maps and weigh nothing, while ``min_agree=0`` integrates them and pits the solid (measured: of the 9676 solid
    voxels the clean maps less those pixels give, 1646 lost with the test, 2999 without; some pushed depths land on
    the torus' far side, which other maps confirm); the choices say what was used."""
    from dataclasses import replace

    from ibmgpu.tsdf import TSDFOptions, fuse_tsdf

    _, grid, maps, hull, _ = rendered
    rng = np.random.default_rng(3)
    spoilt = []
    for depth_map in maps:
        depth = depth_map.depth.copy()
        wrong = np.isfinite(depth) & (rng.random(depth.shape) < 0.1)
        depth[wrong] += 10 * grid.voxel_size
        spoilt.append(replace(depth_map, depth=depth))
    holes = [  # the clean maps less the spoilt pixels: the most the test can give back
        replace(m, confidence=np.isclose(m.depth, w.depth).astype(np.float32))
        for m, w in zip(maps, spoilt, strict=True)
    ]
    clean = fuse_tsdf(holes, grid, TSDFOptions(min_agree=0), hull=hull)
    checked = fuse_tsdf(spoilt, grid, hull=hull)
    trusting = fuse_tsdf(spoilt, grid, TSDFOptions(min_agree=0), hull=hull)
    assert checked.choices["min_agree"] == 2 and 0 < checked.choices["tolerance"] < 0.05
    assert trusting.choices["min_agree"] == 0
    assert any("depths confirmed by 2+ other maps" in line for line in checked.notes)
    inside = clean.tsdf < 0
    # the solid the clean maps give: kept by the checked fusion, pitted by the trusting one
    lost_checked = np.count_nonzero(inside & (checked.tsdf >= 0))
    lost_trusting = np.count_nonzero(inside & (trusting.tsdf >= 0))
    print(f"solid voxels lost: checked {lost_checked}, trusting {lost_trusting} of {np.count_nonzero(inside)}")
    assert lost_checked * 1.5 < lost_trusting


def test_maps_without_a_depth_or_a_plane_step_fuse_without_the_test(rendered):
    """Nothing to test (no finite depth; or a single plane, no resolution to take a tolerance from): the fusion
    runs as without it and says so in its choices."""
    from dataclasses import replace

    from ibmgpu.tsdf import fuse_tsdf

    _, grid, maps, hull, _ = rendered
    empty = [replace(m, depth=np.full_like(m.depth, np.nan)) for m in maps[:4]]
    result = fuse_tsdf(empty, grid, hull=hull)
    assert not result.measured.any() and result.choices["tolerance_source"] == "no depth"
    flat = [replace(m, depths=np.array([1.0])) for m in maps[:4]]
    result = fuse_tsdf(flat, grid, hull=hull)
    assert result.choices["min_agree"] == 0 and "no plane steps" in result.choices["tolerance_source"]


def test_a_given_truncation_wins_and_bad_input_is_refused(rendered):
    from ibmgpu.grid import Volume, VoxelGrid
    from ibmgpu.tsdf import TSDFOptions, fuse_tsdf

    _, grid, maps, hull, _ = rendered
    result = fuse_tsdf(maps[:2], grid, TSDFOptions(truncation=5 * grid.voxel_size, min_weight=0.1))
    assert result.choices["truncation_source"] == "given" and result.choices["min_weight"] == 0.1
    with pytest.raises(InputError, match="at least one depth map"):
        fuse_tsdf([], grid)
    with pytest.raises(InputError, match="DepthMap"):
        fuse_tsdf([np.zeros((4, 4))], grid)
    with pytest.raises(InputError, match="truncation"):
        fuse_tsdf(maps, grid, TSDFOptions(truncation=-1.0))
    with pytest.raises(InputError, match="fusion's grid"):
        fuse_tsdf(maps, grid, hull=Volume(VoxelGrid(grid.origin, 2 * grid.voxel_size, grid.shape), hull.occupancy))


def test_stereo_fuse_tsdf_writes_a_closed_mesh_nearer_the_truth_than_the_hull(tmp_path, capsys):
    """``ibmgpu stereo --fuse tsdf`` on the dented box (finely textured, masks given): the mesh is closed by the
    hull, and its median distance to the true surface is below the hull mesh's (seen at 32^3: 0.64 against 1.09
    voxels; the 90th percentiles are the unseen bottom's, where both are the hull)."""
    import trimesh

    from ibmgpu.cli import main
    from ibmgpu.synthetic import make_scene
    from ibmgpu.tsdf import load_choices

    scene = make_scene("dented_box", 12, width=120, height=90, texture_frequency=30.0)
    folder = scene.write(tmp_path / "scene")
    common = [str(folder), "--resolution", "32", "--quiet"]
    assert main(["stereo", *common, "--fuse", "tsdf", "--planes", "64", "--out", str(tmp_path / "tsdf.ply")]) == 0
    printed = capsys.readouterr().out
    assert "tsdf: truncation" in printed and "the silhouettes' hull closes it" in printed
    assert main(["hull", *common, "--out", str(tmp_path / "hull.ply")]) == 0
    voxel = scene.grid(32).voxel_size
    medians = {}
    for name in ("tsdf", "hull"):
        mesh = trimesh.load(tmp_path / f"{name}.ply")
        assert mesh.is_watertight
        medians[name] = float(np.median(np.abs(scene.solid.sdf(np.asarray(mesh.vertices))))) / voxel
    print(f"median distance to the truth (voxels): {medians}")
    assert medians["tsdf"] < medians["hull"]
    grid_file = tmp_path / "tsdf.npz"
    assert main(["stereo", *common, "--fuse", "tsdf", "--planes", "64", "--out", str(grid_file)]) == 0
    assert load_choices(grid_file)["truncation_source"].startswith("the larger of")


def test_views_integrated_in_several_launches_give_the_same_field(rendered, monkeypatch):
    import ibmgpu.tsdf as tsdf_module

    _, grid, maps, _, _ = rendered
    at_once = tsdf_module.fuse_tsdf(maps[:6], grid, backend="numpy")
    height, width = maps[0].depth.shape
    monkeypatch.setattr(tsdf_module, "LAUNCH_BYTES", 8 * height * width)  # one view per launch
    one_by_one = tsdf_module.fuse_tsdf(maps[:6], grid, backend="numpy")
    assert np.allclose(one_by_one.tsdf, at_once.tsdf, atol=1e-6)
    assert np.allclose(one_by_one.weight, at_once.weight, atol=1e-6)


def test_the_memory_is_checked_before_the_work(rendered, monkeypatch):
    from ibmgpu.errors import MemoryBudgetError
    from ibmgpu.grid import VoxelGrid
    from ibmgpu.tsdf import fuse_tsdf

    _, grid, maps, _, _ = rendered
    monkeypatch.setenv("IBMGPU_MEMORY_BUDGET", str(10 * 2**20))
    with pytest.raises(MemoryBudgetError, match="TSDF fusion on a 512x512x512 grid"):
        fuse_tsdf(maps, VoxelGrid(grid.origin, grid.voxel_size / 10, (512, 512, 512)))


def test_a_saturated_field_still_meshes_watertight():
    """Voxels at exactly -1 and +1 (the hull's fill, the clamp) make marching cubes' saddles tie; the mesh level
    just above 0 resolves them as connected (at level 0 a random +-1 field left 198 edges shared by four faces)."""
    from ibmgpu.grid import VoxelGrid
    from ibmgpu.tsdf import TSDFResult

    rng = np.random.default_rng(0)
    inside = rng.random((24, 24, 24)) < 0.5
    field = np.where(inside, -1.0, 1.0).astype(np.float32)
    grid = VoxelGrid(np.zeros(3), 0.1, field.shape)
    mesh = TSDFResult(field, np.ones_like(field), grid, np.ones(field.shape, bool), inside).to_mesh()
    assert len(mesh.faces) > 0 and mesh.is_watertight


def test_a_bad_tsdf_option_is_refused_before_the_sweeps(tmp_path, capsys):
    from ibmgpu.cli import main
    from ibmgpu.synthetic import make_scene

    folder = make_scene("sphere", 4, width=40, height=30).write(tmp_path / "scene")
    arguments = ["stereo", str(folder), "--fuse", "tsdf", "--truncation", "-1", "--out", str(tmp_path / "m.ply")]
    assert main(arguments) != 0
    error = capsys.readouterr()
    assert "truncation" in error.err and "depth map(s)" not in error.out  # no sweep ran


def test_specks_are_dropped_and_a_second_object_kept():
    import trimesh

    from ibmgpu.mesh import without_specks

    big = trimesh.creation.icosphere(subdivisions=4)  # 5120 faces
    speck = trimesh.creation.icosphere(subdivisions=0, radius=0.05).apply_translation([3, 0, 0])  # 20 faces
    twin = trimesh.creation.icosphere(subdivisions=4).apply_translation([-3, 0, 0])
    cleaned = without_specks(trimesh.util.concatenate([big, speck, twin]))
    assert len(cleaned.faces) == 2 * len(big.faces)
    assert cleaned.metadata["specks"] == {"pieces": 1, "faces": len(speck.faces)}
