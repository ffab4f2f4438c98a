"""Hostile input to the public API: every bad argument is an InputError (a ValueError) of one line that names the
argument and the fix, never a TypeError, IndexError, AttributeError, cv2.error or LinAlgError, and never a silently
wrong result (an all-NaN depth map, a map fused with itself, a "photo hull" nothing judged).

Each case is a regression of the hostile-input probe: the call and the message it must give.
"""

import warnings

import numpy as np
import pytest

import ibmgpu
from ibmgpu.graphcut import GraphCutOptions
from ibmgpu.mesh import exposed_faces, occupancy_to_mesh, save_points
from ibmgpu.photo import ConsistencyOptions
from ibmgpu.silhouettes import (
    BackgroundModel,
    SilhouetteOptions,
    check_plausible,
    chroma_key,
    compute_silhouettes,
    threshold_silhouette,
)
from ibmgpu.stereo import (
    FusionOptions,
    PlaneSweepOptions,
    disparity_sweep,
    fuse_depth_maps,
    plane_sweep,
    rectified_cameras,
)
from ibmgpu.synthetic import make_scene
from ibmgpu.views import check_number, check_numbers


def refused(message: str, call, *args, **kwargs) -> str:
    """The InputError's text of ``call(*args, **kwargs)``, checked against ``message`` (a regex) and for one line;
    NumPy's RuntimeWarnings (a division by zero on the way) fail the test too."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with pytest.raises(ibmgpu.InputError, match=message) as caught:
            call(*args, **kwargs)
    text = str(caught.value)
    assert "\n" not in text, text
    return text


@pytest.fixture(scope="module")
def textured():
    """A textured sphere on a ring of 6 small views (the sweep finds depths on ~30 % of the reference)."""
    return make_scene(
        "sphere", 6, width=48, height=36, radius=3.0, elevation_deg=20, shading=False, texture_frequency=40.0
    )


@pytest.fixture(scope="module")
def depth_maps(textured):
    cameras, images = textured.cameras, list(textured.images)
    return [plane_sweep(cameras, images, ref=ref, depth_range=(2.4, 3.6), n_planes=32) for ref in (0, 1)]


@pytest.fixture(scope="module")
def dented():
    return make_scene("dented_box", 4, width=32, height=24)


class TestHelpers:
    @pytest.mark.parametrize(
        ("value", "bounds", "message"),
        [
            ("5", {"above": 0}, r"x must be a number > 0, got '5'"),
            (None, {}, r"x must be a number, got None"),
            (True, {"at_least": 0}, r"x must be a number >= 0, got True"),
            (float("nan"), {"at_least": 0, "below": 1}, r"x must be a finite number in \[0, 1\), got nan"),
            (2.5, {"whole": True}, r"x must be a whole number, got 2.5"),
            (-1, {"at_least": 0, "unit": "levels"}, r"x must be >= 0 levels, got -1"),
            ((1, 2), {}, r"x must be a number, got \(1, 2\)"),
        ],
    )
    def test_check_number_refuses(self, value, bounds, message):
        refused(message, check_number, value, "x", **bounds)

    def test_check_number_takes_numpy_scalars(self):
        assert check_number(np.int64(3), "x", whole=True) == 3
        assert check_number(np.float32(0.5), "x", above=0, below=1) == 0.5
        assert check_number(np.array(2.0), "x") == 2.0

    def test_check_numbers(self):
        assert check_numbers([1, np.float64(2)], "pair", 2, "two numbers") == (1.0, 2.0)
        for value in ("ab", (1, 2, 3), 1, ("a", "b"), (1, np.inf)):
            refused("pair must be two numbers", check_numbers, value, "pair", 2, "two numbers")


class TestPlaneSweep:
    RANGE = (2.4, 3.6)

    def sweep(self, scene, **arguments):
        arguments = {"ref": 0, "depth_range": self.RANGE, "n_planes": 16, **arguments}
        return plane_sweep(scene.cameras, list(scene.images), **arguments)

    def test_window_one_is_refused_for_ncc(self, textured):
        refused(r"window 1 is too small for cost sncc.*at least 3", self.sweep, textured, window=1)
        refused(r"window 1 is too small", PlaneSweepOptions(window=1).validate)
        assert np.isfinite(self.sweep(textured, window=1, cost="sssd").depth).any()  # one pixel is an SSD

    def test_a_sweep_that_matches_nothing_is_an_error(self, textured):
        """A depth range far behind the object: no pixel has a cost at any plane; not an empty "success"."""
        refused(r"no pixel of view 0 matched views \[1, 2, 3, 4, 5\].*depth range.*window", self.sweep, textured,
                depth_range=(100.0, 200.0))  # fmt: skip
        masks = [np.zeros((36, 48), bool)] * 6
        masks[0] = np.zeros((36, 48), bool)
        masks[0][:3, :3] = True  # the black corner: nothing to match there
        refused(r"no pixel inside view 0's mask matched", self.sweep, textured, masks=masks)
        masks[0] = np.zeros((36, 48), bool)
        refused(r"mask 0 \(the reference view's\) is empty", self.sweep, textured, masks=masks)

    @pytest.mark.parametrize(
        ("depth_range", "message"),
        [
            ((1e-300, 1e300), r"ratio far / near of .* over 1e\+06"),
            ((1e-3, 1e4), r"ratio far / near of 1e\+07"),
            ((1, 2, 3), r"depth_range must be \(near, far\)"),
            (("a", "b"), r"depth_range must be \(near, far\).*finite numbers"),
            ((np.nan, 2), r"depth_range must be \(near, far\)"),
            (5.0, r"depth_range must be \(near, far\)"),
            ((2, 1), r"0 < near < far"),
            ((-1, 1), r"0 < near < far"),
        ],
    )
    def test_insane_depth_ranges(self, textured, depth_range, message):
        refused(message, self.sweep, textured, depth_range=depth_range)

    def test_singular_homographies_are_input_errors(self, textured):
        """Planes at the camera centre (1e-300) map the reference's corners to one point: no LinAlgError."""
        refused(r"plane homographies of depths .* are singular", self.sweep, textured, depth_range=None,
                depths=np.array([1e-300, 2e-300]))  # fmt: skip
        refused(r"give depths= or depth_range=\(near, far\), not both", self.sweep, textured, depths=[2.5, 3.0])
        refused(r"depths must be an array of plane depths", self.sweep, textured, depth_range=None, depths={"a": 1})

    def test_one_pixel_images(self):
        cameras = rectified_cameras(1, 1)
        images = [np.zeros((1, 1), np.uint8)] * 2
        refused(r"the reference image 0 is 1x1: .* at least 2x2", plane_sweep, cameras, images, ref=0,
                depths=[1.0, 2.0], window=1, cost="sssd")  # fmt: skip

    @pytest.mark.parametrize(
        ("sources", "message"),
        [
            (1, r"sources must be a list of view indices, got 1 \(for one view: \[1\]\)"),
            ("12", r"sources must be a list of view indices"),
            ([0], r"the reference view 0 cannot be its own source"),
            ([0, 1], r"the reference view 0 cannot be its own source"),  # refused, not silently dropped
            ([], r"sources is empty: give at least one view other than the reference"),
            ([1, 9], r"source view 9 does not exist: the views are 0..5"),
            ([1.5], r"sources must be view indices \(integers\)"),
            ([True], r"sources must be view indices \(integers\)"),
            ([1, 1], r"sources must not repeat a view"),
        ],
    )
    def test_sources(self, textured, sources, message):
        refused(message, self.sweep, textured, sources=sources)

    @pytest.mark.parametrize("smoothness", [("a", "b"), (1, 2, 3), 1, (2.0, 1.0), (np.nan, 1.0), (-1, 1)])
    def test_smoothness(self, textured, smoothness):
        refused(r"smoothness must be None or \(p1, p2\), 0 <= p1 <= p2", self.sweep, textured, smoothness=smoothness)

    @pytest.mark.parametrize(
        ("options", "message"),
        [
            ({"n_planes": "16"}, r"n_planes must be a whole number >= 2, got '16'"),
            ({"n_planes": 16.0}, r"n_planes must be a whole number"),
            ({"cost": ["sncc"]}, r"cost must be one of sssd, ssad, sncc"),
            ({"windows": None}, r"windows must be one of"),
            ({"keep_volume": "no"}, r"keep_volume must be True or False, got 'no'"),
            ({"window": 5.0}, r"window must be an odd positive integer"),
            ({"windw": 5}, r"plane_sweep has no option 'windw'; its options are n_planes, cost, window"),
        ],
    )
    def test_options(self, textured, options, message):
        refused(message, self.sweep, textured, **options)

    def test_masks(self, textured):
        refused(r"6 cameras but 1 masks", self.sweep, textured, masks=[np.ones((36, 48))])
        refused(r"mask 0 has shape \(3, 3\) \(rows, columns\), but its image has \(36, 48\): 48x36 pixels",
                self.sweep, textured, masks=[np.ones((3, 3))] * 6)  # fmt: skip
        refused(r"mask 0 is <U1: masks are bool or numbers", self.sweep, textured, masks=[np.full((36, 48), "x")] * 6)
        refused(r"masks must be a sequence of one array per camera", self.sweep, textured, masks=5)

    def test_images_must_be_8_bit_like_every_other_pass(self, textured):
        images = list(textured.images)
        for converted in ([image.astype(np.uint16) * 256 for image in images], [image / 255.0 for image in images]):
            refused(r"image 0 is (uint16|float64) \(36, 48, 3\): the plane sweep takes 8-bit \(uint8\) images",
                    plane_sweep, textured.cameras, converted, ref=0, depth_range=self.RANGE, n_planes=16)  # fmt: skip
        grey = [image.max(axis=2) for image in images]  # 8-bit grey is taken
        assert np.isfinite(plane_sweep(textured.cameras, grey, ref=0, depth_range=self.RANGE, n_planes=16).depth).any()

    def test_ref(self, textured):
        for ref in (6, -1, True, 0.0, "0"):
            refused(r"ref must be a view index in 0..5", self.sweep, textured, ref=ref)


