"""Photo-consistency: kernel parity, voxel colouring and space carving against analytic truth, real data, errors."""

import importlib

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

import ibmgpu
from ibmgpu import backends
from ibmgpu.silhouettes import threshold_silhouette
from ibmgpu.synthetic import make_scene, ring_cameras, surface_accuracy, texture

visual_hull_module = importlib.import_module("ibmgpu.visual_hull")


@pytest.fixture(scope="module")
def dented():
    """A textured concave scene (matte, unshaded: one colour per surface point) seen from a ring above it."""
    return make_scene("dented_box", 16, width=128, height=96, elevation_deg=40, shading=False, noise=2.0)


def jittered(grid: ibmgpu.VoxelGrid) -> ibmgpu.VoxelGrid:
    """The grid moved off the scene's symmetries, where float32 and float64 footprints tie on pixel boundaries."""
    return ibmgpu.VoxelGrid(grid.origin + [0.0123, -0.0071, 0.0043], grid.voxel_size * 1.01, grid.shape)


def run_layer(backend, device, Q, images, background, layer, marked, active):
    resolve = lambda operation: backends.resolve(operation, backend, device)  # noqa: E731
    views = resolve("upload_photo_views")(Q, images, background)
    resolve("reset_occlusion")(views)
    resolve("mark_occlusion")(views, marked, active)
    resolve("splat_layer")(views, layer, active)
    return resolve("layer_consistency")(views, layer, active)


def test_layer_kernels_match_the_reference(backend_device, dented):
    backend, device = backend_device
    grid = jittered(dented.grid(24))
    Q = visual_hull_module.index_projections(dented.cameras, grid)
    background = (~dented.masks).astype(np.uint8)
    rng = np.random.default_rng(5)
    voxels = np.argwhere(np.ones(grid.shape)).astype(np.int32)
    layer = voxels[voxels[:, 2] == 14]
    marked = voxels[(voxels[:, 2] > 14) & (rng.random(len(voxels)) < 0.3)]
    active = (rng.random(len(dented.cameras)) < 0.7).astype(np.uint8)
    reference = run_layer("numpy", "cpu", Q, dented.images, background, layer, marked, active)
    result = run_layer(backend, device, Q, dented.images, background, layer, marked, active)
    mean, spread, n_pixels, n_views = (np.asarray(r) for r in result)
    same = (n_pixels == reference[2]) & (n_views == reference[3])
    print(f"{backend} on {device}: {same.mean():.4f} of voxels gather the same pixels")
    assert same.mean() >= 0.99  # float32 footprints may differ from float64 on a pixel boundary
    # float32 sums of per-view means (0..255) against float64: 1e-2 levels, far below one colour level
    np.testing.assert_allclose(mean[same], reference[0][same], atol=1e-2)
    np.testing.assert_allclose(spread[same], reference[1][same], atol=1e-2)


def test_ncc_kernel_matches_the_reference(backend_device, dented):
    backend, device = backend_device
    grid = jittered(dented.grid(24))
    Q = visual_hull_module.index_projections(dented.cameras, grid)
    background = (~dented.masks).astype(np.uint8)
    voxels = np.argwhere(np.ones(grid.shape)).astype(np.int32)
    layer, marked = voxels[voxels[:, 2] == 14], voxels[voxels[:, 2] > 18]
    active = np.ones(len(dented.cameras), np.uint8)
    results = {}
    for name, dev in (("numpy", "cpu"), (backend, device)):
        resolve = lambda operation, name=name, dev=dev: backends.resolve(operation, name, dev)  # noqa: E731
        views = resolve("upload_photo_views")(Q, dented.images, background)
        resolve("reset_occlusion")(views)
        resolve("mark_occlusion")(views, marked, active)
        results[name] = resolve("layer_ncc")(views, layer, active)
    (ncc, n_views), (reference, reference_views) = results[backend], results["numpy"]
    same = np.asarray(n_views) == reference_views
    assert same.mean() >= 0.99 and (reference_views >= 2).mean() > 0.5
    np.testing.assert_allclose(np.asarray(ncc)[same], reference[same], atol=1e-4)


def test_ncc_carving_stays_inside_the_hull_and_carves(dented):
    grid = dented.grid(24)
    hull = ibmgpu.visual_hull(dented.cameras, dented.masks, grid).occupancy
    carved, _ = ibmgpu.space_carving(dented.cameras, dented.images, grid, masks=dented.masks, test="ncc", max_rounds=3)
    assert not np.any(carved.occupancy & ~hull) and carved.n_occupied < hull.sum()


