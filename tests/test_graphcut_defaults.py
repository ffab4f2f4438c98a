"""The volumetric graph cut with default options on textured scenes no test tuned for (issue 15, point 3): the band
depth and the balloon come from the photo-consistency profile along the hull's inward normals
(:func:`ibmgpu.graphcut.choose_band`).

Two scenes built here, unlike the dented box of tests/test_graphcut.py and the solids of tests/test_photo_defaults.py:
a thick disc with a spherical dimple in its top and its bottom, and a block with rounded edges and a conical crater
in its top. Both concavities are deeper than a quarter of the hull's depth (the old fixed band: dimples 0.59 of the
deepest voxel's depth, the crater 0.77), and none shows in a silhouette (each lies inside its face's rim). Two rings
of 16 views (128 x 96, above at 50 degrees and below at -40), texture frequency 30, shading, noise 2 levels; masks
given; 64^3 grids.

Measures against the analytic truth (marching-cubes vertices of the SDF on a grid four times finer), in voxels:
accuracy = the 90th percentile of the distance from the result's surface voxel centres to the true surface;
completeness = the share of the true surface within 2 voxels of a result surface voxel centre (the rings see all
of it). The truth's own voxelisation scores accuracy 0.8-1.0 by this measure.

Not met yet (xfail, measured): the cratered block reaches 0.56x the hull's accuracy (cut 1.72, hull 3.05 voxels;
bound 0.5x) with completeness 0.944 (bound 0.95): its flat faces settle one voxel layer outside the truth's and
the crater's apex is a small target.
"""

import functools

import numpy as np
import pytest

import ibmgpu
from ibmgpu.graphcut import GraphCutOptions, inside_distance, load_choices, volumetric_graph_cut
from ibmgpu.grid import VoxelGrid
from ibmgpu.synthetic import CrateredBlock, DimpledDisc, accuracy_completeness, analytic_surface, two_ring_scene

RESOLUTION = 64

SOLIDS = {"dimpled_disc": DimpledDisc(), "cratered_block": CrateredBlock()}


def measure(occupancy: np.ndarray, grid: VoxelGrid, truth: np.ndarray) -> tuple[float, float]:
    """(accuracy, completeness) in voxels, as the module docstring defines them."""
    return accuracy_completeness(occupancy, grid, truth)


@functools.cache
def build_case(name: str):
    """(name, scene, hull, true surface points) of one of :data:`SOLIDS`, built once per session."""
    solid = SOLIDS[name]
    scene = two_ring_scene(solid, seed=len(name))
    grid = scene.grid(RESOLUTION, 0.08)
    hull = ibmgpu.visual_hull(scene.cameras, scene.masks, grid)
    return name, scene, hull, analytic_surface(solid, grid)


@pytest.fixture(scope="module", params=list(SOLIDS))
def case(request):
    return build_case(request.param)


def test_the_concavity_is_deeper_than_the_old_band_and_no_silhouette_shows_it(case):
    name, scene, hull, truth = case
    grid = hull.grid
    concavity = hull.occupancy & ~scene.solid.occupancy(grid)  # hull voxels outside the solid
    deepest = float(inside_distance(hull.occupancy).max())
    depth = float(inside_distance(hull.occupancy)[concavity].max())
    print(f"{name}: concavity {depth:.1f} voxels below the hull, deepest voxel {deepest:.1f}")
    assert depth > 0.25 * deepest + 2


def test_graph_cut_with_defaults_beats_the_hull(case, request):
    name, scene, hull, truth = case
    if name == "cratered_block":
        request.applymarker(
            pytest.mark.xfail(reason="measured 0.56x the hull's accuracy (1.72 vs 3.05 voxels), completeness 0.944")
        )
    lines: list[str] = []
    result = volumetric_graph_cut(scene.cameras, list(scene.images), hull, GraphCutOptions(), log=lines.append)
    hull_accuracy, hull_completeness = measure(hull.occupancy, hull.grid, truth)
    accuracy, completeness = measure(result.volume.occupancy, hull.grid, truth)
    print(
        f"{name}: " + "\n  ".join(lines) + f"\n  hull accuracy {hull_accuracy:.2f} completeness "
        f"{hull_completeness:.3f}; cut accuracy {accuracy:.2f} ({accuracy / hull_accuracy:.2f}x) completeness "
        f"{completeness:.3f}, {result.volume.n_occupied} of {hull.n_occupied} voxels"
    )
    assert lines[0].startswith("band depth ") and "from the 99% quantile" in lines[0]
    assert result.choices["offset_source"] != "given" and result.choices["balloon_source"] != "given"
    assert not any(line.startswith("warning:") for line in lines)
    assert accuracy <= 0.5 * hull_accuracy and completeness >= 0.95


