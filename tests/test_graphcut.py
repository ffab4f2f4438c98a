"""Volumetric graph cut: energy-kernel parity, the concave scene against the hull, the ballooning term, real rings."""

import numpy as np
import pytest
import scipy.ndimage
from scipy.ndimage import binary_dilation, binary_erosion

import ibmgpu
from ibmgpu import backends
from ibmgpu.graphcut import GraphCutOptions, inside_distance, neighbourhood, view_arguments, volumetric_graph_cut
from ibmgpu.synthetic import chamfer_distance, dented_box_scene
from ibmgpu.visual_hull import visual_hull

from .test_real_data import BOXES
from .tolerances import tolerance


@pytest.fixture(scope="module")
def concave():
    """The dented box (a concavity no silhouette shows) from two rings, above and below, textured finely enough
    that a 5 x 5 patch is not a linear ramp; its hull on a 48^3 grid."""
    scene = dented_box_scene()
    grid = scene.grid(48)
    return scene, visual_hull(scene.cameras, scene.masks, grid)


def test_distance_pass_is_the_euclidean_transform(backend_device):
    backend, device = backend_device
    occupancy = np.zeros((21, 26, 17), bool)
    occupancy[2:19, 3:24, 1:16] = True
    occupancy[7:12, 9:14, 1:6] = False  # a pocket
    distance = inside_distance(occupancy, backend=backend, device=device)
    expected = scipy.ndimage.distance_transform_edt(np.pad(occupancy, 1))[1:-1, 1:-1, 1:-1]
    np.testing.assert_allclose(distance, expected, **tolerance("distance", "float32"))
    empty_line = np.full((4, 5, 6), np.inf, np.float32)
    assert np.isinf(backends.resolve("distance_pass", backend, device)(empty_line, 2)).all()


def test_energy_kernels_match_the_reference(backend_device, concave):
    backend, device = backend_device
    scene, hull = concave
    grid = hull.grid
    distance = inside_distance(hull.occupancy, backend="numpy")
    voxels = np.argwhere(hull.occupancy & (distance <= 4)).astype(np.int32)
    views = view_arguments(scene.cameras, scene.images, grid)
    arguments = (*views, distance, voxels, np.cos(np.radians(60)), np.cos(np.radians(40)), 0.5)
    score, used = backends.resolve("photo_consistency", backend, device)(*arguments)
    ref_score, ref_used = backends.resolve("photo_consistency", "numpy", "cpu")(*arguments)
    # a view sits on the angle or image-border test only by float32 rounding: allow a few such voxels
    same = used == ref_used
    assert same.mean() > 0.999
    np.testing.assert_allclose(score[same], ref_score[same], **tolerance("photo_score", "float32"))
    rho = np.random.default_rng(3).random(grid.shape).astype(np.float32)
    offsets, factors = neighbourhood(26)
    weights = backends.resolve("edge_weights", backend, device)(rho, offsets, factors)
    expected = backends.resolve("edge_weights", "numpy", "cpu")(rho, offsets, factors)
    np.testing.assert_allclose(weights, expected, **tolerance("edge_weights", "float32"))
    print(f"{backend} on {device}: {len(voxels)} voxels, views agree on {same.mean():.5f}")