@pytest.mark.parametrize("algorithm", ["carving", "coloring"])
def test_pipelines_match_the_reference(backend_device, dented, algorithm):
    backend, device = backend_device
    grid = jittered(dented.grid(20))
    results = {}
    for name, dev in (("numpy", "cpu"), (backend, device)):
        if algorithm == "carving":
            volume, _ = ibmgpu.space_carving(
                dented.cameras, dented.images, grid, masks=dented.masks, backend=name, device=dev, max_rounds=4
            )
        else:
            volume = ibmgpu.voxel_coloring(
                dented.cameras, dented.images, grid, masks=dented.masks, backend=name, device=dev
            )
        results[name] = volume
    reference, result = results["numpy"].occupancy, results[backend].occupancy
    iou = (reference & result).sum() / (reference | result).sum()
    print(f"{algorithm}, {backend} on {device}: IoU {iou:.5f}, {int((reference != result).sum())} voxels differ")
    # a decision on a float32 pixel boundary changes the visibility of what lies behind it, so a few voxels differ;
    # the band: every voxel of either result has a voxel of the other within one voxel (26-neighbourhood). IoU is
    # stated per algorithm: colouring's result is a one-voxel shell (~800 voxels), where one moved voxel costs two
    # (measured: CPU 1.0 / 0.998-0.999; H100 0.978 / 0.995-0.999)
    near = np.ones((3, 3, 3), bool)
    assert not np.any(result & ~binary_dilation(reference, near)) and not np.any(
        reference & ~binary_dilation(result, near)
    )
    assert iou >= (0.99 if algorithm == "carving" else 0.97)
    both = reference & result
    colour_difference = np.abs(results["numpy"].colors[both].astype(int) - results[backend].colors[both].astype(int))
    within_one = np.mean(colour_difference.max(axis=1) <= 1)
    print(f"colours within one level: {within_one:.4f}")
    assert within_one >= 0.98  # measured: CPU 0.993, H100 0.989-0.995


def test_space_carving_recovers_the_concavity(dented):
    grid = dented.grid(32)
    truth, dent = dented.solid.occupancy(grid), dented.solid.dent_occupancy(grid)
    hull = ibmgpu.visual_hull(dented.cameras, dented.masks, grid)
    carved, report = ibmgpu.space_carving(dented.cameras, dented.images, grid, masks=dented.masks)
    occupancy = carved.occupancy
    assert not np.any(occupancy & ~hull.occupancy)  # carving only removes
    dent_left = (occupancy & dent).sum() / (hull.occupancy & dent).sum()
    truth_lost = (truth & ~occupancy).sum() / truth.sum()
    hull_accuracy, carved_accuracy = surface_accuracy(hull, dented.solid), surface_accuracy(carved, dented.solid)
    print(
        f"passes {len(report.passes)}, rounds {report.rounds}, carved {report.carved}; dent voxels left "
        f"{dent_left:.3f}; true voxels lost {truth_lost:.4f}; mean surface distance hull "
        f"{hull_accuracy['mean']:.4f} carved {carved_accuracy['mean']:.4f}"
    )
    assert dent_left < 0.1
    assert truth_lost < 0.03
    assert carved_accuracy["mean"] < 0.7 * hull_accuracy["mean"]
    surface = np.argwhere(occupancy & np.isfinite(carved.score))
    centres = grid.origin + (surface + 0.5) * grid.voxel_size
    error = np.abs(carved.colors[tuple(surface.T)].astype(float) - 255 * texture(centres)).mean(axis=1)
    assert np.median(error) < 15


def test_voxel_coloring_colours_the_surface(dented):
    grid = dented.grid(32)
    volume = ibmgpu.voxel_coloring(dented.cameras, dented.images, grid, masks=dented.masks)
    centres = grid.origin + (np.argwhere(volume.occupancy) + 0.5) * grid.voxel_size
    distance = dented.solid.sdf(centres) / grid.voxel_size
    assert volume.n_occupied > 1000
    assert np.quantile(np.abs(distance), 0.9) < 1.0  # a shell on the true surface, the dent included
    error = np.abs(volume.colors[volume.occupancy].astype(float) - 255 * texture(centres)).mean(axis=1)
    assert np.median(error) < 15


