"""Visual hull edge cases: empty, full and degenerate inputs give the same answer or the same InputError in the dense
and the octree hull, under the point and the conservative rule, with outside="keep" and "carve", on every backend.

Each case runs on NumPy and on the accelerated backend of the ``backend_device`` fixture (tests/conftest.py).
"""

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

import ibmgpu
from ibmgpu.camera import Camera, look_at
from ibmgpu.synthetic import make_scene

MODES = [
    (octree, conservative, outside)
    for octree in (False, True)
    for conservative in (False, True)
    for outside in ("keep", "carve")
]
EMPTY = "the visual hull is empty"


@dataclass
class Case:
    """Inputs of one hull call and what every mode must give: ``expected(conservative, outside)`` is the occupancy
    or the regular expression of the InputError."""

    cameras: list[Camera]
    masks: np.ndarray
    grid: ibmgpu.VoxelGrid
    expected: Callable[[bool, str], np.ndarray | str]
    options: dict = field(default_factory=dict)


def dense_numpy(cameras, masks, grid, conservative, outside, **options) -> np.ndarray:
    return ibmgpu.visual_hull(
        cameras, masks, grid, backend="numpy", conservative=conservative, outside=outside, **options
    ).occupancy


def blind_camera(camera: Camera) -> Camera:
    """A camera at ``camera``'s centre looking away from the scene (which sits at the origin)."""
    R, t = look_at(camera.center, 2 * camera.center)
    return Camera(camera.K, R, t, width=camera.width, height=camera.height)


@pytest.fixture(scope="module")
def cases() -> dict[str, Case]:
    scene = make_scene("sphere", 6, width=48, height=36)  # radius 0.5 at the origin, about 8 pixels across
    cameras, masks = scene.cameras, scene.masks
    grid = scene.grid(16)

    def full(shape):
        return lambda conservative, outside: np.ones(shape, bool)

    def error(message):
        return lambda conservative, outside: message

    speck = masks.copy()
    speck[0] = False
    speck[0][0, 0] = True  # nothing in the box projects there: every voxel is carved
    empty_mask, full_mask = masks.copy(), masks.copy()
    empty_mask[1], full_mask[1] = False, True

    line = ibmgpu.VoxelGrid((-0.025, -0.025, -0.8), 0.05, (1, 1, 32))  # shape (1, 1, N): octree cells overhang it

    def line_hull(conservative, outside):
        hull = dense_numpy(cameras, masks, line, conservative, outside)
        z = line.index_to_world(np.argwhere(np.ones(line.shape, bool)))[:, 2]
        assert hull.reshape(-1)[np.abs(z) < 0.4].all() and not hull.reshape(-1)[np.abs(z) > 0.75].any()
        return hull

    blob = np.zeros_like(masks[0])
    blob[10:26, 14:34] = True
    with_blind = [*cameras, blind_camera(cameras[0])]
    blind_masks = np.concatenate([masks, blob[None]])

    def blind_view(conservative, outside):  # the blind view says nothing, or carves everything
        return dense_numpy(cameras, masks, grid, conservative, outside) if outside == "keep" else EMPTY

    def seen_by_six(conservative, outside):  # min_views = the views that see the box: the blind view adds nothing
        return dense_numpy(cameras, masks, grid, conservative, outside, min_views=6) if outside == "keep" else EMPTY

    return {
        "box inside the silhouettes": Case(
            cameras, masks, ibmgpu.VoxelGrid.from_bbox((-0.12,) * 3, (0.12,) * 3, 16), full((16, 16, 16))
        ),
        "box outside the silhouettes": Case(
            cameras, masks, ibmgpu.VoxelGrid.from_bbox((0.85, 0.85, -0.05), (0.95, 0.95, 0.05), 16), error(EMPTY)
        ),
        "everything carved": Case(cameras, speck, grid, error(EMPTY)),
        "one voxel inside": Case(cameras, masks, ibmgpu.VoxelGrid((-0.05,) * 3, 0.1, (1, 1, 1)), full((1, 1, 1))),
        "one voxel outside": Case(cameras, masks, ibmgpu.VoxelGrid((0.85, 0.85, -0.05), 0.1, (1, 1, 1)), error(EMPTY)),
        "grid (1, 1, N)": Case(cameras, masks, line, line_hull),
        "mask all empty": Case(cameras, empty_mask, grid, error("mask 1 is empty")),
        "mask all object": Case(cameras, full_mask, grid, error("mask 1 is all object")),
        "a view sees nothing of the box": Case(with_blind, blind_masks, grid, blind_view),
        "min_views = views that see the box": Case(with_blind, blind_masks, grid, seen_by_six, {"min_views": 6}),
        "min_views > views that see the box": Case(with_blind, blind_masks, grid, error(EMPTY), {"min_views": 7}),
    }


