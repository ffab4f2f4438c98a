"""Photo-consistency: kernel parity, voxel colouring and space carving against analytic truth, real data, errors."""

import importlib

import numpy as np
import pytest
from scipy.ndimage import binary_dilation, binary_erosion

import ibmgpu
from ibmgpu import backends
from ibmgpu.silhouettes import threshold_silhouette
from ibmgpu.synthetic import chamfer_distance, make_scene, ring_cameras, surface_accuracy, texture

from .test_real_data import BOXES
from .tolerances import tolerance

visual_hull_module = importlib.import_module("ibmgpu.visual_hull")
NEAR = np.ones((3, 3, 3), bool)  # a voxel's 26-neighbourhood and itself


def true_shell(scene, grid, *, visible_only=False):
    """The true solid's voxelisation's outer layer (voxels of the solid with a 6-neighbour outside it); with
    ``visible_only``, without the bottom face (outward normal z < -0.5) that a ring above the object never sees."""
    solid = scene.solid.occupancy(grid)
    shell = solid & ~binary_erosion(solid, border_value=0)
    if visible_only:
        shell &= scene.solid.normal(grid.centers())[..., 2] >= -0.5
    return shell


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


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
    # most of the layer projects onto background and gathers nothing: the statistics are compared on enough
    # voxels that gather pixels (measured 26 % of the layer)
    assert (reference[2] > 0).mean() > 0.2
    # float32 sums of per-view means (0..255) against float64: 1e-2 levels, far below one colour level
    np.testing.assert_allclose(mean[same], reference[0][same], **tolerance("colour", "float32"))
    np.testing.assert_allclose(spread[same], reference[1][same], **tolerance("colour", "float32"))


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
    np.testing.assert_allclose(np.asarray(ncc)[same], reference[same], **tolerance("ncc", "float32"))


def test_ncc_carving_stays_inside_the_hull_and_carves(dented):
    """NCC carving moves the hull toward the true solid: closer in IoU and Chamfer distance, and every voxel of
    the true surface keeps a voxel within one voxel (measured at 24^3: IoU 0.757 -> 0.786, Chamfer 0.036 ->
    0.028 world units = 0.69 voxel, 5.4 % of the solid's voxels lost, none of the surface beyond one voxel)."""
    grid = dented.grid(24)
    hull = ibmgpu.visual_hull(dented.cameras, dented.masks, grid)
    carved, _ = ibmgpu.space_carving(dented.cameras, dented.images, grid, masks=dented.masks, test="ncc", max_rounds=3)
    truth = dented.solid.occupancy(grid)
    ious = iou(hull.occupancy, truth), iou(carved.occupancy, truth)
    chamfers = chamfer_distance(hull, dented.solid)["chamfer"], chamfer_distance(carved, dented.solid)["chamfer"]
    lost = (truth & ~carved.occupancy).sum() / truth.sum()
    surface_kept = binary_dilation(carved.occupancy, NEAR)[true_shell(dented, grid)].mean()
    print(
        f"IoU with the solid: hull {ious[0]:.3f} carved {ious[1]:.3f}; Chamfer hull {chamfers[0]:.4f} carved "
        f"{chamfers[1]:.4f} (voxel {grid.voxel_size:.3f}); solid lost {lost:.4f}; surface kept {surface_kept:.4f}"
    )
    assert not np.any(carved.occupancy & ~hull.occupancy)
    assert ious[1] >= ious[0] + 0.02 and chamfers[1] <= 0.85 * chamfers[0] and chamfers[1] < 0.75 * grid.voxel_size
    assert lost < 0.08 and surface_kept >= 0.99


