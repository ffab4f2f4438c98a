"""Two-view geometry and triangulation: kernels against the reference, synthetic truth next to OpenCV, real rings."""

import cv2
import numpy as np
import pytest

import ibmgpu
from ibmgpu import backends
from ibmgpu.camera import look_at
from ibmgpu.geometry import (
    decompose_essential,
    epipolar_lines,
    epipoles,
    essential_from_fundamental,
    fundamental_8point,
    fundamental_from_projections,
    ransac,
    recover_pose,
    relative_pose,
    triangulate_points,
)

from .tolerances import tolerance

K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])


def _two_views(rng, n=300, noise=0.5, outliers=0.3, planar=False):
    R1, t1 = look_at([0.0, -5.0, 0.5], [0.0, 0.0, 0.0])
    R2, t2 = look_at([1.5, -4.6, 0.9], [0.1, 0.0, 0.0])
    X = rng.uniform(-1, 1, size=(n, 3))
    if planar:
        X[:, 1] = 0.3 * X[:, 0]
    pixels = []
    for R, t in ((R1, t1), (R2, t2)):
        h = (X @ R.T + t) @ K.T
        pixels.append(h[:, :2] / h[:, 2:])
    x1, x2 = pixels[0] + rng.normal(scale=noise, size=(n, 2)), pixels[1] + rng.normal(scale=noise, size=(n, 2))
    bad = rng.random(n) < outliers
    x2[bad] = rng.uniform(0, 640, size=(bad.sum(), 2))
    return x1, x2, bad, (R1, t1, R2, t2), X


def _true_sampson(F, x1, x2):
    from ibmgpu.kernels.numpy.geometry import model_errors

    return np.sqrt(model_errors(F[None], x1, x2, 0)[0])


def test_kernels_match_the_reference(backend_device, rng):
    backend, device = backend_device
    x1, x2, _, poses, X = _two_views(rng)
    models = rng.normal(size=(40, 3, 3))
    for kind in (0, 1):
        counts, costs = backends.resolve("score_hypotheses", backend, device)(models, x1, x2, kind, 2.0)
        ref_counts, ref_costs = backends.resolve("score_hypotheses", "numpy", "cpu")(models, x1, x2, kind, 2.0)
        assert np.array_equal(counts, ref_counts)
        np.testing.assert_allclose(costs, ref_costs, **tolerance("sampson_cost", "float64"))
    x1, x2, _, poses, X = _two_views(rng, outliers=0.0)  # outliers triangulate far away, where GN is chaotic
    R1, t1, R2, t2 = poses
    P = np.stack([K @ np.hstack([R, t[:, None]]) for R, t in ((R1, t1), (R2, t2))])
    pixels = np.stack([x1, x2], axis=1)
    visible = np.ones((len(x1), 2), np.uint8)
    visible[::7, 1] = 0  # seen once: NaN
    for method in (0, 1, 2):  # linear, midpoint, nonlinear
        out = backends.resolve("triangulate", backend, device)(P, pixels, visible, method, 10)
        ref = backends.resolve("triangulate", "numpy", "cpu")(P, pixels, visible, method, 10)
        # NaN exactly where a point is seen once (every 7th): the comparison leaves out only those
        assert np.array_equal(np.isnan(ref).any(axis=1), visible.sum(axis=1) < 2)
        assert np.array_equal(np.isnan(out), np.isnan(ref))
        np.testing.assert_allclose(out[~np.isnan(ref)], ref[~np.isnan(ref)], **tolerance("points", "float64"))


