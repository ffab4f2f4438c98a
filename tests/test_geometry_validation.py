"""Bad input to two-view geometry, triangulation, calibration and load_scene: one InputError naming the argument,
never a hang or a NumPy / Warp error from inside."""

import numpy as np
import pytest

import ibmgpu
from ibmgpu.calibration import chessboard_points, undistort_points
from ibmgpu.camera import look_at
from ibmgpu.errors import InputError
from ibmgpu.geometry import essential_from_fundamental, fundamental_8point, recover_pose
from ibmgpu.optimize import levenberg_marquardt

K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def pair():
    rng = np.random.default_rng(7)
    X = rng.uniform(-1, 1, size=(40, 3))
    cameras = [
        ibmgpu.Camera(K, *look_at(centre, [0.0, 0.0, 0.0]), width=640, height=480)
        for centre in ([0.0, -5.0, 0.5], [1.5, -4.6, 0.9])
    ]
    x1, x2 = (camera.project(X)[0] for camera in cameras)
    return cameras, X, x1, x2


@pytest.mark.parametrize(
    "option, value",
    [
        ("batch", 0),
        ("batch", -1),
        ("batch", 2.5),
        ("batch", "8"),
        ("seed", -1),
        ("seed", "x"),
        ("seed", 1.5),
        ("max_iterations", 0),
        ("max_iterations", "100"),
        ("max_iterations", True),
        ("threshold", 0),
        ("threshold", float("nan")),
        ("threshold", "1"),
        ("confidence", 1),
        ("confidence", 0),
        ("confidence", float("nan")),
        ("confidence", None),
    ],
)
def test_ransac_refuses_bad_options_at_once(pair, option, value):
    """batch=0 (or -1) used to loop forever; a bad seed raised NumPy's error."""
    _, _, x1, x2 = pair
    with pytest.raises(InputError, match=option):
        ibmgpu.ransac("fundamental", x1, x2, **{option: value})


def test_ransac_takes_seeds_and_generators(pair):
    _, _, x1, x2 = pair
    for seed in (None, 3, np.int64(3), np.random.default_rng(3)):
        result = ibmgpu.ransac("fundamental", x1, x2, seed=seed, batch=1, threshold=0.5)
        assert result.inliers.all()
    with pytest.raises(InputError, match="model"):
        ibmgpu.ransac("affine", x1, x2)


def test_triangulation_takes_cameras_and_checks_its_arguments(pair):
    cameras, X, x1, x2 = pair
    pixels = np.stack([x1, x2], axis=1)
    np.testing.assert_allclose(ibmgpu.triangulate_points(cameras, pixels), X, atol=1e-6)  # was a TypeError
    P = [camera.P for camera in cameras]
    np.testing.assert_allclose(ibmgpu.triangulate_points(P, pixels), X, atol=1e-6)
    for iterations in ("a", -1, 2.5, None, 10**6):
        with pytest.raises(InputError, match="iterations"):
            ibmgpu.triangulate_points(P, pixels, method="nonlinear", iterations=iterations)
    for visible in (np.ones((3, 2), bool), np.ones(len(X), bool), np.ones((len(X), 3), bool)):
        with pytest.raises(InputError, match="visible"):
            ibmgpu.triangulate_points(P, pixels, visible)
    with pytest.raises(InputError, match="visible"):
        ibmgpu.triangulate_points(P, pixels, np.full((len(X), 2), 7))
    with pytest.raises(InputError, match="method"):
        ibmgpu.triangulate_points(P, pixels, method="dlt")
    with pytest.raises(InputError, match="projections"):
        ibmgpu.triangulate_points(cameras[0], pixels)
    with pytest.raises(InputError, match="projections"):
        ibmgpu.triangulate_points([P[0], np.full((3, 4), np.nan)], pixels)
    with pytest.raises(InputError, match="projections"):
        ibmgpu.triangulate_points([P[0], "P"], pixels)
    with pytest.raises(InputError, match="pixels"):
        ibmgpu.triangulate_points(P, pixels[:, :1])
    bad = pixels.copy()
    bad[0, 1] = np.nan
    with pytest.raises(InputError, match="pixels"):
        ibmgpu.triangulate_points(P, bad)
    visible = np.ones((len(X), 2), bool)
    visible[0, 1] = False  # a NaN pixel in a view that does not see the point is fine
    assert np.isnan(ibmgpu.triangulate_points(P, bad, visible)[0]).all()


