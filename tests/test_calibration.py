"""Calibration: DLT resection, lens model, Zhang on the OpenCV chessboards against cv2.calibrateCamera, stereo."""

import cv2
import numpy as np
import pytest

from ibmgpu.calibration import (
    calibrate_from_points,
    calibrate_planar,
    calibrate_stereo,
    chessboard_points,
    distort,
    find_chessboard,
    project,
    resection_dlt,
    rotation_from_vector,
    undistort_points,
    vector_from_rotation,
)
from ibmgpu.camera import look_at
from ibmgpu.projective import homography_dlt

from .tolerances import tolerance


@pytest.fixture(scope="module")
def chessboards(shared_data):
    folder = shared_data / "opencv_chessboard"
    views = {}
    for side in ("left", "right"):
        files = sorted(folder.glob(f"{side}*.jpg"))
        assert len(files) == 13, f"{folder}: expected 13 {side} images"
        views[side] = [find_chessboard(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), 9, 6) for f in files]
        assert all(v is not None for v in views[side]), "a board was not found"
    return chessboard_points(9, 6), views


@pytest.fixture(scope="module")
def opencv_calibration(chessboards):
    """The peer on the same corners: cv2.calibrateCamera per side (rms, K, dist) and cv2.stereoCalibrate with
    those intrinsics fixed (rms, R, T); ~0.15 s in all."""
    board, views = chessboards
    objects = [board.astype(np.float32)] * 13
    corners = {side: [v.astype(np.float32) for v in views[side]] for side in ("left", "right")}
    single = {side: cv2.calibrateCamera(objects, corners[side], (640, 480), None, None)[:3] for side in corners}
    (_, K1, d1), (_, K2, d2) = single["left"], single["right"]
    rms, *_, R, T, _, _ = cv2.stereoCalibrate(
        objects, corners["left"], corners["right"], K1, d1, K2, d2, (640, 480), flags=cv2.CALIB_FIX_INTRINSIC
    )
    return single, (rms, R, T.ravel())


def _focal_and_centre(K):
    return K[[0, 1, 0, 1], [0, 1, 2, 2]]


def test_zhang_matches_opencv_on_the_left_set(chessboards, opencv_calibration):
    board, views = chessboards
    ours = calibrate_planar(board, views["left"], (640, 480))
    rms, K, dist = opencv_calibration[0]["left"]
    print(f"RMS ours {ours.rms:.8f} OpenCV {rms:.8f}; fx fy cx cy ours {_focal_and_centre(ours.K)}")
    np.testing.assert_allclose(ours.rms, rms, **tolerance("reprojection_rms", "float64"))
    np.testing.assert_allclose(_focal_and_centre(ours.K), _focal_and_centre(K), **tolerance("intrinsics", "float64"))
    np.testing.assert_allclose(ours.dist, dist.ravel(), **tolerance("distortion", "float64"))
    # and the published facts (README): RMS ~ 0.409 px, fx fy cx cy ~ 536.07 536.02 342.37 235.54 (as printed)
    assert abs(ours.rms - 0.409) < 0.0005
    np.testing.assert_allclose(_focal_and_centre(ours.K), [536.07, 536.02, 342.37, 235.54], atol=0.005)
    assert len(ours.residuals) == 13 and ours.residuals[0].shape == (54, 2)


def test_stereo_baseline(chessboards, opencv_calibration):
    board, views = chessboards
    pair = calibrate_stereo(board, views["left"], views["right"], (640, 480))
    (right_rms, _, _), (rms, R, T) = opencv_calibration[0]["right"], opencv_calibration[1]
    print(f"T ours {pair.t} OpenCV {T}; pair RMS ours {pair.rms:.8f} OpenCV {rms:.8f}; right RMS {pair.right.rms:.6f}")
    np.testing.assert_allclose(pair.t, T, **tolerance("stereo_translation", "float64"))
    np.testing.assert_allclose(pair.R, R, **tolerance("stereo_rotation", "float64"))
    np.testing.assert_allclose(pair.rms, rms, **tolerance("reprojection_rms", "float64"))
    np.testing.assert_allclose(pair.right.rms, right_rms, **tolerance("reprojection_rms", "float64"))
    # the published facts (README): T ~ (-3.344, 0.042, 0.053) squares, right RMS ~ 0.459 px (as printed)
    np.testing.assert_allclose(pair.t, [-3.344, 0.042, 0.053], atol=0.0005)
    assert abs(pair.right.rms - 0.459) < 0.0005