def test_fundamental_with_outliers_next_to_opencv(rng):
    x1, x2, bad, poses, _ = _two_views(rng)
    R1, t1, R2, t2 = poses
    truth = fundamental_from_projections(K @ np.hstack([R1, t1[:, None]]), K @ np.hstack([R2, t2[:, None]]))
    ours = ransac("fundamental", x1, x2, threshold=1.5)
    theirs, mask = cv2.findFundamentalMat(x1, x2, cv2.FM_RANSAC, 1.5, 0.999)
    good = ~bad
    ours_error = np.median(_true_sampson(ours.model, x1[good], x2[good]))
    theirs_error = np.median(_true_sampson(theirs, x1[good], x2[good]))
    truth_error = np.median(_true_sampson(truth, x1[good], x2[good]))
    recall = (ours.inliers & good).sum() / good.sum()
    precision = (ours.inliers & good).sum() / ours.inliers.sum()
    print(
        f"median Sampson on true inliers: ours {ours_error:.3f}, OpenCV {theirs_error:.3f}, truth {truth_error:.3f} px;"
        f" recall {recall:.3f} precision {precision:.3f}; {ours.iterations} hypotheses"
    )
    assert ours_error <= theirs_error * 1.05 and recall > 0.9 and precision > 0.95
    e1, e2 = epipoles(ours.model)
    assert np.allclose(ours.model @ e1, 0, atol=1e-9) and np.allclose(ours.model.T @ e2, 0, atol=1e-9)
    lines = epipolar_lines(ours.model, x1[good])
    distance = np.abs(np.sum(lines * np.hstack([x2[good], np.ones((good.sum(), 1))]), axis=1))
    assert np.median(distance) < 1.0


def _angle(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A @ B.T) - 1) / 2, -1, 1)))


def test_essential_pose_next_to_opencv():
    """Five scenes with 30 % outliers: our RANSAC F -> E -> pose against OpenCV's 5-point RANSAC E -> recoverPose
    at the same threshold; mean rotation and translation-direction errors (degrees)."""
    ours, theirs = [], []
    for seed in range(5):
        x1, x2, bad, poses, _ = _two_views(np.random.default_rng(seed))
        R_true, t_true = relative_pose(*poses)
        t_unit = t_true / np.linalg.norm(t_true)
        fit = ransac("fundamental", x1, x2, threshold=1.5)
        E = essential_from_fundamental(fit.model, K, K)
        R, t, front = recover_pose(E, x1[fit.inliers], x2[fit.inliers], K, K)
        assert front.mean() > 0.99 and len(decompose_essential(E)) == 4
        E_cv, mask = cv2.findEssentialMat(x1, x2, K, cv2.RANSAC, 0.999, 1.5)
        _, R_cv, t_cv, _ = cv2.recoverPose(E_cv, x1, x2, K, mask=mask)
        ours.append((_angle(R, R_true), np.degrees(np.arccos(np.clip(t @ t_unit, -1, 1)))))
        theirs.append((_angle(R_cv, R_true), np.degrees(np.arccos(np.clip(t_cv.ravel() @ t_unit, -1, 1)))))
    ours, theirs = np.mean(ours, axis=0), np.mean(theirs, axis=0)
    print(
        f"mean rotation / translation error, degrees: ours {ours[0]:.3f} / {ours[1]:.3f}, OpenCV {theirs[0]:.3f} / "
        f"{theirs[1]:.3f}"
    )
    assert ours[0] <= theirs[0] and ours[1] <= theirs[1] and ours[0] < 1.0


def test_homography_with_outliers_next_to_opencv(rng):
    x1, x2, bad, poses, X = _two_views(rng, planar=True)
    ours = ransac("homography", x1, x2, threshold=2.0)
    theirs, _ = cv2.findHomography(x1, x2, cv2.RANSAC, 2.0)
    R1, t1, R2, t2 = poses
    exact = []
    for R, t in ((R1, t1), (R2, t2)):  # the noise-free pixels: the truth the estimates are judged by
        h = (X @ R.T + t) @ K.T
        exact.append(h[:, :2] / h[:, 2:])

    def transfer(H):
        h = np.hstack([exact[0], np.ones((len(X), 1))]) @ H.T
        return np.median(np.linalg.norm(h[:, :2] / h[:, 2:] - exact[1], axis=1))

    print(
        f"median transfer error of the exact points: ours {transfer(ours.model):.3f}, OpenCV {transfer(theirs):.3f} px"
    )
    assert transfer(ours.model) <= transfer(theirs) * 1.05 and ours.inliers[~bad].mean() > 0.9


