"""Two-view geometry reference, float64: scoring many model hypotheses against all correspondences at once.

All three backends share this contract (module ``geometry``, same names and arguments):

- ``score_hypotheses(models, x1, x2, kind, threshold)``: ``models`` (M, 3, 3) float64 fundamental matrices
  (``kind`` 0: error = Sampson distance squared, ``(x2^T F x1)^2 / ((F x1)_1^2 + (F x1)_2^2 + (F^T x2)_1^2 +
  (F^T x2)_2^2)``) or homographies (``kind`` 1: error = squared transfer distance ``|x2 - H x1|^2``, infinite
  when ``H x1`` is at infinity); ``x1``, ``x2`` (N, 2) pixels. A correspondence is an inlier of a model when its
  error is below ``threshold^2`` (``threshold`` in pixels). Returns ``counts`` (M,) int32 inliers and ``costs``
  (M,) float64, the MSAC cost ``sum min(error, threshold^2)`` (ties in the count are broken by the cost).
- ``triangulate(P, pixels, visible, method, iterations)``: ``P`` (V, 3, 4), ``pixels`` (N, V, 2), ``visible``
  (N, V) uint8; each point from its visible views. ``method`` 0, linear (DLT, inhomogeneous X_w = 1): the
  least-squares solution of ``(u P_3 - P_1) X = 0``, ``(v P_3 - P_2) X = 0``, each row scaled to unit norm;
  1, midpoint: the point nearest (least squares) to the back-projected rays, ``sum (I - d d^T) (X - C) = 0``
  with C the centres and d the unit ray directions ``M^-1 (u, v, 1)``; 2, nonlinear: the linear solution then
  ``iterations`` Gauss-Newton steps on the reprojection error (a step whose normal matrix is singular is
  skipped). Returns (N, 3) float64, NaN for points seen in fewer than 2 views or whose system is singular
  (``|det| <= SINGULAR |trace|^3`` for the 3 x 3 normal matrix). The codes of ``kind`` and ``method`` and the
  thresholds are in ``kernels/contract.py``.
"""

import numpy as np

from ..contract import AT_INFINITY, FUNDAMENTAL, LINEAR, MIDPOINT, NONLINEAR, SINGULAR


def model_errors(models, x1, x2, kind):
    """(M, N) squared errors of every correspondence under every model (module docstring)."""
    models = np.asarray(models, np.float64)
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    mapped = np.einsum("mij,nj->mni", models, h1)  # F x1 or H x1
    if kind == FUNDAMENTAL:
        back = np.einsum("mji,nj->mni", models, h2)  # F^T x2
        numerator = np.einsum("mni,ni->mn", mapped, h2) ** 2
        denominator = mapped[..., 0] ** 2 + mapped[..., 1] ** 2 + back[..., 0] ** 2 + back[..., 1] ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(denominator > 0, numerator / denominator, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = mapped[..., :2] / mapped[..., 2:3]
        error = np.sum((projected - x2[None]) ** 2, axis=2)
    return np.where(np.abs(mapped[..., 2]) > AT_INFINITY, error, np.inf)


def score_hypotheses(models, x1, x2, kind, threshold, *, device="cpu"):
    """Inlier counts (M,) int32 and MSAC costs (M,) float64 of M models on N correspondences."""
    errors = model_errors(models, np.asarray(x1, np.float64), np.asarray(x2, np.float64), kind)
    limit = float(threshold) ** 2
    return np.sum(errors < limit, axis=1).astype(np.int32), np.sum(np.minimum(errors, limit), axis=1)


def _solvable(A, enough):
    trace = np.einsum("nii->n", A)
    return enough & (np.abs(np.linalg.det(A)) > SINGULAR * np.abs(trace) ** 3)


def _solve(A, b, ok):
    out = np.full((len(A), 3), np.nan)
    out[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return out


def triangulate(P, pixels, visible, method=LINEAR, iterations=10, *, device="cpu"):
    """(N, 3) triangulation of N points over the views where ``visible`` (module docstring)."""
    P = np.asarray(P, np.float64)
    pixels = np.asarray(pixels, np.float64)
    visible = np.asarray(visible).astype(bool)
    enough = visible.sum(axis=1) >= 2
    if method == MIDPOINT:
        M, p4 = P[:, :, :3], P[:, :, 3]
        centres = -np.linalg.solve(M, p4[..., None])[..., 0]  # (V, 3)
        homogeneous = np.concatenate([pixels, np.ones((*pixels.shape[:2], 1))], axis=2)
        rays = np.einsum("vij,nvj->nvi", np.linalg.inv(M), homogeneous)
        rays /= np.linalg.norm(rays, axis=2, keepdims=True)
        projector = (np.eye(3)[None, None] - np.einsum("nvi,nvj->nvij", rays, rays)) * visible[..., None, None]
        A = projector.sum(axis=1)
        return _solve(A, np.einsum("nvij,vj->ni", projector, centres), _solvable(A, enough))
    rows_u = pixels[..., 0:1] * P[None, :, 2] - P[None, :, 0]  # (N, V, 4)
    rows_v = pixels[..., 1:2] * P[None, :, 2] - P[None, :, 1]
    rows = np.concatenate([rows_u, rows_v], axis=1)
    weight = np.concatenate([visible, visible], axis=1).astype(np.float64)
    rows = rows / np.maximum(np.linalg.norm(rows, axis=2, keepdims=True), 1e-300) * weight[..., None]
    A = np.einsum("nki,nkj->nij", rows, rows)  # (N, 4, 4) normal matrix
    X = _solve(A[:, :3, :3], -A[:, :3, 3], _solvable(A[:, :3, :3], enough))
    if method == NONLINEAR:
        ok = np.isfinite(X).all(axis=1)
        for _ in range(iterations):
            h = np.einsum("vij,nj->nvi", P, np.hstack([np.where(ok[:, None], X, 0.0), np.ones((len(X), 1))]))
            w = h[..., 2:3]
            predicted = h[..., :2] / np.where(w != 0, w, 1.0)
            residual = (predicted - pixels) * visible[..., None]  # (N, V, 2)
            J = (P[None, :, :2, :3] - predicted[..., None] * P[None, :, 2:3, :3]) / np.where(w != 0, w, 1.0)[..., None]
            J = J * visible[..., None, None]
            JtJ = np.einsum("nvki,nvkj->nij", J, J)
            Jtr = np.einsum("nvki,nvk->ni", J, residual)
            step = _solvable(JtJ, ok)
            X[step] -= np.linalg.solve(JtJ[step], Jtr[step][..., None])[..., 0]
    return X
