"""Visual hull: parity of every backend with the reference, analytic truth, real data, bad input."""

import cv2
import numpy as np
import pytest

import ibmgpu
from ibmgpu.cli import bundled_scene_path
from ibmgpu.mesh import render_mask
from ibmgpu.silhouettes import chroma_key, threshold_silhouette
from ibmgpu.synthetic import make_scene, render, ring_cameras, solid_by_name

MODES = [(False, "keep"), (False, "carve"), (True, "keep"), (True, "carve")]
MODE_IDS = ["point-keep", "point-carve", "conservative-keep", "conservative-carve"]
BOXES = {  # published tight boxes (README.txt of each dataset)
    "dinoSparseRing": ((-0.061897, -0.018874, -0.057845), (0.010897, 0.068227, 0.015495)),
    "templeSparseRing": ((-0.073568, 0.021728, -0.012445), (0.028855, 0.181892, 0.062736)),
}


def conservative_masks(masks: np.ndarray) -> np.ndarray:
    """Rendered masks mark pixels whose centre ray hits the solid; dilating by one pixel covers every pixel the
    solid touches (for these smooth solids), which the conservative hull's guarantee assumes."""
    return np.stack([cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) for m in masks]).astype(bool)


@pytest.fixture(scope="module")
def partial_scene():
    """A concave solid seen by 10 zoomed-in cameras: it leaves the field of view in every image."""
    solid = solid_by_name("dented_box")
    lo, hi = solid.bbox()
    cameras = ring_cameras(10, radius=2.2, elevation_deg=35, target=(lo + hi) / 2, width=64, height=48, focal=70.0)
    views = render(solid, cameras)
    return solid, cameras, views.masks


@pytest.fixture(scope="module")
def torus_scene():
    return make_scene("torus", 9, width=64, height=48)


def assert_same_occupancy(result, reference, what):
    differ = int((result != reference).sum())
    union = int((result | reference).sum())
    iou = 1 - differ / max(union, 1)
    assert differ == 0, f"{what}: {differ} voxels differ from the reference (IoU {iou:.5f})"


@pytest.mark.parametrize(("conservative", "outside"), MODES, ids=MODE_IDS)
@pytest.mark.parametrize("octree", [False, True], ids=["dense", "octree"])
def test_parity_synthetic(backend_device, partial_scene, torus_scene, conservative, outside, octree):
    backend, device = backend_device
    for name, (cameras, masks, grid) in {
        "partial dented box": (
            partial_scene[1],
            partial_scene[2],
            ibmgpu.VoxelGrid.from_bbox((-1.1,) * 3, (1.1,) * 3, 30),
        ),
        "torus": (torus_scene.cameras, torus_scene.masks, torus_scene.grid(28)),
    }.items():
        options = dict(conservative=conservative, outside=outside, min_views=2 if outside == "keep" else 1)
        reference = ibmgpu.visual_hull(cameras, masks, grid, backend="numpy", **options).occupancy
        result = ibmgpu.visual_hull(
            cameras, masks, grid, backend=backend, device=device, octree=octree, **options
        ).occupancy
        assert_same_occupancy(result, reference, f"{name}, {backend} on {device}")


def test_parity_dino(backend_device):
    backend, device = backend_device
    scene = ibmgpu.load_scene(bundled_scene_path())  # the bundled copy of dinoSparseRing: present on any machine
    masks = [threshold_silhouette(image) for image in scene.images]
    grid = ibmgpu.VoxelGrid.from_bbox(*ibmgpu.silhouette_box(scene.cameras, masks, margin=0.05), 40)
    for conservative in (False, True):
        reference = ibmgpu.visual_hull(scene.cameras, masks, grid, backend="numpy", conservative=conservative)
        for octree in (False, True):
            result = ibmgpu.visual_hull(
                scene.cameras, masks, grid, backend=backend, device=device, octree=octree, conservative=conservative
            )
            assert_same_occupancy(result.occupancy, reference.occupancy, f"dino, {backend} on {device}")


@pytest.mark.parametrize("name", ["sphere", "box", "torus", "dented_box"])
def test_conservative_hull_contains_the_solid(name):
    scene = make_scene(name, 8, width=64, height=48)
    grid = scene.grid(24)
    truth = scene.solid.occupancy(grid)
    for octree in (False, True):
        hull = ibmgpu.visual_hull(
            scene.cameras, conservative_masks(scene.masks), grid, conservative=True, octree=octree
        ).occupancy
        assert np.all(hull[truth]), f"{name}: {int((truth & ~hull).sum())} solid voxels carved"
        assert hull.sum() < 3 * truth.sum()


def test_more_views_never_add_voxels(torus_scene):
    grid = torus_scene.grid(24)
    for conservative in (False, True):
        previous = None
        for n_views in (2, 4, 6, 9):
            hull = ibmgpu.visual_hull(
                torus_scene.cameras[:n_views], torus_scene.masks[:n_views], grid, conservative=conservative
            ).occupancy
            if previous is not None:
                assert not np.any(hull & ~previous), f"{n_views} views added voxels"
                assert hull.sum() <= previous.sum()
            previous = hull


def test_concavity_is_not_recovered_but_bounded():
    """A hull cannot see into the dent (it is an outer bound): the dent's voxels stay, the box around them too."""
    scene = make_scene("dented_box", 12, width=64, height=48)
    grid = scene.grid(24)
    hull = ibmgpu.visual_hull(scene.cameras, conservative_masks(scene.masks), grid, conservative=True).occupancy
    truth = scene.solid.occupancy(grid)
    dent = scene.solid.dent_occupancy(grid)
    assert dent.sum() > 20
    assert np.all(hull[truth]) and np.all(hull[dent])  # the dent is filled in: no view sees into it


