"""Two-view geometry and triangulation (Hartley & Zisserman ch. 9-12): F by the normalised 8-point algorithm, H
by the normalised DLT, both inside RANSAC whose hypotheses are scored in batches by data-parallel kernels; E from F
and K, its four poses and the cheirality test; epipoles and epipolar lines; triangulation from N views (linear,
midpoint, nonlinear). Kernel contract: :mod:`ibmgpu.kernels.numpy.geometry`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from . import backends
from .errors import InputError
from .kernels.contract import MODEL_KINDS, TRIANGULATION_METHODS
from .kernels.numpy.geometry import model_errors
from .projective import (
    homogeneous,
    homography_dlt,
    homography_dlt_batch,
    normalising_transform,
    normalising_transforms,
    null_vector,
    null_vectors,
)
from .views import as_array, check_choice, check_number

Model = Literal["fundamental", "homography"]
MINIMAL = {"fundamental": 8, "homography": 4}


def _check_pairs(x1, x2, minimum: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    x1, x2 = np.asarray(x1, np.float64), np.asarray(x2, np.float64)
    if x1.shape != x2.shape or x1.ndim != 2 or x1.shape[1] != 2:
        raise InputError(f"correspondences must be two (N, 2) arrays of one shape, got {x1.shape}, {x2.shape}")
    if len(x1) < minimum:
        raise InputError(f"{what} needs at least {minimum} correspondences, got {len(x1)}")
    if not (np.all(np.isfinite(x1)) and np.all(np.isfinite(x2))):
        raise InputError("correspondences must be finite")
    return x1, x2


def _matrix(value, name: str, shape: tuple[int, int], hint: str = "") -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``, else InputError naming ``name`` (and ``hint``)."""
    hint = f" ({hint})" if hint else ""
    if value is None or isinstance(value, str | bytes):
        raise InputError(f"{name} must be a {shape[0]}x{shape[1]} array of numbers{hint}, got {value!r}")
    array = as_array(value, name)
    if array.dtype.kind not in "biuf":
        raise InputError(f"{name} must be a {shape[0]}x{shape[1]} array of numbers{hint}, got {array.dtype} values")
    array = array.astype(np.float64)
    if array.shape != shape:
        raise InputError(f"{name} must have shape {shape}{hint}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name} contains NaN or infinity: pass a finite {shape[0]}x{shape[1]} matrix")
    return array


def _intrinsics(value, name: str) -> np.ndarray:
    """A finite, invertible (3, 3) intrinsic matrix, else InputError."""
    K = _matrix(value, name, (3, 3), "the intrinsic matrix; np.eye(3) for normalised coordinates")
    if abs(np.linalg.det(K)) <= 1e-12 * max(np.abs(K).max(), 1e-300) ** 3:
        raise InputError(f"{name} is singular: an intrinsic matrix must be invertible (focal lengths non-zero)")
    return K


def _seed(value):
    """RANSAC's ``seed``: None, a whole number >= 0, or a NumPy Generator / SeedSequence."""
    if value is None or isinstance(value, np.random.Generator | np.random.SeedSequence):
        return value
    return check_number(value, "seed", at_least=0, whole=True)


def fundamental_8point(x1, x2) -> np.ndarray:
    """(3, 3) F with ``x2^T F x1 = 0`` from N >= 8 pairs: normalised 8-point, rank 2 enforced, ``|F| = 1``."""
    x1, x2 = _check_pairs(x1, x2, 8, "the 8-point algorithm")
    T1, T2 = normalising_transform(x1), normalising_transform(x2)
    a, b = homogeneous(x1) @ T1.T, homogeneous(x2) @ T2.T
    A = np.einsum("ni,nj->nij", b, a).reshape(len(a), 9)
    F = null_vector(A, 9, "the fundamental matrix (points on a plane or a line?)").reshape(3, 3)
    U, singular, Vt = np.linalg.svd(F)
    F = U @ np.diag([singular[0], singular[1], 0.0]) @ Vt
    F = T2.T @ F @ T1
    return F / np.linalg.norm(F)