def test_triangulation_methods_next_to_opencv(rng):
    x1, x2, _, poses, X = _two_views(rng, outliers=0.0, noise=0.5)
    R1, t1, R2, t2 = poses
    P = [K @ np.hstack([R1, t1[:, None]]), K @ np.hstack([R2, t2[:, None]])]
    pixels = np.stack([x1, x2], axis=1)
    theirs = cv2.triangulatePoints(P[0], P[1], x1.T, x2.T)
    theirs = (theirs[:3] / theirs[3]).T
    errors = {"opencv": np.median(np.linalg.norm(theirs - X, axis=1))}
    for method in ("linear", "midpoint", "nonlinear"):
        errors[method] = np.median(np.linalg.norm(triangulate_points(P, pixels, method=method) - X, axis=1))
    print({k: round(float(v), 5) for k, v in errors.items()})
    assert errors["linear"] <= errors["opencv"] * 1.05 and errors["nonlinear"] <= errors["linear"] * 1.05
    assert errors["midpoint"] < 3 * errors["linear"]


@pytest.mark.parametrize("name", ["dinoSparseRing", "templeSparseRing"])
def test_ring_cameras_give_consistent_epipolar_geometry(shared_data, name):
    scene = ibmgpu.load_scene(shared_data / name)
    for camera in scene.cameras:  # RQ of each P gives back the par file's K, R, t (its R is orthonormal to ~1e-6)
        recovered = ibmgpu.Camera.from_P(7.5 * camera.P)
        np.testing.assert_allclose(recovered.K, camera.K, rtol=1e-5, atol=0.01)  # pixels
        np.testing.assert_allclose(recovered.R, camera.R, atol=1e-5)
        np.testing.assert_allclose(recovered.t, camera.t, atol=1e-5)
    a, b = scene.cameras[0], scene.cameras[3]
    F = fundamental_from_projections(a.P, b.P)
    X = np.random.default_rng(1).uniform(-0.05, 0.05, size=(100, 3))  # around the object at the origin
    x1, _ = a.project(X)
    x2, _ = b.project(X)
    residual = np.abs(np.sum(np.hstack([x2, np.ones((100, 1))]) * (np.hstack([x1, np.ones((100, 1))]) @ F.T), axis=1))
    assert residual.max() < 1e-6 * np.abs(F).sum() * 640**2
    R_true, t_true = relative_pose(a.R, a.t, b.R, b.t)
    E = essential_from_fundamental(F, a.K, b.K)
    R, t, front = recover_pose(E, x1, x2, a.K, b.K)
    assert np.allclose(R, R_true, atol=1e-6) and np.allclose(t, t_true / np.linalg.norm(t_true), atol=1e-6)


class TestBadInput:
    def test_errors(self, rng):
        x = rng.uniform(0, 100, size=(7, 2))
        with pytest.raises(ValueError, match="at least 8"):
            fundamental_8point(x, x)
        with pytest.raises(ValueError, match="at least 4"):
            ransac("homography", x[:3], x[:3])
        line = np.stack([np.arange(20.0), 3 * np.arange(20.0) + 1], axis=1)
        with pytest.raises(ValueError, match="degenerate|RANSAC found no"):
            ransac("homography", line, line + 1)
        with pytest.raises(ValueError, match="threshold must be > 0"):
            ransac("fundamental", rng.normal(size=(20, 2)), rng.normal(size=(20, 2)), threshold=0)
        with pytest.raises(ValueError, match="pixels must be"):
            triangulate_points([np.eye(3, 4)] * 2, np.zeros((5, 3, 2)))