class TestFusion:
    def test_the_same_reference_twice_is_refused(self, textured, depth_maps):
        d0 = depth_maps[0]
        refused(r"depth maps 0 and 1 are both of reference view 0: a map agrees with itself", fuse_depth_maps,
                [d0, d0], list(textured.images), min_agree=1)  # fmt: skip

    def test_counts_and_types(self, textured, depth_maps):
        images = list(textured.images)
        refused(r"fusion needs the depth maps of at least 2 reference views, got 0", fuse_depth_maps, [], images)
        refused(r"fusion needs the depth maps of at least 2 reference views, got 1", fuse_depth_maps,
                depth_maps[:1], images, min_agree=1)  # fmt: skip
        refused(r"a depth map is of view 1 but there are 1 images: pass all the scene's images", fuse_depth_maps,
                depth_maps, images[:1], min_agree=1)  # fmt: skip
        refused(r"depth map 0 is a ndarray, not an ibmgpu.DepthMap", fuse_depth_maps,
                [m.depth for m in depth_maps], images, min_agree=1)  # fmt: skip
        refused(r"fusion needs a list of depth maps, got one DepthMap", fuse_depth_maps, depth_maps[0], images)
        refused(r"image 0 is float64 \(36, 48, 3\); its depth map needs \(36, 48, 3\) uint8 RGB", fuse_depth_maps,
                depth_maps, [image / 255.0 for image in images], min_agree=1)  # fmt: skip
        refused(r"images must be the scene's images", fuse_depth_maps, depth_maps, None, min_agree=1)

    @pytest.mark.parametrize(
        ("options", "message"),
        [
            ({"min_agree": 1, "tolerance": "x"}, r"tolerance \(a relative depth\) must be a number in \(0, 1\)"),
            ({"min_agree": 1, "tolerance": np.nan}, r"tolerance .* must be a finite number in \(0, 1\)"),
            ({"min_agree": 1, "min_confidence": -0.1}, r"min_confidence must be in \[0, 1\], got -0.1"),
            ({"min_agree": True}, r"min_agree must be a whole number >= 1, got True"),
            ({"min_agree": 1.0}, r"min_agree must be a whole number"),
            ({"min_agree": 1, "min_agreee": 1}, r"fuse_depth_maps has no option 'min_agreee'"),
        ],
    )
    def test_options(self, textured, depth_maps, options, message):
        refused(message, fuse_depth_maps, depth_maps, list(textured.images), **options)

    def test_two_maps_and_the_default_min_agree(self, textured, depth_maps):
        """The default (2 other maps) cannot work with 2 maps: the message says so, with the fix."""
        text = refused(r"min_agree=2 \(the default\) asks more other maps to agree than 2 depth maps have",
                       fuse_depth_maps, depth_maps, list(textured.images))  # fmt: skip
        assert "min_agree at most 1" in text
        refused(r"min_agree=3 asks more .* than 3 depth maps have .* at most 2", FusionOptions(min_agree=3).validate, 3)
        points, colours, _ = fuse_depth_maps(depth_maps, list(textured.images), min_agree=1, tolerance=0.02)
        assert len(points) > 0 and colours.shape == points.shape and colours.dtype == np.uint8


