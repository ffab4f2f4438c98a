"""Projective building blocks shared by calibration and two-view geometry (Hartley & Zisserman ch. 4):
homogeneous coordinates, Hartley's normalisation, null vectors of DLT systems, the homography DLT."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def normalising_transform(points: np.ndarray) -> np.ndarray:
    """Hartley's similarity (d+1, d+1) moving (N, d) points to their centroid and mean distance sqrt(d)."""
    points = np.asarray(points, dtype=np.float64)
    d = points.shape[1]
    centre = points.mean(axis=0)
    spread = np.mean(np.linalg.norm(points - centre, axis=1))
    if not np.isfinite(spread) or spread <= 0:
        raise InputError("the points all coincide: no normalisation (and no estimate) is possible")
    scale = np.sqrt(d) / spread
    T = np.eye(d + 1)
    T[:d, :d] *= scale
    T[:d, d] = -scale * centre
    return T


def homogeneous(points: np.ndarray) -> np.ndarray:
    """(N, d + 1): the points with a trailing 1 (for a batch (..., N, d), (..., N, d + 1))."""
    return np.concatenate([points, np.ones((*points.shape[:-1], 1))], axis=-1)


def null_vector(A: np.ndarray, unknowns: int, what: str) -> np.ndarray:
    """The right singular vector of the smallest singular value; refuses a rank-deficient system."""
    _, singular, Vt = np.linalg.svd(A, full_matrices=A.shape[0] < A.shape[1])  # no (M, M) U for a tall A
    if len(singular) < unknowns - 1 or singular[unknowns - 2] <= 1e-10 * singular[0]:
        raise InputError(f"degenerate configuration for {what}: the points do not fix a unique solution")
    return Vt[-1]


def normalising_transforms(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`normalising_transform` for a batch (B, N, d) of point sets at once: (B, d+1, d+1) similarities and a
    (B,) mask, False where a set's points all coincide (its transform is then the identity, not to be used)."""
    points = np.asarray(points, dtype=np.float64)
    d = points.shape[-1]
    centre = points.mean(axis=-2)
    spread = np.mean(np.linalg.norm(points - centre[..., None, :], axis=-1), axis=-1)
    ok = np.isfinite(spread) & (spread > 0)
    scale = np.sqrt(d) / np.where(ok, spread, 1.0)
    T = np.broadcast_to(np.eye(d + 1), (*points.shape[:-2], d + 1, d + 1)).copy()
    T[..., :d, :d] *= scale[..., None, None]
    T[..., :d, d] = -scale[..., None] * np.where(ok[..., None], centre, 0.0)
    return T, ok


def null_vectors(A: np.ndarray, unknowns: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`null_vector` for a batch (B, M, unknowns) of systems in one SVD: (B, unknowns) vectors and a (B,)
    mask, False for a rank-deficient (or non-finite) system, the ones :func:`null_vector` refuses."""
    A = np.asarray(A, dtype=np.float64)
    finite = np.all(np.isfinite(A), axis=(-2, -1))
    A = np.where(finite[..., None, None], A, 0.0)
    if A.shape[-2] == unknowns - 1:
        # a minimal system (RANSAC's samples): the last column of the complete QR of A^T spans A's null space, at a
        # quarter of the SVD's cost; rank < unknowns - 1 shows as a vanishing diagonal entry of R
        Q, R = np.linalg.qr(np.swapaxes(A, -1, -2), mode="complete")
        diagonal = np.abs(np.diagonal(R, axis1=-2, axis2=-1))
        ok = finite & (diagonal.min(axis=-1) > 1e-10 * np.maximum(diagonal.max(axis=-1), 1e-300))
        return Q[..., :, -1], ok
    _, singular, Vt = np.linalg.svd(A, full_matrices=A.shape[-2] < A.shape[-1])
    if singular.shape[-1] < unknowns - 1:
        return Vt[..., -1, :], np.zeros(A.shape[:-2], bool)
    ok = finite & (singular[..., unknowns - 2] > 1e-10 * singular[..., 0])
    return Vt[..., -1, :], ok


def dlt_rows(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The two equations ``target x (M source) = 0`` gives per pair, for the rows of M stacked: (2N, 3 d); for
    (..., N, d) batches of pairs, (..., 2N, 3 d)."""
    zeros = np.zeros_like(source)
    return np.concatenate(
        [
            np.concatenate([zeros, -target[..., 2:3] * source, target[..., 1:2] * source], axis=-1),
            np.concatenate([target[..., 2:3] * source, zeros, -target[..., 0:1] * source], axis=-1),
        ],
        axis=-2,
    )


def normalised_dlt(source: np.ndarray, target: np.ndarray, shape: tuple[int, int], what: str) -> np.ndarray:
    """The ``shape`` matrix M with ``target ~ M source`` (rows of homogeneous points, ``source`` (N, d) and ``target``
    (N, 2)) by Hartley-normalised DLT: normalise both sets, solve the stacked cross-product rows, undo the
    normalisations. ``what`` names the estimate in the error for a degenerate configuration."""
    Ts, Tt = normalising_transform(source), normalising_transform(target)
    A = dlt_rows(homogeneous(source) @ Ts.T, homogeneous(target) @ Tt.T)
    return np.linalg.inv(Tt) @ null_vector(A, shape[0] * shape[1], what).reshape(shape) @ Ts


def homography_dlt(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 3) homography ``target ~ H source`` from N >= 4 point pairs (N, 2), normalised DLT, ``H[2, 2] = 1``."""
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 2:
        raise InputError(f"point pairs must be two (N, 2) arrays of one shape, got {source.shape}, {target.shape}")
    if len(source) < 4:
        raise InputError(f"a homography needs at least 4 point pairs, got {len(source)}")
    if not (np.all(np.isfinite(source)) and np.all(np.isfinite(target))):
        raise InputError("homography point pairs must be finite (no NaN or infinity)")
    H = normalised_dlt(source, target, (3, 3), "a homography (three collinear points?)")
    return H / H[2, 2]


def homography_dlt_batch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`homography_dlt` for B samples of N >= 4 pairs at once, ``source`` and ``target`` (B, N, 2), in batched
    NumPy (one SVD for all): (B, 3, 3) homographies with ``H[2, 2] = 1`` and a (B,) mask, False where
    :func:`homography_dlt` would refuse the sample (coincident points, a rank-deficient system) or the result is not
    finite; those rows of H are meaningless."""
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    Ts, ok_s = normalising_transforms(source)
    Tt, ok_t = normalising_transforms(target)
    A = dlt_rows(homogeneous(source) @ np.swapaxes(Ts, -1, -2), homogeneous(target) @ np.swapaxes(Tt, -1, -2))
    h, ok = null_vectors(A, 9)
    H = np.linalg.inv(Tt) @ h.reshape(*h.shape[:-1], 3, 3) @ Ts
    with np.errstate(divide="ignore", invalid="ignore"):
        H = H / H[..., 2:3, 2:3]
    ok &= ok_s & ok_t & np.all(np.isfinite(H), axis=(-2, -1))
    return H, ok