def test_rectified_pair_has_equal_rows(rng):
    from ibmgpu.camera import Camera
    from ibmgpu.geometry import rectify_pair

    R1, t1 = look_at([0.0, -5.0, 0.5], [0.0, 0.0, 0.0])
    R2, t2 = look_at([1.2, -4.8, 0.7], [0.2, 0.1, 0.0])
    left = Camera(K, R1, t1, width=640, height=480)
    right = Camera(K * [[1.02], [1.02], [1]], R2, t2, width=640, height=480)
    pair = rectify_pair(left, right)
    X = rng.uniform(-1, 1, size=(200, 3))
    u1, _ = left.project(X)
    u2, _ = right.project(X)
    r1 = np.hstack([u1, np.ones((200, 1))]) @ pair.H_left.T
    r2 = np.hstack([u2, np.ones((200, 1))]) @ pair.H_right.T
    r1, r2 = r1[:, :2] / r1[:, 2:], r2[:, :2] / r2[:, 2:]
    np.testing.assert_allclose(r1[:, 1], r2[:, 1], atol=1e-6)  # equal rows
    np.testing.assert_allclose(r1, pair.left.project(X)[0], atol=1e-6)
    R, t = relative_pose(pair.left.R, pair.left.t, pair.right.R, pair.right.t)
    assert np.allclose(R, np.eye(3)) and abs(t[1]) < 1e-9 and abs(t[2]) < 1e-9 and t[0] < 0
    disparity = r1[:, 0] - r2[:, 0]
    depth = pair.left.project(X)[1]
    np.testing.assert_allclose(disparity, pair.left.K[0, 0] * np.linalg.norm(t) / depth, rtol=1e-6)
    with pytest.raises(ValueError, match="share a centre"):
        rectify_pair(left, Camera(K, R2, -R2 @ left.center, width=640, height=480))


def test_batched_minimal_fits_equal_the_single_fits(rng):
    from ibmgpu.geometry import fundamental_8point_batch
    from ibmgpu.projective import homography_dlt, homography_dlt_batch

    x1, x2, *_ = _two_views(rng, n=200, outliers=0.3)
    for size, batch_fit, single_fit in (
        (8, fundamental_8point_batch, fundamental_8point),
        (4, homography_dlt_batch, homography_dlt),
    ):
        samples = np.stack([rng.choice(len(x1), size, replace=False) for _ in range(64)])
        s1, s2 = x1[samples], x2[samples]
        s1[3] = s1[3, :1]  # coincident points: refused by the single fit
        s2[5, :, 1] = 2.0 * s2[5, :, 0] + 1.0  # collinear targets: a rank-deficient system
        models, ok = batch_fit(s1, s2)
        for i in range(len(samples)):
            try:
                single = single_fit(s1[i], s2[i])
            except ValueError:
                assert not ok[i]
                continue
            assert ok[i]
            batched = models[i] / np.linalg.norm(models[i])
            single = single / np.linalg.norm(single)
            sign = np.sign(np.vdot(batched, single))
            np.testing.assert_allclose(sign * batched, single, atol=1e-10, rtol=0)
        assert not ok[3] and ok.sum() >= len(samples) - 2


@pytest.mark.parametrize("n", [8, 20, 31, 32, 500])
def test_ransac_samples_are_distinct_and_uniform(n):
    """Minimal samples: ``size`` distinct indices in 0..n-1 per row, every index drawn equally often (a chi-square
    test at the 1e-4 level on 40 000 samples), on both sides of the sampler's switch at n = 4 size."""
    from scipy.stats import chisquare

    from ibmgpu.geometry import _draw_samples

    rng = np.random.default_rng(1)
    samples = np.concatenate([_draw_samples(rng, n, 8, 256) for _ in range(157)])
    assert samples.shape == (157 * 256, 8) and samples.min() >= 0 and samples.max() < n
    ordered = np.sort(samples, axis=1)
    assert np.all(ordered[:, 1:] != ordered[:, :-1])
    counts = np.bincount(samples.ravel(), minlength=n)
    if n > 8:  # n = 8: every sample is all the indices
        assert chisquare(counts).pvalue > 1e-4