class TestSilhouettes:
    @pytest.fixture(scope="class")
    @classmethod
    def image(cls):
        image = np.zeros((20, 30, 3), np.uint8)
        image[..., 2] = 150
        image[5:15, 5:15] = 200
        return image

    def test_chroma_key(self, image):
        for key in ((np.nan, 0, 0), (0, 0), (-1, 0, 200), (0, 0, 300), (0, 0, 0), "blue"):
            refused(r"the key must be an \(r, g, b\) colour with values 0..255", chroma_key, image, key=key)
            refused(r"the key must be an \(r, g, b\) colour", SilhouetteOptions(key=key).validate)
        refused(r"open_radius must be a whole number", chroma_key, image, open_radius=1.5)
        refused(r"fill must be True or False", chroma_key, image, fill="yes")
        assert chroma_key(image, key=(0, 0, 150)).any()

    def test_threshold(self, image):
        refused(r"image is empty \(0x0 pixels\)", threshold_silhouette, np.zeros((0, 0, 3), np.uint8))
        refused(
            r"dilate must be a whole number in \[0, 1000\] pixels, got 2.5", threshold_silhouette, image, dilate=2.5
        )
        refused(r"erode must be a whole number", threshold_silhouette, image, erode=None)
        refused(r"threshold must be a finite number in \[0, 1\)", threshold_silhouette, image, threshold=np.nan)
        refused(r"threshold must be a number in \[0, 1\)", threshold_silhouette, image, threshold="0.2")
        refused(r"channel must be one of max, gray", threshold_silhouette, image, channel=0)

    def test_background_model(self, image):
        refused(r"BackgroundModel.fit needs at least 2 background frames, got 0", BackgroundModel.fit, [])
        refused(r"needs a list of background frames, got one image", BackgroundModel.fit, image)
        frames = [image, image, np.zeros((10, 12, 3), np.uint8)]
        refused(r"background frame 2 is 12x10, frame 0 30x20: all frames of the empty scene must have one size",
                BackgroundModel.fit, frames)  # fmt: skip
        refused(r"detection_rate must be a number in \(0.5, 1\)", BackgroundModel.fit, [image] * 2, detection_rate="x")
        model = BackgroundModel.fit([image, image])
        refused(r"image is 12x10 but the background model is 30x20: the frames of the empty scene must match the views",
                model.classify, np.zeros((10, 12, 3), np.uint8))  # fmt: skip
        refused(r"unknown silhouette method 5", compute_silhouettes, [image], 5)

    def test_options(self):
        refused(r"the silhouette level must be a number in \[0, 1\)", SilhouetteOptions(level="0.2").validate)
        refused(r"the silhouette method must be one of", SilhouetteOptions(method=["auto"]).validate)
        refused(r"dilate must be a whole number", SilhouetteOptions(dilate=True).validate)
        refused(r"the key distance must be a finite number", SilhouetteOptions(key_distance=np.nan).validate)
        refused(r"background must be a folder", SilhouetteOptions(method="background", background=3).validate)

    def test_full_frame_masks_get_advice_that_fits_their_source(self, dented):
        """Masks from files marking the whole frame (e.g. opaque RGBA read as object everywhere): the advice is
        about the files, not a silhouette threshold; from a method, about the method."""
        full = [np.ones((24, 32), bool)] * 4
        text = refused(r"the masks/ folder's files of 4 of 4 views .* are object over the whole frame", check_plausible,
                       full, "masks", ["a.png", "b.png", "c.png", "d.png"])  # fmt: skip
        assert "non-zero" in text and "wrong silhouette threshold" not in text and "a.png" in text
        refused(r"the 'threshold' silhouettes of 4 of 4 views .* the backdrop taken for object", check_plausible,
                full, "threshold")  # fmt: skip
        text = refused(r"mask 0 is all object \(no zero pixel\)", ibmgpu.visual_hull, dented.cameras, full,
                       dented.grid(8))  # fmt: skip
        assert "a mask marks the background with 0" in text and "mask file" in text and "silhouette level" in text