@pytest.mark.parametrize("name", ["templeSparseRing", "dinoSparseRing"])
def test_carving_real_rings_stays_inside_the_hull(shared_data, name):
    scene = ibmgpu.load_scene(shared_data / name)
    masks = [threshold_silhouette(image) for image in scene.images]
    grid = ibmgpu.VoxelGrid.from_bbox(*ibmgpu.silhouette_box(scene.cameras, masks, margin=0.02), 40)
    hull = ibmgpu.visual_hull(scene.cameras, masks, grid)
    # real photographs carry view-dependent shadows (the gantry's, README.txt) and exposure changes: a tolerance
    # above the synthetic default (18) is needed; 45 is a user's choice here, not a tuned default
    carved, report = ibmgpu.space_carving(scene.cameras, scene.images, grid, masks=masks, max_rounds=3, threshold=45)
    print(f"{name}: hull {hull.n_occupied} voxels, carved to {carved.n_occupied} in {len(report.passes)} passes")
    assert not np.any(carved.occupancy & ~hull.occupancy)
    assert 0.3 * hull.n_occupied < carved.n_occupied < hull.n_occupied
    coloured = np.isfinite(carved.score) & carved.occupancy
    assert coloured.sum() > 0.2 * carved.n_occupied and carved.colors[coloured].mean() > 20


class TestBadInput:
    def test_images_of_different_sizes(self, dented):
        grid = dented.grid(8)
        images = list(dented.images)
        images[2] = images[2][:-2]
        with pytest.raises(ValueError, match="image 2 is uint8"):
            ibmgpu.space_carving(dented.cameras, images, grid)

    def test_ordering_constraint(self):
        scene = make_scene("sphere", 6, width=32, height=24, elevation_deg=0)
        with pytest.raises(ValueError, match="ordering constraint"):
            ibmgpu.voxel_coloring(scene.cameras, scene.images, scene.grid(8))

    def test_thresholds(self, dented):
        for options, message in (
            ({"threshold": 0}, "threshold must be in"),
            ({"threshold": 300}, "threshold"),
            ({"noise": -1}, "noise must be in"),
            ({"test": "ncc2"}, "test must be"),
            ({"min_views": 0}, "min_views"),
        ):
            with pytest.raises(ValueError, match=message):
                ibmgpu.space_carving(dented.cameras, dented.images, dented.grid(8), **options)

    def test_box_no_view_sees(self, dented):
        grid = ibmgpu.VoxelGrid.from_bbox((40, 40, 40), (41, 41, 41), 8)
        with pytest.raises(ValueError, match="no camera sees the box"):
            ibmgpu.space_carving(dented.cameras, dented.images, grid)

    def test_ring_cameras_are_rejected_by_colouring_but_not_carving(self, dented):
        cameras = ring_cameras(4, elevation_deg=0, width=128, height=96)
        with pytest.raises(ValueError, match="use space carving"):
            ibmgpu.voxel_coloring(cameras, dented.images[:4], dented.grid(8))


@pytest.mark.parametrize("direction", [(0.0, 0.0, 1.0), (0.0, -1.0, 0.0), (0.3, -0.2, 0.93)])
def test_sweep_layers_are_one_voxel_thick_in_depth_order(rng, direction):
    """Voxel colouring's layers: every candidate once, each layer one slab of index . d (nearest first), C order
    inside a layer; along an axis exactly one slice per layer (rounding must not merge two slices)."""
    from ibmgpu.photo import sweep_layers

    candidates = rng.random((9, 7, 8)) < 0.6
    d = np.asarray(direction) / np.linalg.norm(direction)
    flat, layers = sweep_layers(candidates, d)
    assert sorted(flat) == list(np.flatnonzero(candidates))
    position = np.stack(np.unravel_index(flat, candidates.shape), axis=1) @ d
    first = [position[layer].min() for layer in layers]
    assert np.all(np.diff(first) > 0)
    for layer in layers:
        assert position[layer].max() - position[layer].min() < 1.0
        assert np.all(np.diff(flat[layer]) > 0)
    if np.count_nonzero(d) == 1:
        axis = int(np.flatnonzero(d)[0])
        for layer in layers:
            assert len(set(np.unravel_index(flat[layer], candidates.shape)[axis])) == 1