def hull_or_error(case: Case, backend: str, device: str, octree: bool, conservative: bool, outside: str):
    """The occupancy, or the InputError's message."""
    try:
        return ibmgpu.visual_hull(
            case.cameras,
            case.masks,
            case.grid,
            backend=backend,
            device=device,
            octree=octree,
            conservative=conservative,
            outside=outside,
            **case.options,
        ).occupancy
    except ibmgpu.InputError as error:
        return str(error)


CASE_NAMES = [
    "box inside the silhouettes",
    "box outside the silhouettes",
    "everything carved",
    "one voxel inside",
    "one voxel outside",
    "grid (1, 1, N)",
    "mask all empty",
    "mask all object",
    "a view sees nothing of the box",
    "min_views = views that see the box",
    "min_views > views that see the box",
]


@pytest.mark.parametrize("name", CASE_NAMES)
def test_dense_and_octree_agree_on_every_backend(backend_device, cases, name):
    case = cases[name]
    for backend, device in (("numpy", "cpu"), backend_device):
        for octree, conservative, outside in MODES:
            what = f"{name}: {backend} on {device}, {'octree' if octree else 'dense'}, " + (
                f"{'conservative' if conservative else 'point'}, outside={outside}"
            )
            expected = case.expected(conservative, outside)
            result = hull_or_error(case, backend, device, octree, conservative, outside)
            if isinstance(expected, str):
                assert isinstance(result, str), f"{what}: expected the error '{expected}', got {result.sum()} voxels"
                assert expected in result, f"{what}: expected the error '{expected}', got '{result}'"
            else:
                assert not isinstance(result, str), f"{what}: unexpected error '{result}'"
                differ = int(np.count_nonzero(result != expected))
                assert differ == 0, f"{what}: {differ} of {expected.size} voxels differ from the truth"


def test_octree_of_a_box_inside_stops_at_the_top_level(cases):
    """A box wholly inside: the top level finds every cell inside, nothing is subdivided or tested voxel by voxel."""
    case = cases["box inside the silhouettes"]
    octree = ibmgpu.visual_hull_octree(case.cameras, case.masks, case.grid, backend="numpy")
    assert octree.cells_tested == [64] and len(octree.voxels) == 0
    assert octree.n_occupied == case.grid.n_voxels and octree.to_dense().all()


@pytest.mark.parametrize("octree", [False, True], ids=["dense", "octree"])
def test_hull_refuses_a_missing_grid_cameras_or_masks(cases, octree):
    case = cases["box inside the silhouettes"]
    for arguments, message in (
        ((case.cameras, case.masks, None), "grid must be an ibmgpu.VoxelGrid, e.g. VoxelGrid.from_bbox"),
        ((case.cameras, case.masks, ibmgpu.Volume(case.grid, np.ones(case.grid.shape, bool))), "grid=volume.grid"),
        ((None, case.masks, case.grid), "the visual hull needs a sequence of ibmgpu.Camera, got NoneType"),
        ((case.cameras, None, case.grid), "masks must be a sequence of one array per camera, got NoneType"),
    ):
        with pytest.raises(ibmgpu.InputError, match=message):
            ibmgpu.visual_hull(*arguments, backend="numpy", octree=octree)


def test_the_other_entry_points_refuse_a_missing_grid(cases):
    case = cases["box inside the silhouettes"]
    images = np.zeros((len(case.cameras), *case.masks.shape[1:], 3), np.uint8)
    with pytest.raises(ibmgpu.InputError, match="grid must be an ibmgpu.VoxelGrid"):
        ibmgpu.voxel_coloring(case.cameras, images, None, backend="numpy")
    with pytest.raises(ibmgpu.InputError, match="grid must be an ibmgpu.VoxelGrid"):
        ibmgpu.space_carving(case.cameras, images, None, backend="numpy")
    with pytest.raises(ibmgpu.InputError, match="space carving needs a sequence of ibmgpu.Camera"):
        ibmgpu.space_carving(None, images, case.grid, backend="numpy")
    with pytest.raises(ibmgpu.InputError, match="hull must be an ibmgpu.Volume"):
        ibmgpu.volumetric_graph_cut(case.cameras, images, case.grid, ibmgpu.GraphCutOptions(), backend="numpy")
    hull = ibmgpu.Volume(case.grid, np.ones(case.grid.shape, bool))
    with pytest.raises(ibmgpu.InputError, match="options must be an ibmgpu.GraphCutOptions, got NoneType"):
        ibmgpu.volumetric_graph_cut(case.cameras, images, hull, None, backend="numpy")
    with pytest.raises(ibmgpu.InputError, match="project_points needs a sequence of ibmgpu.Camera"):
        ibmgpu.project_points(None, np.zeros((2, 3)), backend="numpy")
    with pytest.raises(ibmgpu.InputError, match=r"points must be an \(N, 3\) array of numbers"):
        ibmgpu.project_points(case.cameras, [["a", "b", "c"]], backend="numpy")