class TestPhotoAndGraphCut:
    @pytest.mark.parametrize(
        ("options", "message"),
        [
            ({"threshold": "5"}, r"threshold must be a number in \(0, 255\] levels, got '5'"),
            ({"threshold": np.nan}, r"threshold must be a finite number"),
            ({"noise": True}, r"noise must be a number in \[0, 255\] levels"),
            ({"min_ncc": "high"}, r"min_ncc must be a number in \[-1, 1\]"),
            ({"test": ["ncc"]}, r"test must be one of spread, noise, ncc"),
            ({"min_views": 9}, r"min_views=9 is more than the 4 views: no voxel would be judged"),
            ({"min_views": 2.0}, r"min_views must be a whole number >= 1"),
            ({"progress": 5}, r"progress must be a function \(or None\), got int 5"),
            ({"max_rounds": "3"}, r"max_rounds must be a whole number >= 1"),
            ({"treshold": 5}, r"space_carving has no option 'treshold'"),
        ],
    )
    def test_space_carving(self, dented, options, message):
        refused(message, ibmgpu.space_carving, dented.cameras, dented.images, dented.grid(8), **options)

    def test_voxel_coloring_and_few_views(self, dented):
        grid = dented.grid(8)
        refused(r"min_views=5 is more than the 4 views", ibmgpu.voxel_coloring, dented.cameras, dented.images, grid,
                min_views=5)  # fmt: skip
        refused(r"progress must be a function", ibmgpu.voxel_coloring, dented.cameras, dented.images, grid, progress=1)
        refused(r"photo-consistency compares views: it needs at least 2, got 1", ibmgpu.space_carving,
                dented.cameras[:1], dented.images[:1], grid, min_views=1)  # fmt: skip
        refused(r"min_views=3 is more than the 2 views", ConsistencyOptions(min_views=3).validate, 2)

    def test_space_carving_initial(self, dented):
        grid = dented.grid(8)
        for initial, message in (
            (np.zeros(grid.shape, bool), r"initial occupancy is empty: there is nothing to carve"),
            ("x", r"initial must be a Volume or an \(nx, ny, nz\) bool occupancy"),
            (np.ones((2, 2, 2), bool), r"initial occupancy has shape \(2, 2, 2\), the grid \(8, 8, 6\)"),
            (
                ibmgpu.Volume(dented.grid(9), np.ones(dented.grid(9).shape, bool)),
                r"initial is a Volume on another grid",
            ),
        ):
            refused(message, ibmgpu.space_carving, dented.cameras, dented.images, grid, initial=initial)

    def test_float_images_name_the_view_and_the_fix(self, dented):
        images = [image.astype(np.float32) for image in dented.images]
        text = refused(r"image 0 is float32 \(24, 32, 3\): photo-consistency takes 8-bit \(uint8\) images",
                       ibmgpu.space_carving, dented.cameras, images, dented.grid(8))  # fmt: skip
        assert "convert it to 8 bits" in text

    @pytest.mark.parametrize(
        ("options", "message"),
        [
            ({"sigma": "1"}, r"sigma must be a number in \[0.001, 100\], got '1'"),
            ({"sigma": 1e-300}, r"sigma must be in \[0.001, 100\], got 1e-300"),
            ({"sigma": 1e200}, r"sigma must be in \[0.001, 100\], got 1e\+200"),
            ({"sigma": None}, r"sigma must be a number"),
            ({"balloon": "big"}, r"the ballooning term lambda must be a number >= 0"),
            ({"offset": "a"}, r"offset \(a depth, world units, or None\) must be a number > 0"),
            ({"max_angle_deg": np.nan}, r"max_angle_deg must be a finite number in \(0, 90\) degrees"),
            ({"connectivity": True}, r"connectivity must be 6 or 26, got True"),
            ({"connectivity": 6.0}, r"connectivity must be 6 or 26, got 6.0"),
            ({"patch_voxels": [2]}, r"patch_voxels must be a number >= 0 voxels"),
        ],
    )
    def test_graph_cut_options(self, options, message):
        refused(message, GraphCutOptions(**options).validate)

    def test_graph_cut_small_sigma_is_quiet_at_the_bound(self):
        """At the lower bound the cost map is a step, computed without NumPy warnings."""
        from ibmgpu.graphcut import MIN_SIGMA, consistency_cost

        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            rho = consistency_cost(np.array([1.0, 0.999, 0.9, -1.0], np.float32), MIN_SIGMA)
        assert rho[0] == 0 and 0 < rho[1] < 1 and rho[2] == 1 and rho[3] == 1


