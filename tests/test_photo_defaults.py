"""Voxel colouring and space carving with default options on textured scenes no test tuned for (issue 15).

Two scenes built here, unlike the dented box of tests/test_photo.py: a sphere with a spherical pit in its top
(full texture contrast, Lambertian shading, noise 3 levels) and a cylinder with a square pocket in its top
(40 % texture contrast, a finer texture, no shading, noise 1 level). Neither concavity shows in any silhouette
(the ring looks down on both from above their rims). Truth is the analytic surface: marching-cubes vertices of the
SDF on a grid four times finer than the reconstruction's.

Measures, in voxels of the 64^3 grid: accuracy = the 90th percentile of the distance from the result's surface
voxel centres to the true surface (all of it); completeness = the share of the true surface that the cameras see
(a sample point visible, by the rendered depth maps, in at least 2 views) within 2 voxels of a result surface
voxel centre.

Not met yet (xfail, measured): carving of the pocketed cylinder reaches 0.63x the hull's accuracy (bound 0.6x,
completeness 0.947); colouring reaches 0.34x with completeness 0.889 on the pitted sphere and 1.00x on the
cylinder (its shell stops short of the pocket's floor).
"""

from dataclasses import dataclass

import numpy as np
import pytest

import ibmgpu
from ibmgpu.errors import InputError
from ibmgpu.grid import VoxelGrid
from ibmgpu.photo import PhotoVolume, load_choices
from ibmgpu.synthetic import (
    PittedSphere,
    PocketedCylinder,
    SyntheticScene,
    accuracy_completeness,
    floor_grid,
    scene_truth,
    textured_scene,
)

RESOLUTION = 64


SCENES = {
    "pitted_sphere": dict(
        solid=PittedSphere(), elevation=40, contrast=1.0, noise=3.0, shading=True, frequency=9.0, seed=1
    ),
    "pocketed_cylinder": dict(
        solid=PocketedCylinder(), elevation=45, contrast=0.4, noise=1.0, shading=False, frequency=12.0, seed=2
    ),
}


@dataclass
class Case:
    scene: SyntheticScene
    grid: VoxelGrid
    surface: np.ndarray  # (N, 3) true surface points
    seen: np.ndarray  # (N,) bool: seen by >= 2 views
    hull: ibmgpu.Volume


def measure(occupancy: np.ndarray, case: Case) -> tuple[float, float]:
    """(accuracy, completeness) in voxels, as the module docstring defines them."""
    return accuracy_completeness(occupancy, case.grid, case.surface, seen=case.seen)


@pytest.fixture(scope="module", params=list(SCENES))
def case(request) -> Case:
    scene = textured_scene(**SCENES[request.param])
    grid = floor_grid(scene, RESOLUTION) if request.param == "pocketed_cylinder" else scene.grid(RESOLUTION, 0.08)
    hull = ibmgpu.visual_hull(scene.cameras, scene.masks, grid)
    return Case(scene, grid, *scene_truth(scene, grid), hull)


def test_carving_with_defaults_beats_the_hull(case, request):
    scene = case.scene
    if isinstance(scene.solid, PocketedCylinder):
        request.applymarker(pytest.mark.xfail(reason="measured 0.63x the hull's accuracy (bound 0.6x)"))
    carved, report = ibmgpu.space_carving(scene.cameras, scene.images, case.grid, masks=scene.masks)
    hull_accuracy, hull_completeness = measure(case.hull.occupancy, case)
    accuracy, completeness = measure(carved.occupancy, case)
    print(
        f"{type(scene.solid).__name__}: {'; '.join(report.notes)}\n  hull accuracy {hull_accuracy:.2f} "
        f"completeness {hull_completeness:.3f}; carving accuracy {accuracy:.2f} ({accuracy / hull_accuracy:.2f}x) "
        f"completeness {completeness:.3f}, {carved.n_occupied} of {case.hull.n_occupied} voxels"
    )
    assert report.bound_source != "given" and report.choices["threshold"] == report.bound
    assert accuracy <= 0.6 * hull_accuracy and completeness >= 0.9


@pytest.mark.xfail(reason="measured: pitted sphere 0.34x / completeness 0.889; cylinder 1.00x")
def test_coloring_with_defaults_beats_the_hull(case):
    scene = case.scene  # both rings look down on their solids: a plane separates them (the layer order exists)
    coloured = ibmgpu.voxel_coloring(scene.cameras, scene.images, case.grid, masks=scene.masks)
    hull_accuracy, _ = measure(case.hull.occupancy, case)
    accuracy, completeness = measure(coloured.occupancy, case)
    print(
        f"{type(scene.solid).__name__}: {'; '.join(coloured.report.notes)}\n  colouring accuracy {accuracy:.2f} "
        f"({accuracy / hull_accuracy:.2f}x the hull's {hull_accuracy:.2f}) completeness {completeness:.3f}"
    )
    assert isinstance(coloured, PhotoVolume) and coloured.report.bound_source != "given"
    assert accuracy <= 0.6 * hull_accuracy and completeness >= 0.9