@pytest.mark.parametrize("algorithm", ["carving", "coloring"])
def test_pipelines_match_the_reference(backend_device, dented, algorithm):
    backend, device = backend_device
    grid = jittered(dented.grid(20))
    results = {}
    for name, dev in (("numpy", "cpu"), (backend, device)):
        if algorithm == "carving":
            volume, _ = ibmgpu.space_carving(
                dented.cameras,
                dented.images,
                grid,
                masks=dented.masks,
                backend=name,
                device=dev,
                max_rounds=4,
                threshold=18,  # one bound for both backends (the automatic one is tested in test_photo_defaults.py)
            )
        else:
            volume = ibmgpu.voxel_coloring(
                dented.cameras, dented.images, grid, masks=dented.masks, backend=name, device=dev, threshold=18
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
    # 18 levels, the former fixed default, tuned on this scene (the automatic bound keeps a quarter of the dent
    # here, 24 % of it, and loses 0.5 % of the solid: tested on unseen scenes in test_photo_defaults.py)
    carved, report = ibmgpu.space_carving(dented.cameras, dented.images, grid, masks=dented.masks, threshold=18)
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
    # mean distance of the carved surface to the true one: well under a voxel (measured 0.6), and under the hull's
    assert carved_accuracy["mean"] < 0.7 * hull_accuracy["mean"] and carved_accuracy["mean"] < 0.75 * grid.voxel_size
    coloured = occupancy & np.isfinite(carved.score)
    # the colours are compared on the coloured voxels only: they must cover the surface the cameras see (every
    # true surface voxel but the bottom face's has a coloured voxel within one voxel; measured 0.999)
    covered = binary_dilation(coloured, NEAR)[true_shell(dented, grid, visible_only=True)].mean()
    print(f"visible true surface within one voxel of a coloured voxel: {covered:.4f}")
    assert covered >= 0.98
    surface = np.argwhere(coloured)
    centres = grid.origin + (surface + 0.5) * grid.voxel_size
    error = np.abs(carved.colors[tuple(surface.T)].astype(float) - 255 * texture(centres)).mean(axis=1)
    assert np.median(error) < 15


def test_voxel_coloring_colours_the_surface(dented):
    grid = dented.grid(32)
    volume = ibmgpu.voxel_coloring(dented.cameras, dented.images, grid, masks=dented.masks, threshold=18)
    centres = grid.origin + (np.argwhere(volume.occupancy) + 0.5) * grid.voxel_size
    distance = dented.solid.sdf(centres) / grid.voxel_size
    assert np.quantile(np.abs(distance), 0.9) < 1.0  # a shell on the true surface, the dent included
    # and the whole surface the cameras see: every true surface voxel but the bottom face's has a kept voxel
    # within one voxel (measured 0.997)
    covered = binary_dilation(volume.occupancy, NEAR)[true_shell(dented, grid, visible_only=True)].mean()
    print(f"{volume.n_occupied} voxels; visible true surface within one voxel of one: {covered:.4f}")
    assert covered >= 0.98
    error = np.abs(volume.colors[volume.occupancy].astype(float) - 255 * texture(centres)).mean(axis=1)
    assert np.median(error) < 15


@pytest.mark.parametrize("name", ["templeSparseRing", "dinoSparseRing"])
def test_carving_real_rings_stays_inside_the_hull(shared_data, name):
    scene = ibmgpu.load_scene(shared_data / name)
    masks = [threshold_silhouette(image) for image in scene.images]
    grid = ibmgpu.VoxelGrid.from_bbox(*ibmgpu.silhouette_box(scene.cameras, masks, margin=0.02), 40)
    hull = ibmgpu.visual_hull(scene.cameras, masks, grid)
    # real photographs carry view-dependent shadows (the gantry's, README.txt) and exposure changes: a tolerance
    # above the synthetic scenes' 18 is needed; 45 is a user's choice here, not a tuned default
    carved, report = ibmgpu.space_carving(scene.cameras, scene.images, grid, masks=masks, max_rounds=3, threshold=45)
    print(f"{name}: hull {hull.n_occupied} voxels, carved to {carved.n_occupied} in {len(report.passes)} passes")
    assert not np.any(carved.occupancy & ~hull.occupancy)
    # carving keeps the object: the carved volume still reaches every face of the published tight box to within
    # 1.5 voxels (measured: at most 1.04 voxels inside, on dinoSparseRing's +x face)
    lo, hi = carved.occupied_bbox()
    true_lo, true_hi = (np.array(corner) for corner in BOXES[name])
    overshoot = np.concatenate([true_lo - lo, hi - true_hi]) / grid.voxel_size
    print(f"{name}: carved box overshoots the tight box by {np.round(overshoot, 2)} voxels (-x -y -z +x +y +z)")
    assert np.all(overshoot >= -1.5)
    # colours: on the voxels that got one (those seen by enough views), which must be most of the carved
    # surface (measured 75 % / 83 %; the rest is seen by too few views); their mean is the photographed object's
    # mean colour to 10 levels per channel (measured within 5; a channel swap is off by ~60 on the temple)
    coloured = np.isfinite(carved.score) & carved.occupancy
    surface = carved.occupancy & ~binary_erosion(carved.occupancy, border_value=0)
    photographed = np.concatenate([image[mask] for image, mask in zip(scene.images, masks, strict=True)]).mean(axis=0)
    voxel_mean = carved.colors[coloured].mean(axis=0)
    print(
        f"{name}: {coloured[surface].mean():.3f} of the surface coloured; mean colour {np.round(voxel_mean, 1)}, "
        f"photographed {np.round(photographed, 1)}"
    )
    assert coloured[surface].mean() >= 0.6
    np.testing.assert_allclose(voxel_mean, photographed, atol=10)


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

    def test_min_views_no_sweep_reaches_is_refused(self):
        """An 8-view ring: no sweep has 6 views behind its plane, so nothing is judged and the hull would come
        back unchanged as a "photo hull"."""
        scene = make_scene("dented_box", 8, width=48, height=36)
        with pytest.raises(ibmgpu.errors.InputError, match=r"judged none of the \d+ voxels.*min_views=6"):
            ibmgpu.space_carving(scene.cameras, scene.images, scene.grid(16), masks=scene.masks, min_views=6)

    def test_carving_that_collapses_the_hull_is_refused(self):
        scene = make_scene("dented_box", 8, width=48, height=36)
        options = dict(masks=scene.masks, backend="numpy")
        with pytest.raises(
            ibmgpu.errors.InputError, match=r"removed 9\d\.\d% of the \d+ starting.*\(given\).*raise --threshold"
        ):
            ibmgpu.space_carving(scene.cameras, scene.images, scene.grid(16), threshold=18, **options)
        carved, report = ibmgpu.space_carving(scene.cameras, scene.images, scene.grid(16), threshold=40, **options)
        assert report.carved > 0 and carved.n_occupied > 0.05 * (carved.n_occupied + report.carved)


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