def test_recover_pose_refuses_a_bad_essential_matrix_or_intrinsics(pair):
    cameras, _, x1, x2 = pair
    E = essential_from_fundamental(fundamental_8point(x1, x2), K, K)
    R, t, front = recover_pose(E, x1, x2, K, K)
    assert front.all()
    nan = E.copy()
    nan[0, 0] = np.nan
    rank_one = np.outer([1.0, 2.0, 3.0], [0.5, -1.0, 2.0])
    for bad, match in ((nan, "E contains NaN"), (np.eye(2), "E must have shape"), (np.zeros((3, 3)), "rank < 2")):
        with pytest.raises(InputError, match=match):
            recover_pose(bad, x1, x2, K, K)
    with pytest.raises(InputError, match="rank < 2"):
        recover_pose(rank_one, x1, x2, K, K)
    with pytest.raises(InputError, match="E must be"):
        recover_pose("E", x1, x2, K, K)
    with pytest.raises(InputError, match="K1"):
        recover_pose(E, x1, x2, None, K)
    with pytest.raises(InputError, match="K2"):
        recover_pose(E, x1, x2, K, np.zeros((3, 3)))
    with pytest.raises(InputError, match="K2"):
        recover_pose(E, x1, x2, K, np.eye(4))


def test_rectify_pair_needs_sized_cameras(pair):
    cameras, *_ = pair
    with pytest.raises(InputError, match="left must be an ibmgpu.Camera"):
        ibmgpu.rectify_pair("a", "b")
    with pytest.raises(InputError, match="right must be an ibmgpu.Camera"):
        ibmgpu.rectify_pair(cameras[0], K)
    unsized = ibmgpu.Camera(cameras[0].K, cameras[0].R, cameras[0].t)
    with pytest.raises(InputError, match="image size"):
        ibmgpu.rectify_pair(unsized, cameras[1])
    assert ibmgpu.rectify_pair(*cameras).size == (640, 480)


@pytest.mark.parametrize("path", [None, 3, ["scene"]])
def test_load_scene_refuses_a_non_path(path):
    with pytest.raises(InputError, match="path must be"):
        ibmgpu.load_scene(path)


def test_load_scene_takes_bytes_paths_and_checks_its_switches(tmp_path):
    with pytest.raises(ibmgpu.errors.SceneFormatError, match="not found"):
        ibmgpu.load_scene(str(tmp_path / "missing").encode())
    with pytest.raises(InputError, match="camera_file"):
        ibmgpu.load_scene(tmp_path, camera_file=3)
    with pytest.raises(InputError, match="allow_truncated"):
        ibmgpu.load_scene(tmp_path, allow_truncated="yes")


def test_calibration_checks_its_numbers():
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.3, 0.3, (30, 3))
    camera = ibmgpu.Camera(np.array([[50.0, 0, 24], [0, 50, 18], [0, 0, 1]]), np.eye(3), [0, 0, 3.0])
    pixels = camera.project(X)[0]
    for size in (None, (48,), (0, 36), ("48", 36), (48.5, 36), "48x36"):
        with pytest.raises(InputError, match="image_size"):
            ibmgpu.calibrate_from_points(X, pixels, size)
    with pytest.raises(InputError, match="distortion"):
        ibmgpu.calibrate_from_points(X, pixels, (48, 36), distortion="no")
    bad = pixels.copy()
    bad[0, 0] = np.inf
    with pytest.raises(InputError, match="finite"):
        ibmgpu.calibrate_from_points(X, bad, (48, 36))
    with pytest.raises(InputError, match="max_iterations"):
        ibmgpu.calibrate_planar(chessboard_points(4, 3), [pixels[:12]] * 3, (48, 36), max_iterations=0)
    with pytest.raises(InputError, match="skew"):
        ibmgpu.calibrate_planar(chessboard_points(4, 3), [pixels[:12]] * 3, (48, 36), skew=1)
    for columns in (0, "4", 2.5):
        with pytest.raises(InputError, match="columns"):
            chessboard_points(columns, 3)
    with pytest.raises(InputError, match="square"):
        chessboard_points(4, 3, square=-1)
    with pytest.raises(InputError, match="iterations"):
        undistort_points(pixels, camera.K, np.zeros(5), iterations="a")


def test_levenberg_marquardt_checks_its_arguments():
    with pytest.raises(InputError, match="max_iterations"):
        levenberg_marquardt(lambda x: x, np.ones(2), max_iterations=-1)
    with pytest.raises(InputError, match="tolerance"):
        levenberg_marquardt(lambda x: x, np.ones(2), tolerance="small")
    with pytest.raises(InputError, match="residuals"):
        levenberg_marquardt("f", np.ones(2))
    with pytest.raises(InputError, match="x0"):
        levenberg_marquardt(lambda x: x, [np.nan, 1.0])
    assert levenberg_marquardt(lambda x: x - 2, np.ones(2)).x == pytest.approx([2, 2])