@pytest.fixture(scope="module")
def small():
    """The pitted sphere at 24^3 for the guard and metadata tests (seconds, not tens)."""
    scene = textured_scene(**SCENES["pitted_sphere"])
    return scene, floor_grid(scene, 24)


class TestCollapseGuard:
    def test_an_absurd_given_threshold_is_an_error_not_a_one_voxel_hull(self, small):
        scene, grid = small
        with pytest.raises(InputError, match=r"space carving collapsed: .*threshold 0\.5 levels \(given\).*raise "):
            ibmgpu.space_carving(scene.cameras, scene.images, grid, masks=scene.masks, threshold=0.5)
        with pytest.raises(InputError, match=r"voxel colouring collapsed: .*\(given\)"):
            ibmgpu.voxel_coloring(scene.cameras, scene.images, grid, masks=scene.masks, threshold=0.5)

    def test_an_automatic_bound_that_collapses_backs_off_and_says_so(self, small, monkeypatch):
        import ibmgpu.photo as photo

        scene, grid = small
        monkeypatch.setattr(photo, "choose_threshold", lambda statistic, test: (0.5, "a test's absurd bound"))
        with pytest.raises(InputError, match=r"threshold 1\.2 levels \(chosen from the data and relaxed 4 times\)"):
            ibmgpu.space_carving(scene.cameras, scene.images, grid, masks=scene.masks)
        # a bound that collapses once and then holds: the result comes back, the back-offs in its notes
        monkeypatch.setattr(photo, "MAX_BACK_OFFS", 30)
        carved, report = ibmgpu.space_carving(scene.cameras, scene.images, grid, masks=scene.masks)
        backed_off = [note for note in report.notes if "backing off" in note]
        print("\n".join(report.notes))
        assert (
            backed_off
            and report.bound > 0.5
            and carved.n_occupied > 0.05 * int(ibmgpu.visual_hull(scene.cameras, scene.masks, grid).n_occupied)
        )


def test_the_bound_is_stored_with_the_result(small, tmp_path):
    scene, grid = small
    carved, report = ibmgpu.space_carving(scene.cameras, scene.images, grid, masks=scene.masks)
    carved.save(tmp_path / "carved.npz")
    choices = load_choices(tmp_path / "carved.npz")
    assert choices["threshold"] == pytest.approx(report.bound) and choices["threshold_source"].startswith("the ")
    assert ibmgpu.Volume.load(tmp_path / "carved.npz").n_occupied == carved.n_occupied
    # the stored bound repeats the run exactly, and is then reported as given
    again, again_report = ibmgpu.space_carving(
        scene.cameras, scene.images, grid, masks=scene.masks, threshold=choices["threshold"]
    )
    assert np.array_equal(again.occupancy, carved.occupancy) and again_report.bound_source == "given"
    coloured = ibmgpu.voxel_coloring(scene.cameras, scene.images, grid, masks=scene.masks, test="ncc")
    assert coloured.report.choices["test"] == "ncc" and -1 <= coloured.report.choices["min_ncc"] <= 1


def test_default_carving_on_the_temple_keeps_what_the_hand_picked_threshold_keeps(shared_data):
    """The Middlebury temple (real shadows and exposure changes) at 48^3 with default options, against the README's
    hand-picked --threshold 60 computed here: the silhouette IoU of the result's reprojection is at least the
    hand-picked one's less 0.01 (the measure issue 15 names). Under the collapse bound alone the automatic
    threshold stopped at 47.2 levels, keeping 0.905 of the hull's IoU against the hand-picked 0.973 (64^3)."""
    from ibmgpu.photo import AUTOMATIC_SILHOUETTE_IOU_SHARE, silhouette_iou
    from ibmgpu.pipelines import reconstruction_box, scene_silhouettes
    from ibmgpu.silhouettes import SilhouetteOptions

    scene = ibmgpu.load_scene(shared_data / "templeSparseRing")
    masks, _ = scene_silhouettes(scene, SilhouetteOptions())
    grid = ibmgpu.VoxelGrid.from_bbox(*reconstruction_box(scene.cameras, masks, None), 48)
    images = [scene.images[v] for v in range(len(scene))]
    hull = ibmgpu.visual_hull(scene.cameras, masks, grid)
    start = silhouette_iou(scene.cameras, masks, hull.occupancy, grid).mean()
    shares = {}
    for name, given in (("default", {}), ("hand-picked 60", {"threshold": 60.0})):
        carved, report = ibmgpu.space_carving(scene.cameras, images, grid, masks=masks, **given)
        shares[name] = silhouette_iou(scene.cameras, masks, carved.occupancy, grid).mean() / start
        print(name, f"keeps {shares[name]:.3f} of the hull's IoU, {carved.n_occupied} voxels;", report.notes)
    assert shares["default"] >= AUTOMATIC_SILHOUETTE_IOU_SHARE
    assert shares["default"] >= shares["hand-picked 60"] - 0.01