def _synthetic_camera(rng):
    R, t = look_at(rng.normal(size=3) * 0.3 + [0.0, -4.0, 1.0], [0.0, 0.0, 0.0])
    K = np.array([[800.0, 0.0, 330.0], [0.0, 790.0, 235.0], [0.0, 0.0, 1.0]])
    return K, R, t


def test_resection_recovers_a_distorted_camera(rng):
    K, R, t = _synthetic_camera(rng)
    dist = np.array([-0.2, 0.05, 0.001, -0.0005, 0.0])
    X = rng.uniform(-1, 1, size=(200, 3))
    pixels = project(K, dist, R, t, X) + rng.normal(scale=0.2, size=(200, 2))
    result = calibrate_from_points(X, pixels, (640, 480))
    print(f"rms {result.rms:.3f} px, K {np.round(result.K, 2).tolist()}, dist {np.round(result.dist, 4)}")
    assert result.rms < 0.3  # the noise: 0.2 px per coordinate is 0.28 px RMS per point
    np.testing.assert_allclose(result.K, K, rtol=0.01, atol=0.5)
    np.testing.assert_allclose(result.rotations[0], R, atol=2e-3)
    # k1, k2, k3 trade off over a partial field of view: compare the lens mapping itself, on fresh points
    fresh = rng.uniform(-1, 1, size=(500, 3))
    recovered = project(result.K, result.dist, result.rotations[0], result.translations[0], fresh)
    error = np.linalg.norm(recovered - project(K, dist, R, t, fresh), axis=1)
    print(f"fresh points: median {np.median(error):.3f} px, max {error.max():.3f} px")
    assert np.median(error) < 0.1 and error.max() < 0.5
    # the DLT alone, noise-free, no distortion: P up to scale
    P = resection_dlt(X, project(K, np.zeros(5), R, t, X))
    expected = K @ np.hstack([R, t[:, None]])
    np.testing.assert_allclose(P / P[2, 3] * expected[2, 3], expected, rtol=1e-6, atol=1e-6)