def fundamental_8point_batch(x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fundamental_8point` for B samples of N >= 8 pairs at once, ``x1`` and ``x2`` (B, N, 2), in batched
    NumPy (one SVD for the systems, one for rank 2): (B, 3, 3) F with ``|F| = 1`` and a (B,) mask, False where
    :func:`fundamental_8point` would refuse the sample (coincident points, a rank-deficient system) or the result is
    not finite; those rows of F are meaningless."""
    x1, x2 = np.asarray(x1, np.float64), np.asarray(x2, np.float64)
    T1, ok1 = normalising_transforms(x1)
    T2, ok2 = normalising_transforms(x2)
    a = homogeneous(x1) @ np.swapaxes(T1, -1, -2)
    b = homogeneous(x2) @ np.swapaxes(T2, -1, -2)
    A = np.einsum("...ni,...nj->...nij", b, a).reshape(*a.shape[:-1], 9)
    f, ok = null_vectors(A, 9)
    U, singular, Vt = np.linalg.svd(f.reshape(*f.shape[:-1], 3, 3))
    singular[..., 2] = 0.0
    F = np.swapaxes(T2, -1, -2) @ ((U * singular[..., None, :]) @ Vt) @ T1
    with np.errstate(divide="ignore", invalid="ignore"):
        F = F / np.linalg.norm(F, axis=(-2, -1), keepdims=True)
    ok &= ok1 & ok2 & np.all(np.isfinite(F), axis=(-2, -1))
    return F, ok


def _fit(model: Model, x1, x2) -> np.ndarray:
    return fundamental_8point(x1, x2) if model == "fundamental" else homography_dlt(x1, x2)


def _fit_batch(model: Model, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """The non-degenerate models of B minimal samples (B, s, 2), in sample order: (M <= B, 3, 3)."""
    fit = fundamental_8point_batch if model == "fundamental" else homography_dlt_batch
    models, ok = fit(x1, x2)
    return models[ok]


@dataclass
class RansacResult:
    """model: (3, 3) refit on the inliers; inliers: (N,) bool; iterations: hypotheses drawn; errors: (N,)
    squared Sampson / transfer errors under the model."""

    model: np.ndarray
    inliers: np.ndarray
    iterations: int
    errors: np.ndarray


def ransac(
    model: Model,
    x1,
    x2,
    *,
    threshold: float = 1.0,
    confidence: float = 0.999,
    max_iterations: int = 10_000,
    batch: int = 256,
    seed: int | None = 0,
    backend: str = "auto",
    device: str = "cpu",
) -> RansacResult:
    """Robust F or H: minimal samples drawn ``batch`` at a time and scored together (inliers under ``threshold``
    pixels, ties broken by the MSAC cost), the iteration count adapted to the best inlier ratio so far
    (``log(1 - confidence) / log(1 - w^s)``), then a refit on the inliers, repeated while the inlier set grows;
    a homography is finally refined on its inliers' transfer error.

    Raises:
        ValueError: too few or non-finite correspondences, a bad threshold or confidence, no non-degenerate sample.
    """
    model = check_choice(model, "model", tuple(MINIMAL))
    size = MINIMAL[model]
    x1, x2 = _check_pairs(x1, x2, size, f"RANSAC for a {model}")
    threshold = check_number(threshold, "threshold", above=0, unit="(pixels)")
    confidence = check_number(confidence, "confidence", above=0, below=1)
    max_iterations = check_number(max_iterations, "max_iterations", at_least=1, whole=True)
    batch = check_number(batch, "batch", at_least=1, whole=True, unit="(hypotheses scored together)")
    seed = _seed(seed)
    score = backends.resolve("score_hypotheses", backends.choose_backend(backend, device, "RANSAC"), device)
    rng = np.random.default_rng(seed)
    n = len(x1)
    best, best_key, needed, drawn = None, (-1, -np.inf), max_iterations, 0
    while drawn < min(needed, max_iterations):
        count = min(batch, max_iterations - drawn)
        samples = _draw_samples(rng, n, size, count)
        models = _fit_batch(model, x1[samples], x2[samples])  # degenerate samples: drawn, not scored
        drawn += count
        if not len(models):
            continue
        counts, costs = score(models, x1, x2, MODEL_KINDS[model], threshold)
        i = int(np.lexsort((costs, -counts))[0])  # most inliers, then lowest cost
        if (counts[i], -costs[i]) > best_key:
            # local optimisation (LO-RANSAC, Chum, Matas & Kittler 2003): a new best sample's model is refitted to
            # its inliers, and the refit competes in its place (a minimal sample's model is noisy, its refit not)
            candidate, inliers = _refit_while_growing(model, models[i], x1, x2, threshold)
            errors = model_errors(candidate[None], x1, x2, MODEL_KINDS[model])[0]
            key = (int(inliers.sum()), -float(np.minimum(errors, threshold**2).sum()))
            sample_key = (int(counts[i]), -float(costs[i]))
            candidate, key = (candidate, key) if key > sample_key else (models[i], sample_key)
            if key > best_key:
                best, best_key = candidate, key
                needed = _iterations_needed(best_key[0] / n, size, confidence)
    if best is None or best_key[0] < size:
        raise InputError(f"RANSAC found no {model} supported by {size} correspondences: check the matches")
    best, inliers = _refit_while_growing(model, best, x1, x2, threshold)
    if model == "homography":
        best = refine_homography(best, x1[inliers], x2[inliers])
    errors = model_errors(best[None], x1, x2, MODEL_KINDS[model])[0]
    return RansacResult(best, inliers, drawn, errors)


def _refit_while_growing(model: Model, fit: np.ndarray, x1, x2, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """``fit`` refitted to its inliers (under ``threshold`` pixels) while the consensus grows, at most 10 times,
    and the last model's inliers (N,) bool; a refit that loses inliers, or inliers that are degenerate alone,
    end it."""
    inliers = model_errors(fit[None], x1, x2, MODEL_KINDS[model])[0] < threshold**2
    for _ in range(10):
        try:
            refit = _fit(model, x1[inliers], x2[inliers])
        except ValueError:
            break
        grown = model_errors(refit[None], x1, x2, MODEL_KINDS[model])[0] < threshold**2
        if grown.sum() < inliers.sum():
            break
        fit, stable, inliers = refit, np.array_equal(grown, inliers), grown
        if stable:
            break
    return fit, inliers


def _draw_samples(rng: np.random.Generator, n: int, size: int, count: int) -> np.ndarray:
    """``count`` minimal samples (count, size) of distinct indices below ``n``, each uniform over the size-subsets:
    for ``n`` much larger than ``size`` whole rows of uniform draws, the rows with a repeated index drawn again;
    else the ``size`` smallest of ``n`` uniform keys per row."""
    if n < 4 * size:  # repeats would be common: keys (count x n values, n small here)
        return np.argpartition(rng.random((count, n)), size - 1, axis=1)[:, :size]
    samples = rng.integers(0, n, (count, size))
    while True:
        ordered = np.sort(samples, axis=1)
        repeated = np.flatnonzero(np.any(ordered[:, 1:] == ordered[:, :-1], axis=1))
        if not len(repeated):
            return samples
        samples[repeated] = rng.integers(0, n, (len(repeated), size))


def refine_homography(H: np.ndarray, x1, x2) -> np.ndarray:
    """H refined by Levenberg-Marquardt on the transfer error ``|x2 - H x1|`` (``H[2, 2] = 1``)."""
    from .optimize import levenberg_marquardt

    h1 = homogeneous(np.asarray(x1, np.float64))

    def residuals(h):
        mapped = h1 @ np.append(h, 1.0).reshape(3, 3).T
        return (mapped[:, :2] / mapped[:, 2:] - x2).ravel()

    H = H / H[2, 2]
    return np.append(levenberg_marquardt(residuals, H.ravel()[:8]).x, 1.0).reshape(3, 3)


def _iterations_needed(inlier_ratio: float, size: int, confidence: float) -> int:
    good = inlier_ratio**size
    if good <= 0:
        return np.iinfo(np.int64).max
    if good >= 1:
        return 1
    return int(np.ceil(np.log(1 - confidence) / np.log(1 - good)))


# ---- epipolar geometry and poses -------------------------------------------------------------------------------


def epipoles(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous epipoles (3,) of image 1 (``F e1 = 0``) and image 2 (``F^T e2 = 0``), unit norm."""
    _, _, Vt = np.linalg.svd(F)
    _, _, Ut = np.linalg.svd(F.T)
    return Vt[-1], Ut[-1]


def epipolar_lines(F: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """(N, 3) lines ``l2 = F x1`` in image 2 for points (N, 2) of image 1, scaled so that (a, b) is a unit normal
    (then ``l . (u, v, 1)`` is a signed distance in pixels)."""
    lines = homogeneous(np.asarray(x1, np.float64)) @ F.T
    return lines / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)


def essential_from_fundamental(F: np.ndarray, K1: np.ndarray, K2: np.ndarray) -> np.ndarray:
    """E = K2^T F K1 projected onto the essential matrices (two equal singular values, one zero), ``|E| = 1``."""
    E = K2.T @ F @ K1
    U, singular, Vt = np.linalg.svd(E)
    sigma = (singular[0] + singular[1]) / 2
    E = U @ np.diag([sigma, sigma, 0.0]) @ Vt
    return E / np.linalg.norm(E)


def decompose_essential(E: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four (R, t) with ``E ~ [t]x R`` (t unit): (R1, t), (R1, -t), (R2, t), (R2, -t)."""
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = U[:, 2]
    return [(U @ W @ Vt, t), (U @ W @ Vt, -t), (U @ W.T @ Vt, t), (U @ W.T @ Vt, -t)]


def recover_pose(E: np.ndarray, x1, x2, K1: np.ndarray, K2: np.ndarray, *, backend: str = "auto", device="cpu"):
    """The pose (R, t) of camera 2 relative to camera 1 (``x_2 = R x_1 + t``, |t| = 1) among E's four: the one
    that puts the most triangulated correspondences in front of both cameras (cheirality). Returns R, t and the
    (N,) mask of points in front."""
    E = _matrix(E, "E", (3, 3), "the essential matrix")
    singular = np.linalg.svd(E, compute_uv=False)
    if not singular[1] > 1e-9 * singular[0]:
        raise InputError("E has rank < 2: an essential matrix has two equal non-zero singular values; check E")
    K1, K2 = _intrinsics(K1, "K1"), _intrinsics(K2, "K2")
    x1, x2 = _check_pairs(x1, x2, 1, "pose recovery")
    P1 = K1 @ np.hstack([np.eye(3), np.zeros((3, 1))])
    best = None
    for R, t in decompose_essential(E):
        P2 = K2 @ np.hstack([R, t[:, None]])
        X = triangulate_points([P1, P2], np.stack([x1, x2], axis=1), backend=backend, device=device)
        front = np.isfinite(X).all(axis=1)
        front[front] &= (X[front, 2] > 0) & ((X[front] @ R.T + t)[:, 2] > 0)
        if best is None or front.sum() > best[2].sum():
            best = (R, t, front)
    return best


# ---- triangulation -------------------------------------------------------------------------------------------


Triangulation = Literal["linear", "midpoint", "nonlinear"]


def triangulate_points(
    projections: Sequence[np.ndarray],
    pixels: np.ndarray,
    visible: np.ndarray | None = None,
    *,
    method: Triangulation = "linear",
    backend: str = "auto",
    device: str = "cpu",
    iterations: int = 10,
) -> np.ndarray:
    """(N, 3) world points from their pixels (N, V, 2) in V views with projections (V, 3, 4) (or
    :class:`~ibmgpu.Camera` objects, whose ``P`` is taken).

    ``method``: "linear" (DLT), "midpoint" (the point nearest all back-projected rays, least squares), or
    "nonlinear" (``iterations`` Gauss-Newton steps on the reprojection error from the linear solution); one
    kernel thread per point in every case.
    ``visible`` (N, V) bool: which views see each point (default all). NaN for points seen fewer than twice.
    """
    from .camera import Camera

    if isinstance(projections, Camera | str | bytes) or not hasattr(projections, "__len__"):
        raise InputError(f"projections must be a sequence of (3, 4) matrices or Cameras, got {projections!r}")
    if len(projections) < 2:
        raise InputError(f"triangulation needs at least 2 views, got {len(projections)} projections")
    P = np.stack(
        [
            _matrix(p.P if isinstance(p, Camera) else p, f"projections[{view}]", (3, 4), "a projection matrix")
            for view, p in enumerate(projections)
        ]
    )
    pixels = as_array(pixels, "pixels")
    if pixels.dtype.kind not in "iuf":
        raise InputError(f"pixels must be an (N, V, 2) array of numbers, got {pixels.dtype} values")
    pixels = pixels.astype(np.float64)
    if pixels.ndim != 3 or pixels.shape[1:] != (len(P), 2):
        raise InputError(f"pixels must be (N, {len(P)}, 2) for {len(P)} views, got {pixels.shape}")
    if visible is None:
        visible = np.ones(pixels.shape[:2], bool)
    else:
        visible = as_array(visible, "visible")
        if visible.shape != pixels.shape[:2]:
            raise InputError(
                f"visible must be (N, V) = {pixels.shape[:2]} (which views see each point), got {visible.shape}"
            )
        if visible.dtype.kind != "b" and not (visible.dtype.kind in "iuf" and np.isin(visible, (0, 1)).all()):
            raise InputError("visible must be an (N, V) array of True / False (or 0 / 1)")
        visible = visible.astype(bool)
    if not np.all(np.isfinite(pixels[visible])):
        raise InputError("pixels contain NaN or infinity where visible: mark such views not visible")
    method = check_choice(method, "method", tuple(TRIANGULATION_METHODS))
    iterations = check_number(iterations, "iterations", at_least=0, at_most=1000, whole=True)
    name = backends.choose_backend(backend, device, "triangulation")
    triangulate = backends.resolve("triangulate", name, device)
    return triangulate(P, pixels, visible.astype(np.uint8), TRIANGULATION_METHODS[method], int(iterations))


def fundamental_from_projections(P1: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """F (``x2^T F x1 = 0``, unit norm) of two projection matrices: ``[e2]x P2 P1^+`` with ``e2 = P2 C1``."""
    _, _, Vt = np.linalg.svd(P1)
    C1 = Vt[-1]  # the first camera's centre, P1 C1 = 0
    e2 = P2 @ C1
    cross = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
    F = cross @ P2 @ np.linalg.pinv(P1)
    return F / np.linalg.norm(F)


def relative_pose(R1: np.ndarray, t1: np.ndarray, R2: np.ndarray, t2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with ``x_2 = R x_1 + t`` for two world-to-camera poses."""
    R = R2 @ R1.T
    return R, t2 - R @ t1


# ---- rectification ---------------------------------------------------------------------------------------------


@dataclass
class RectifiedPair:
    """A calibrated pair made row-aligned (Fusiello, Trucco & Verri 2000).

    Attributes:
        left, right: the rectified cameras: one K, one R, centres unchanged, the baseline along the new x axis.
        H_left, H_right: (3, 3) maps from original to rectified pixels (``cv2.warpPerspective`` takes them).
        size: (width, height) of the rectified images (those of the left view).
    """

    left: object
    right: object
    H_left: np.ndarray
    H_right: np.ndarray
    size: tuple[int, int]

    def warp(self, left_image: np.ndarray, right_image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The two images resampled into the rectified views (bilinear)."""
        import cv2

        return (
            cv2.warpPerspective(np.ascontiguousarray(left_image), self.H_left, self.size, flags=cv2.INTER_LINEAR),
            cv2.warpPerspective(np.ascontiguousarray(right_image), self.H_right, self.size, flags=cv2.INTER_LINEAR),
        )


def rectify_pair(left, right) -> RectifiedPair:
    """Rotate two calibrated cameras about their centres so that their image rows are epipolar lines.

    The new x axis is the baseline (left to right centre), y is orthogonal to it and to the left camera's old
    optical axis, z completes the frame; both get the mean of the two K (no skew), with the principal point moved
    so that the two image centres land, on average, at the rectified centre. Disparity is then ``u_left -
    u_right`` on equal rows.

    Raises:
        ValueError: coincident centres, a baseline along the optical axis, or a mirror-image camera.
    """
    from .camera import Camera

    for name, camera in (("left", left), ("right", right)):
        if not isinstance(camera, Camera):
            raise InputError(f"{name} must be an ibmgpu.Camera (Camera(K, R, t, width=, height=)), got {camera!r}")
    if left.image_size is None:
        raise InputError("the left camera has no image size: build it with width= and height=")
    if left.cheirality < 0 or right.cheirality < 0:
        raise InputError("rectification needs proper cameras (a mirror-image calibration has cheirality -1)")
    baseline = right.center - left.center
    if np.linalg.norm(baseline) <= 1e-12 * max(1.0, np.linalg.norm(left.center)):
        raise InputError("the two cameras share a centre: there is no baseline to rectify along")
    x = baseline / np.linalg.norm(baseline)
    y = np.cross(left.R[2], x)
    if np.linalg.norm(y) < 1e-6:
        raise InputError("the baseline is along the optical axis: the epipoles are inside the images")
    y /= np.linalg.norm(y)
    R = np.stack([x, y, np.cross(x, y)])
    K = (left.K + right.K) / 2
    K[0, 1] = 0.0
    width, height = left.image_size
    centre = np.array([(width - 1) / 2, (height - 1) / 2, 1.0])
    shifts = []
    for camera in (left, right):  # where each old image centre lands under the new K: move it to the centre
        moved = K @ R @ camera.R.T @ np.linalg.solve(camera.K, centre)
        shifts.append(centre[:2] - moved[:2] / moved[2])
    K[:2, 2] += np.mean(shifts, axis=0)
    new = [Camera(K, R, -R @ camera.center, width=width, height=height) for camera in (left, right)]
    H = [K @ R @ camera.R.T @ np.linalg.inv(camera.K) for camera in (left, right)]
    return RectifiedPair(new[0], new[1], H[0] / H[0][2, 2], H[1] / H[1][2, 2], (width, height))