def test_octree_does_less_work_than_dense():
    scene = make_scene("sphere", 12, width=96, height=72)
    grid = scene.grid(64)
    octree = ibmgpu.visual_hull_octree(scene.cameras, scene.masks, grid)
    assert sum(octree.cells_tested) < 0.25 * grid.n_voxels
    assert octree.n_occupied == int(octree.to_dense().sum())


@pytest.mark.parametrize("name", sorted(BOXES))
def test_middlebury_hulls_bound_the_published_box(shared_data, name):
    scene = ibmgpu.load_scene(shared_data / name)
    masks = [threshold_silhouette(image) for image in scene.images]
    grid = ibmgpu.VoxelGrid.from_bbox(*ibmgpu.silhouette_box(scene.cameras, masks, margin=0.05), 128)
    hull = ibmgpu.visual_hull(scene.cameras, masks, grid, octree=True)
    lo, hi = hull.occupied_bbox()
    true_lo, true_hi = (np.array(corner) for corner in BOXES[name])
    overshoot = np.concatenate([true_lo - lo, hi - true_hi]) / grid.voxel_size
    print(f"{name}: hull overshoots the tight box by {np.round(overshoot, 2)} voxels (-x -y -z +x +y +z)")
    assert np.all(overshoot >= -1.0), f"the hull misses the tight box by more than a voxel: {overshoot}"
    mesh = hull.to_mesh()
    assert mesh.is_watertight
    ious = []
    for camera, mask in zip(scene.cameras, masks, strict=True):
        rendered = render_mask(mesh, camera)
        ious.append((rendered & mask).sum() / (rendered | mask).sum())
    print(f"{name}: reprojection IoU per view {np.round(ious, 3)}, median {np.median(ious):.4f}")
    assert np.median(ious) >= 0.95


def test_oxford_chroma_hull(shared_data):
    scene = ibmgpu.load_scene(shared_data / "oxford_dinosaur")
    masks = [chroma_key(image) for image in scene.images]
    grid = ibmgpu.VoxelGrid.from_bbox(*ibmgpu.silhouette_box(scene.cameras, masks, margin=0.05), 96)
    hull = ibmgpu.visual_hull(scene.cameras, masks, grid, octree=True)
    assert hull.to_mesh().is_watertight
    lo, hi = hull.occupied_bbox()
    published_lo, published_hi = np.array([-0.042, -0.079, -0.72]), np.array([0.038, 0.022, -0.538])
    print(f"oxford hull box {np.round(lo, 4)} - {np.round(hi, 4)}")
    # within 1 cm (10 % of the object) of the README's approximate bounds; see the issue note for y
    np.testing.assert_allclose(lo, published_lo, atol=0.01)
    np.testing.assert_allclose(hi, published_hi, atol=0.01)


class TestBadInput:
    @pytest.fixture
    def scene(self):
        return make_scene("sphere", 4, width=32, height=24)

    def test_empty_and_full_masks(self, scene):
        grid = scene.grid(8)
        masks = scene.masks.copy()
        masks[2] = False
        with pytest.raises(ValueError, match="mask 2 is empty"):
            ibmgpu.visual_hull(scene.cameras, masks, grid)
        masks[2] = True
        with pytest.raises(ValueError, match="mask 2 is all object"):
            ibmgpu.visual_hull(scene.cameras, masks, grid)

    def test_wrong_sizes_and_counts(self, scene):
        grid = scene.grid(8)
        masks = list(scene.masks)
        masks[1] = masks[1][:-1]
        expected = r"mask 1 has shape \(23, 32\) \(rows, columns\), but its camera's image has \(24, 32\): 32x24 pixels"
        with pytest.raises(ValueError, match=expected):
            ibmgpu.visual_hull(scene.cameras, masks, grid)
        with pytest.raises(ValueError, match="4 cameras but 3 masks"):
            ibmgpu.visual_hull(scene.cameras, scene.masks[:3], grid)

    def test_box_no_camera_sees(self, scene):
        grid = ibmgpu.VoxelGrid.from_bbox((50, 50, 50), (51, 51, 51), 8)
        with pytest.raises(ValueError, match="no camera sees the box"):
            ibmgpu.visual_hull(scene.cameras, scene.masks, grid)

    def test_options(self, scene):
        grid = scene.grid(8)
        with pytest.raises(ValueError, match="min_views must be between 1 and the number of views"):
            ibmgpu.visual_hull(scene.cameras, scene.masks, grid, min_views=5)
        with pytest.raises(ValueError, match="outside must be 'keep' or 'carve'"):
            ibmgpu.visual_hull(scene.cameras, scene.masks, grid, outside="drop")

    def test_empty_hull_is_an_error(self, scene):
        masks = scene.masks.copy()
        masks[0] = False
        masks[0][0, 0] = True  # a speck in a corner: nothing is consistent with it
        with pytest.raises(ValueError, match="the visual hull is empty"):
            ibmgpu.visual_hull(scene.cameras, masks, scene.grid(8))

    def test_memory_budget(self, scene):
        grid = ibmgpu.VoxelGrid.from_bbox((-1, -1, -1), (1, 1, 1), 2048)
        with pytest.raises(ibmgpu.MemoryBudgetError, match="dense hull of"):
            ibmgpu.visual_hull(scene.cameras, scene.masks, grid)