def test_the_choices_are_stored_and_repeat_the_run(tmp_path):
    """On a 32^3 grid of the dimpled disc (seconds): the chosen offset and balloon go into the .npz, a run with
    them given repeats the cut exactly and says they were given; a given offset or balloon wins."""
    scene = two_ring_scene(DimpledDisc(), seed=3)
    hull = ibmgpu.visual_hull(scene.cameras, scene.masks, scene.grid(32, 0.08))
    images = list(scene.images)
    result = volumetric_graph_cut(scene.cameras, images, hull, GraphCutOptions())
    result.volume.save(tmp_path / "cut.npz")
    choices = load_choices(tmp_path / "cut.npz")
    assert choices["offset"] == pytest.approx(result.offset) and choices["offset_source"].startswith("the 99%")
    assert choices["notes"] == result.notes and choices["notes"][0].startswith("band depth ")
    assert ibmgpu.Volume.load(tmp_path / "cut.npz").n_occupied == result.volume.n_occupied
    again = volumetric_graph_cut(
        scene.cameras, images, hull, GraphCutOptions(offset=choices["offset"], balloon=choices["balloon"])
    )
    assert np.array_equal(again.volume.occupancy, result.volume.occupancy)
    assert again.choices["offset_source"] == "given" and again.choices["balloon_source"] == "given"
    mixed = volumetric_graph_cut(scene.cameras, images, hull, GraphCutOptions(balloon=7.0))
    assert mixed.choices["balloon"] == 7.0 and mixed.choices["offset"] == pytest.approx(result.offset)


def test_a_cut_that_returns_the_hull_says_so():
    _, scene, hull, _ = build_case("dimpled_disc")
    lines: list[str] = []
    result = volumetric_graph_cut(
        scene.cameras, list(scene.images), hull, GraphCutOptions(balloon=1e5), log=lines.append
    )
    assert np.array_equal(result.volume.occupancy, hull.occupancy)
    assert lines[-1].startswith("warning: the graph cut returned the visual hull unchanged")


@pytest.mark.parametrize("name", ["templeSparseRing", "dinoSparseRing"])
def test_default_cut_keeps_what_the_silhouettes_show_on_the_rings(shared_data, name):
    """The Middlebury rings at 48^3 with default options: the cut's projections match the hull's (median IoU over
    the views at least the collapse guard's bound). Without the guard the temple's band reaches its core and the
    cut keeps 0.67 of the hull's projections; its old fixed defaults (a quarter of the depth, lambda 50) 0.90."""
    from ibmgpu.graphcut import MIN_PROJECTION_IOU
    from ibmgpu.photo import projected_masks
    from ibmgpu.pipelines import scene_graphcut, scene_hull
    from ibmgpu.silhouettes import SilhouetteOptions

    run = scene_hull(ibmgpu.load_scene(shared_data / name), resolution=48, silhouettes=SilhouetteOptions())
    result = scene_graphcut(run, GraphCutOptions())
    hull, cut = run.volume, result.volume
    sizes = [run.scene.images[v].shape[:2] for v in range(len(run.scene))]
    ious = []
    for ours, theirs in zip(
        projected_masks(run.scene.cameras, cut.occupancy, hull.grid, sizes),
        projected_masks(run.scene.cameras, hull.occupancy, hull.grid, sizes),
        strict=True,
    ):
        ious.append(np.count_nonzero(ours & theirs) / np.count_nonzero(ours | theirs))
    print(name, f"median IoU {np.median(ious):.3f}", result.notes)
    assert np.median(ious) >= MIN_PROJECTION_IOU
    assert cut.n_occupied < hull.n_occupied  # it carved something: not the hull unchanged
    assert result.choices["projection_iou"] == pytest.approx(np.median(ious), abs=1e-4)