class TestHullSwitchesAndBudget:
    def test_switches_must_be_bools(self, dented):
        grid = dented.grid(8)
        refused(r"conservative must be True or False, got 'yes'", ibmgpu.visual_hull, dented.cameras, dented.masks,
                grid, conservative="yes")  # fmt: skip
        refused(r"octree must be True or False, got 'no'", ibmgpu.visual_hull, dented.cameras, dented.masks, grid,
                octree="no")  # fmt: skip
        refused(
            r"octree must be True or False, got 1", ibmgpu.visual_hull, dented.cameras, dented.masks, grid, octree=1
        )
        refused(r"visual_hull_octree has no option 'conservativ'", ibmgpu.visual_hull_octree, dented.cameras,
                dented.masks, grid, conservativ=True)  # fmt: skip
        refused(r"progress must be a function", ibmgpu.visual_hull_octree, dented.cameras, dented.masks, grid,
                progress="bar")  # fmt: skip
        assert ibmgpu.visual_hull(dented.cameras, dented.masks, grid, octree=np.bool_(True)).n_occupied > 0

    @pytest.mark.parametrize("budget", [float("nan"), "1G", True, 0, -5, float("inf"), [1]])
    def test_memory_budget(self, budget):
        try:
            refused(r"memory budget must be a positive number of bytes .*got", ibmgpu.set_memory_budget, budget)
        finally:
            ibmgpu.set_memory_budget(None)

    def test_memory_budget_from_the_environment(self, monkeypatch):
        from ibmgpu.memory import memory_budget

        ibmgpu.set_memory_budget(None)
        for text in ("1G", "nan", "-1", "", "\u0663\u0660\u0660", "\uff13\uff10\uff10", "1_000"):
            monkeypatch.setenv("IBMGPU_MEMORY_BUDGET", text)
            refused(r"IBMGPU_MEMORY_BUDGET must be a positive number of bytes", memory_budget)
        monkeypatch.setenv("IBMGPU_MEMORY_BUDGET", "4e9")
        assert memory_budget() == 4_000_000_000