def test_lens_model_and_rotations_match_opencv(rng):
    K, R, t = _synthetic_camera(rng)
    dist = np.array([-0.25, 0.08, 0.002, -0.001, 0.01])
    X = rng.uniform(-1, 1, size=(50, 3))
    theirs, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, dist)
    np.testing.assert_allclose(project(K, dist, R, t, X), theirs.reshape(-1, 2), **tolerance("pixels", "float64"))
    pixels = project(K, dist, R, t, X)
    # OpenCV's default stops after 5 fixed-point steps (1e-4 px off here): run it to convergence, like ours
    converged = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    undistorted = cv2.undistortPoints(pixels.reshape(-1, 1, 2), K, dist, P=K, criteria=converged).reshape(-1, 2)
    np.testing.assert_allclose(undistort_points(pixels, K, dist), undistorted, **tolerance("pixels", "float64"))
    for _ in range(20):
        w = rng.normal(size=3)
        w *= rng.uniform(0, np.pi) / np.linalg.norm(w)
        np.testing.assert_allclose(rotation_from_vector(w), cv2.Rodrigues(w)[0], **tolerance("rotation", "float64"))
        np.testing.assert_allclose(
            vector_from_rotation(rotation_from_vector(w)), w, **tolerance("rotation_vector", "float64")
        )
    assert np.allclose(distort(np.zeros((1, 2)), dist), 0)
    from ibmgpu.calibration import undistort_image

    checker = (np.indices((480, 640)).sum(axis=0) // 40 % 2 * 255).astype(np.uint8)
    ours, theirs = undistort_image(checker, K, dist), cv2.undistort(checker, K, dist)
    difference = np.abs(ours.astype(int) - theirs.astype(int))
    print(f"undistorted image: max difference {difference.max()}, {np.mean(difference > 1):.4f} of pixels above 1")
    # bilinear weights rounded differently (OpenCV's fixed-point maps) move a level or two, up to 8 on the
    # 0 -> 255 edges; off the edges the images agree (measured 2.1 % of pixels above one level)
    assert difference.max() <= 8 and np.mean(difference > 1) < 0.05


class TestBadInput:
    def test_too_few_or_degenerate_points(self, rng):
        X = rng.uniform(-1, 1, size=(5, 3))
        with pytest.raises(ValueError, match="at least 6"):
            resection_dlt(X, X[:, :2])
        planar = np.hstack([rng.uniform(-1, 1, size=(20, 2)), np.zeros((20, 1))])
        with pytest.raises(ValueError, match="coplanar"):
            resection_dlt(planar, planar[:, :2])
        with pytest.raises(ValueError, match="at least 4"):
            homography_dlt(planar[:3, :2], planar[:3, :2])
        line = np.stack([np.arange(8.0), 2 * np.arange(8.0)], axis=1)
        with pytest.raises(ValueError, match="degenerate"):
            homography_dlt(line, line)
        with pytest.raises(ValueError, match="at least 3 views"):
            calibrate_planar(chessboard_points(9, 6), [chessboard_points(9, 6)[:, :2]] * 2, (640, 480))

    def test_board_not_found(self):
        assert find_chessboard(np.zeros((480, 640), np.uint8), 9, 6) is None


def test_calibrate_verb_writes_a_scene_load_scene_reads(shared_data, opencv_calibration, tmp_path, capsys):
    import re
    import shutil

    import ibmgpu
    from ibmgpu.cli import main

    for f in sorted((shared_data / "opencv_chessboard").glob("*.jpg")):
        shutil.copy(f, tmp_path / f.name)
    out = tmp_path / "cameras.json"
    assert (
        main(
            [
                "calibrate",
                str(tmp_path / "left*.jpg"),
                "--out",
                str(out),
                "--render",
                str(tmp_path / "r.png"),
                "--quiet",
            ]
        )
        == 0
    )
    rms, K, _ = opencv_calibration[0]["left"]
    printed = re.search(r"RMS (\d+\.\d+) px", capsys.readouterr().out)
    assert printed is not None, "the verb prints the calibration's RMS"
    assert abs(float(printed.group(1)) - rms) <= 0.5e-4  # the verb prints 4 decimals
    scene = ibmgpu.load_scene(tmp_path)
    assert scene.format == "ibmgpu-cameras" and len(scene) == 13 and scene.images[0].shape == (480, 640, 3)
    np.testing.assert_allclose(
        _focal_and_centre(scene.cameras[0].K), _focal_and_centre(K), **tolerance("intrinsics", "float64")
    )
    assert cv2.imread(str(tmp_path / "r.png")).shape == (480, 640, 3)
    stereo = tmp_path / "stereo.json"
    arguments = ["calibrate", "--stereo", str(tmp_path / "left*.jpg"), str(tmp_path / "right*.jpg"), "--quiet"]
    assert main([*arguments, "--out", str(stereo)]) == 0
    assert len(ibmgpu.load_scene(tmp_path, camera_file="stereo.json")) == 26
    cv2.imwrite(str(tmp_path / "left99.jpg"), np.zeros((480, 640), np.uint8))  # no board in it
    assert main(["calibrate", str(tmp_path / "left*.jpg"), "--out", str(tmp_path / "bad.json"), "--quiet"]) == 2
    assert "no 9x6 chessboard found in left99.jpg" in capsys.readouterr().err
    assert not (tmp_path / "bad.json").exists()


@pytest.mark.parametrize("seed", range(20))
def test_resection_of_exact_points_recovers_the_camera_whatever_the_dlt_sign(seed):
    """The DLT's null vector has an arbitrary sign: P is oriented so the points are in front before RQ (it used
    to refuse about 60 % of exact, noise-free input as "behind the camera")."""
    rng = np.random.default_rng(seed)
    K = np.array([[50.0, 0.0, 24.0], [0.0, 50.0, 18.0], [0.0, 0.0, 1.0]])
    R, t = look_at(rng.normal(size=3) * 0.5 + [0.0, 0.0, -3.0], [0.0, 0.0, 0.0])
    if seed < 10:  # the exact case of the report: camera at the origin looking down +z
        R, t = np.eye(3), np.array([0.0, 0.0, 3.0])
    X = rng.uniform(-0.3, 0.3, (30, 3))
    P = resection_dlt(X, project(K, np.zeros(5), R, t, X))
    assert np.all(np.c_[X, np.ones(len(X))] @ P[2] > 0)  # oriented: every point in front
    result = calibrate_from_points(X, project(K, np.zeros(5), R, t, X), (48, 36))
    np.testing.assert_allclose(result.K, K, atol=1e-6)
    np.testing.assert_allclose(result.rotations[0], R, atol=1e-6)
    np.testing.assert_allclose(result.translations[0], t, atol=1e-6)
    np.testing.assert_allclose(result.dist, 0, atol=1e-6)
    assert result.rms < 1e-6
