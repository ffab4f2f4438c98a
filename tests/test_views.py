"""ibmgpu.views: the one host layer that checks and stacks cameras, masks and images for every family."""

import importlib

import numpy as np
import pytest

import ibmgpu
from ibmgpu import views
from ibmgpu.io.images import to_grey
from ibmgpu.synthetic import make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene("sphere", 4, width=32, height=24)


class TestCameras:
    def test_a_list_comes_back(self, scene):
        assert views.check_cameras(tuple(scene.cameras), "x") == list(scene.cameras)

    @pytest.mark.parametrize(
        ("cameras", "message"),
        [
            (None, "the hull needs a sequence of ibmgpu.Camera, got NoneType"),
            ([], "the hull needs at least one view"),
            ([np.eye(3, 4)], "camera 0 is a ndarray, not an ibmgpu.Camera"),
        ],
    )
    def test_bad_cameras(self, cameras, message):
        with pytest.raises(ibmgpu.InputError, match=message):
            views.check_cameras(cameras, "the hull")

    def test_one_camera_and_unsized_cameras(self, scene):
        with pytest.raises(ibmgpu.InputError, match=r"got one Camera: pass \[camera\]"):
            views.check_cameras(scene.cameras[0], "the hull")
        unsized = [ibmgpu.Camera(c.K, c.R, c.t) for c in scene.cameras]
        with pytest.raises(ibmgpu.InputError, match="camera 0 has no image size: the hull needs it"):
            views.check_cameras(unsized, "the hull")
        assert len(views.check_cameras(unsized, "projection", sized=False)) == 4

    def test_one_image_size(self, scene):
        cameras = [*scene.cameras[:3], scene.cameras[3].with_image_size(16, 12)]
        with pytest.raises(ibmgpu.InputError, match=r"the hull needs one image size for all views, got \[\(16, 12\)"):
            views.common_image_size(cameras, "the hull")


class TestSilhouettes:
    def test_stack(self, scene):
        masks = [m.astype(np.float32) * 7 for m in scene.masks]  # any non-zero number is object
        stack = views.stack_silhouettes(scene.cameras, masks)
        assert stack.dtype == np.uint8 and stack.shape == (4, 24, 32)
        np.testing.assert_array_equal(stack, scene.masks)

    def test_bad_masks(self, scene):
        with pytest.raises(ibmgpu.InputError, match="masks must be a sequence of one array per camera, got NoneType"):
            views.stack_silhouettes(scene.cameras, None)
        with pytest.raises(ibmgpu.InputError, match="4 cameras but 3 masks"):
            views.stack_silhouettes(scene.cameras, scene.masks[:3])
        strings = [np.full((24, 32), "x")] * 4
        with pytest.raises(ibmgpu.InputError, match="mask 0 is <U1: masks are bool or numbers"):
            views.stack_silhouettes(scene.cameras, strings)
        masks = scene.masks.copy()
        masks[3] = False
        with pytest.raises(ibmgpu.InputError, match="mask 3 is empty"):
            views.stack_silhouettes(scene.cameras, masks)


class TestImages:
    def test_stack_and_errors(self, scene):
        stack = views.stack_images(scene.cameras, list(scene.images))
        np.testing.assert_array_equal(stack, scene.images)
        with pytest.raises(ibmgpu.InputError, match="4 cameras but 2 images"):
            views.stack_images(scene.cameras, scene.images[:2])
        with pytest.raises(ibmgpu.InputError, match="images must be a sequence of one array per camera, got str"):
            views.check_per_view("images/", "images", 4)
        grey = [image[:, :, 0] for image in scene.images]
        with pytest.raises(ibmgpu.InputError, match=r"image 0 is uint8 \(24, 32\); its camera needs \(24, 32, 3\)"):
            views.stack_images(scene.cameras, grey, what="the graph cut")
        # float images (e.g. float TIFFs) are named by view, with the fix
        floats = [image.astype(np.float32) for image in scene.images]
        with pytest.raises(ibmgpu.InputError, match=r"image 0 is float32 \(24, 32, 3\): the graph cut takes 8-bit"):
            views.stack_images(scene.cameras, floats, what="the graph cut")

    def test_grey_image(self, scene):
        camera, image = scene.cameras[1], scene.images[1]
        np.testing.assert_array_equal(views.grey_image(camera, image, 1), to_grey(image))
        grey = image[:, :, 1]
        np.testing.assert_array_equal(views.grey_image(camera, grey, 1), grey.astype(np.float32))
        with pytest.raises(ibmgpu.InputError, match="image 1 is 31x24, its camera 32x24"):
            views.grey_image(camera, image[:, :-1], 1)
        # not 8-bit: refused like by stack_images (0..1 floats or 16 bits would silently rescale the costs)
        for other in (image.astype(np.float64) / 255, image.astype(np.uint16) * 256, np.full((24, 32), np.nan)):
            with pytest.raises(ibmgpu.InputError, match=f"image 1 is {other.dtype} .*takes 8-bit"):
                views.grey_image(camera, other, 1)
        with pytest.raises(ibmgpu.InputError, match=r"image 2 is uint8 \(24, 32, 4\)"):
            views.grey_image(camera, np.zeros((24, 32, 4), np.uint8), 2)


def test_index_projections_map_index_space_to_the_cameras(scene, rng):
    grid = ibmgpu.VoxelGrid((-0.6, -0.5, -0.4), 0.07, (17, 15, 12))
    Q = views.index_projections(scene.cameras, grid)
    ijk = rng.integers(0, grid.shape, size=(50, 3))
    for camera, q in zip(scene.cameras, Q, strict=True):
        through_index = np.c_[ijk + 0.5, np.ones(50)] @ q.T
        through_world = np.c_[grid.index_to_world(ijk), np.ones(50)] @ camera.P.T
        np.testing.assert_allclose(through_index, through_world, rtol=1e-12, atol=1e-12)


def test_box_corners():
    corners = views.box_corners((0, 1, 2), (3, 4, 5))
    assert corners.shape == (8, 3)
    assert {tuple(c) for c in corners} == {(x, y, z) for x in (0, 3) for y in (1, 4) for z in (2, 5)}
    np.testing.assert_array_equal(corners[[0, 1, 7]], [[0, 1, 2], [0, 1, 5], [3, 4, 5]])


def test_check_box_is_seen(scene):
    views.check_box_is_seen(scene.cameras, scene.grid(8))
    with pytest.raises(ibmgpu.InputError, match="no camera sees the box"):
        views.check_box_is_seen(scene.cameras, ibmgpu.VoxelGrid.from_bbox((50, 50, 50), (51, 51, 51), 4))


def test_the_family_modules_keep_their_names():
    """Callers (tests, perf/) that import the helpers from the hull's module still find the same functions."""
    visual_hull = importlib.import_module("ibmgpu.visual_hull")  # ibmgpu.visual_hull is also the function
    assert visual_hull.index_projections is views.index_projections
    assert visual_hull.stack_silhouettes is views.stack_silhouettes
    assert visual_hull.check_box_is_seen is views.check_box_is_seen