class TestMesh:
    def test_empty_point_clouds(self, tmp_path):
        refused(r"no points to write", save_points, np.zeros((0, 3)), tmp_path / "e.ply")
        refused(r"the points contain NaN", save_points, np.full((2, 3), np.nan), tmp_path / "e.ply")
        refused(r"points must be an \(N, 3\) array of numbers", save_points, [[1, 2], [3]], tmp_path / "e.ply")
        assert not list(tmp_path.iterdir())

    def test_smooth_iterations(self, dented):
        hull = ibmgpu.visual_hull(dented.cameras, dented.masks, dented.grid(8))
        for value in (1001, 10**6, -1, 2.5, "5", True):
            refused(r"smooth_iterations .* must be a whole number in \[0, 1000\]", occupancy_to_mesh, hull,
                    smooth_iterations=value)  # fmt: skip
        refused(r"volume must be an ibmgpu.Volume", occupancy_to_mesh, hull.occupancy)
        assert len(occupancy_to_mesh(hull, smooth_iterations=np.int64(3)).faces) > 0

    def test_exposed_faces(self):
        solid = np.zeros((3, 4, 5), bool)
        assert exposed_faces(solid) == 0
        solid[1, 1, 1] = True
        assert exposed_faces(solid) == 6
        solid[1, 1, 2] = True  # two voxels side by side: 10 faces
        assert exposed_faces(solid) == 10
        assert exposed_faces(np.ones((2, 3, 4), bool)) == 2 * (2 * 3 + 3 * 4 + 2 * 4)  # the grid's border closes it

    def test_meshing_is_checked_against_the_budget(self, dented):
        """The estimate (8 B per voxel, 220 B per surface face, +300 B smoothed) refuses before marching cubes."""
        hull = ibmgpu.visual_hull(dented.cameras, dented.masks, dented.grid(16))
        faces = exposed_faces(hull.occupancy)
        shape = hull.grid.shape
        estimate = 8 * np.prod(np.add(shape, 2)) + 220 * faces
        ibmgpu.set_memory_budget(estimate - 1)
        try:
            with pytest.raises(
                ibmgpu.MemoryBudgetError,
                match=rf"the mesh of a {shape[0]}x{shape[1]}x{shape[2]} grid \({faces} voxel faces",
            ):
                occupancy_to_mesh(hull)
            ibmgpu.set_memory_budget(estimate)
            mesh = occupancy_to_mesh(hull)
            with pytest.raises(ibmgpu.MemoryBudgetError, match=r"voxel faces on its surface, smoothed"):
                occupancy_to_mesh(hull, smooth_iterations=10)
        finally:
            ibmgpu.set_memory_budget(None)
        assert len(mesh.faces) == pytest.approx(2 * faces, rel=0.1)  # two triangles per exposed face, about