def test_crofton_weights_measure_area_in_every_direction():
    """A plane with unit normal n cuts |n . e_k| / h^2 edges of direction k per unit area: the cost per unit area
    is sum_k factor_k |n . e_k|, 2 pi for an exact measure. 26-connectivity is within 8 % in every direction
    (measured -7 % .. +2.3 %); 6-connectivity (Vogiatzis et al.'s weights) spans 4/3 pi to 4/3 pi sqrt 3."""
    normals = np.random.default_rng(5).normal(size=(2000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    for connectivity, bound in ((26, 0.08), (6, 0.34)):
        offsets, factors = neighbourhood(connectivity)
        per_area = np.abs(normals @ offsets.T) @ factors / (2 * np.pi)
        print(f"{connectivity}-connected: cost / area / 2 pi in [{per_area.min():.3f}, {per_area.max():.3f}]")
        assert np.all(np.abs(per_area - 1) < bound)
    assert neighbourhood(6)[1] == pytest.approx(np.full(3, 4 / 3 * np.pi), rel=1e-3)


@pytest.mark.parametrize("connectivity", [6, 26])
def test_cut_beats_the_hull_on_the_concave_scene(concave, connectivity):
    scene, hull = concave
    options = GraphCutOptions(offset=0.3, balloon=4.5, connectivity=connectivity)
    result = volumetric_graph_cut(scene.cameras, list(scene.images), hull, options)
    assert result.flow == pytest.approx(result.cut_value, rel=1e-9)
    assert not np.any(result.volume.occupancy & ~hull.occupancy)
    ours, theirs = chamfer_distance(result.volume, scene.solid), chamfer_distance(hull, scene.solid)
    print(
        f"Chamfer: cut {ours['chamfer']:.4f}, hull {theirs['chamfer']:.4f} ({ours['chamfer'] / theirs['chamfer']:.2f})"
    )
    # against the truth: Chamfer under 0.75 voxel (measured 0.60 / 0.54), IoU with the solid's voxelisation
    # >= 0.9 (hull 0.78, cut 0.92 / 0.93), and every voxel of the true surface keeps a voxel within one voxel
    # (measured 0.999 / 0.994)
    assert ours["chamfer"] <= 0.5 * theirs["chamfer"] and ours["chamfer"] < 0.75 * hull.grid.voxel_size
    occupancy, truth = result.volume.occupancy, scene.solid.occupancy(hull.grid)
    iou = (occupancy & truth).sum() / (occupancy | truth).sum()
    shell = truth & ~binary_erosion(truth, border_value=0)
    surface_kept = binary_dilation(occupancy, np.ones((3, 3, 3), bool))[shell].mean()
    dent = scene.solid.dent_occupancy(hull.grid)
    print(
        f"IoU with the solid {iou:.4f}; true surface kept within a voxel {surface_kept:.4f}; dent: "
        f"{int((dent & occupancy).sum())} of its {int(dent.sum())} voxels left"
    )
    assert iou >= 0.9 and surface_kept >= 0.99
    assert (dent & occupancy).sum() < 0.5 * dent.sum()  # most of the concavity no silhouette shows
    mesh = result.volume.to_mesh()
    assert mesh.is_watertight


def test_balloon_inflates_from_the_minimal_surface_to_the_hull(concave):
    scene, hull = concave
    images = list(scene.images)
    volumes, results = [], {}
    for balloon in (0.0, 2.0, 4.5, 20.0, 1e4):
        result = volumetric_graph_cut(scene.cameras, images, hull, GraphCutOptions(offset=0.3, balloon=balloon))
        volumes.append(result.volume.n_occupied)
        results[balloon] = result
    print("volumes by lambda:", volumes)
    assert volumes == sorted(volumes) and volumes[0] < volumes[-1]
    assert volumes[-1] == hull.n_occupied  # a huge balloon keeps the whole band
    # lambda = 0: the minimal surface, no costlier than the two surfaces that bound the band
    minimal = results[0.0]
    assert minimal.energy(minimal.volume.occupancy) == pytest.approx(minimal.cut_value, rel=1e-9)
    assert minimal.cut_value <= minimal.energy(hull.occupancy) + 1e-9
    assert minimal.cut_value <= minimal.energy(hull.occupancy & ~minimal.band) + 1e-9


class TestBadInput:
    def test_errors(self, concave):
        scene, hull = concave
        images = list(scene.images)
        with pytest.raises(ValueError, match="as thick as the hull"):
            volumetric_graph_cut(scene.cameras, images, hull, GraphCutOptions(offset=2.0))
        with pytest.raises(ValueError, match="lambda must be >= 0"):
            volumetric_graph_cut(scene.cameras, images, hull, GraphCutOptions(offset=0.2, balloon=-1))
        with pytest.raises(ValueError, match="at least one voxel"):
            volumetric_graph_cut(scene.cameras, images, hull, GraphCutOptions(offset=1e-4))
        empty = ibmgpu.Volume(hull.grid, np.zeros(hull.grid.shape, bool))
        with pytest.raises(ValueError, match="hull is empty"):
            volumetric_graph_cut(scene.cameras, images, empty, GraphCutOptions(offset=0.2))
        ibmgpu.set_memory_budget(24 * 160 * 120 * 4 + 1000)  # the images fit, the energy arrays do not
        try:
            with pytest.raises(ibmgpu.MemoryBudgetError, match="graph-cut energy arrays"):
                volumetric_graph_cut(scene.cameras, images, hull, GraphCutOptions(offset=0.2))
        finally:
            ibmgpu.set_memory_budget(None)


@pytest.mark.parametrize("name", ["dinoSparseRing", "templeSparseRing"])
def test_real_rings_give_closed_surfaces_inside_the_hull(shared_data, name):
    from ibmgpu.mesh import render_mask
    from ibmgpu.silhouettes import threshold_silhouette

    scene = ibmgpu.load_scene(shared_data / name)
    images = list(scene.images)
    masks = [threshold_silhouette(image) for image in images]
    lo, hi = ibmgpu.silhouette_box(scene.cameras, masks, margin=0.05)
    hull = visual_hull(scene.cameras, masks, ibmgpu.VoxelGrid.from_bbox(lo, hi, 64))
    # the old fixed defaults, given: a quarter of the hull's deepest voxel, lambda 50 (tests/test_graphcut_defaults.py
    # has the data-driven ones)
    offset = max(0.25 * float(inside_distance(hull.occupancy).max()), 1.0) * hull.grid.voxel_size
    result = volumetric_graph_cut(scene.cameras, images, hull, GraphCutOptions(offset=offset, balloon=50))
    mesh = result.volume.to_mesh()
    share = result.volume.n_occupied / hull.n_occupied
    print(
        f"{name}: cut keeps {share:.3f} of the hull's {hull.n_occupied} voxels (inner surface {result.offset:.4g} "
        f"deep), {len(mesh.faces)} faces, {sum(result.timings.values()):.2f} s"
    )
    assert result.flow == pytest.approx(result.cut_value, rel=1e-9)
    assert not np.any(result.volume.occupancy & ~hull.occupancy)
    assert mesh.is_watertight
    # the truth: the cut still reaches every face of the published tight box. A minimal surface cuts off thin
    # parts that lie wholly inside the band (the dino's +z tip, <= 2 voxels thick: 4.55 voxels lost there,
    # 0.55 for the hull), so the bound is 5 voxels; the temple's faces are all within 0.2 voxel
    cut_lo, cut_hi = result.volume.occupied_bbox()
    true_lo, true_hi = (np.array(corner) for corner in BOXES[name])
    overshoot = np.concatenate([true_lo - cut_lo, cut_hi - true_hi]) / hull.grid.voxel_size
    # and its outline is the photographs' silhouettes (the README's recipe): median IoU of the rendered cut with
    # them >= 0.8 (measured dino 0.91, temple 0.86; the hull reaches >= 0.95, test_visual_hull)
    ious = []
    for camera, mask in zip(scene.cameras, masks, strict=True):
        rendered = render_mask(mesh, camera)
        ious.append((rendered & mask).sum() / (rendered | mask).sum())
    print(
        f"{name}: overshoot of the tight box {np.round(overshoot, 2)} voxels; silhouette IoU median "
        f"{np.median(ious):.3f}, lowest {np.min(ious):.3f}"
    )
    assert np.all(overshoot >= -5.0) and np.median(ious) >= 0.8


def test_views_too_far_apart_for_the_pair_angle_are_refused():
    """An 8-view ring (45 degrees apart) pairs no views at the default 40-degree pair angle: no band voxel gets a
    score and the cut would be balloon against area alone, so it is refused, naming the option."""
    from ibmgpu.errors import InputError
    from ibmgpu.synthetic import make_scene

    scene = make_scene("dented_box", 8, width=48, height=36)
    hull = visual_hull(scene.cameras, scene.masks, scene.grid(24))
    with pytest.raises(InputError, match=r"too far apart for the pair angle.*about 4\d degrees.*raise --pair-angle"):
        volumetric_graph_cut(scene.cameras, scene.images, hull, GraphCutOptions(), backend="numpy")
    result = volumetric_graph_cut(scene.cameras, scene.images, hull, GraphCutOptions(max_pair_angle_deg=60))
    assert 0 < result.volume.n_occupied <= hull.n_occupied


@pytest.mark.parametrize("sigma", [1e200, 101.0, float("inf")])
def test_sigma_has_an_upper_bound(sigma):
    from ibmgpu.errors import InputError

    with pytest.raises(InputError, match=r"sigma must be"):
        GraphCutOptions(sigma=sigma).validate()