class TestMore:
    def test_disparities(self, textured):
        left = right = textured.images[0]
        for disparities in ([5.0], [np.nan, 2.0], ["a", "b"], [0.0, 1.0], [[1.0, 2.0]], [3.0, 3.0]):
            refused(r"disparities must be at least 2 distinct positive finite disparities", disparity_sweep, left,
                    right, disparities)  # fmt: skip

    def test_box_depth_ranges_stay_within_the_sweep_ratio(self):
        from ibmgpu.stereo import MAX_DEPTH_RATIO, depth_range_of_box

        camera = rectified_cameras(8, 8)[0]  # at the origin, looking along +z
        near, far = depth_range_of_box(camera, (-1, -1, 1e-9), (1, 1, 1))
        assert 0 < near < far and far / near <= MAX_DEPTH_RATIO

    def test_silhouette_method_options(self, dented):
        refused(r"silhouette method 'threshold' has no option 'level'; its options: threshold, dilate",
                compute_silhouettes, dented.images[:1], "threshold", level=0.2)  # fmt: skip

    def test_render(self, dented, tmp_path):
        from ibmgpu.render import render_shaded, render_voxels, save_png

        hull = ibmgpu.visual_hull(dented.cameras, dented.masks, dented.grid(8))
        camera = dented.cameras[0]
        refused(r"background must be an \(r, g, b\) colour", render_voxels, hull, camera, background="white")
        refused(r"background must be an \(r, g, b\) colour", render_voxels, hull, camera, background=(300, 0, 0))
        refused(r"camera must be an ibmgpu.Camera, got NoneType", render_voxels, hull, None)
        refused(r"volume must be an ibmgpu.Volume", render_shaded, None, camera)
        refused(r"only_coloured must be True or False", render_voxels, hull, camera, only_coloured="no")
        refused(r"the image to write must be \(H, W, 3\) uint8 RGB", save_png, np.zeros((4, 4), np.uint8),
                tmp_path / "r.png")  # fmt: skip
        refused(r"mesh must be a trimesh.Trimesh", ibmgpu.save_mesh, None, tmp_path / "m.ply")
        assert render_voxels(hull, camera, background=(0, 0, 0)).shape == (24, 32, 3)
