"""Self-calibration: per-view focal lengths and a metric upgrade from a projective reconstruction.

The absolute dual quadric, linear method (Pollefeys, Koch & Van Gool 1999; Pollefeys et al. 2002; Hartley &
Zisserman sec. 19.3): every camera images the absolute dual quadric ``Omega*`` (4x4, symmetric, rank 3) as the
dual image of the absolute conic, ``omega*_i = P_i Omega* P_i^T ~ K_i K_i^T``. With zero skew, unit aspect and
the principal point at the origin, ``K_i K_i^T = diag(f_i^2, f_i^2, 1)``, so each view gives four equations
linear in the 10 entries of ``Omega*``::

    omega*_12 = 0,   omega*_13 = 0,   omega*_23 = 0,   omega*_11 - omega*_22 = 0

and three views in general motion fix ``Omega*`` up to scale (12 equations, 9 unknowns). The focal lengths are
allowed to differ from view to view.

Conventions and steps:

1. Image normalisation (the principal point goes to the origin, focals become ~1, which balances the
   equations): pixels ``x`` become ``N x`` with ``N = [[1/s, 0, -cx/s], [0, 1/s, -cy/s], [0, 0, 1]]``, the
   principal point ``(cx, cy)`` the image centre ``((W - 1) / 2, (H - 1) / 2)`` unless given, and
   ``s = W + H`` (Pollefeys' choice). Cameras become ``N P_i``.
2. Space preconditioning: a 4x4 ``G`` making the stacked cameras' columns orthonormal (so a badly scaled
   projective frame does not spoil the SVD); each camera scaled to unit norm.
3. The 4V x 10 system is solved by SVD, twice, the second time with each view's rows divided by its
   ``omega*_33`` from the first (Pollefeys' reweighting: all views count alike whatever their projective scale).
   Its singular values say when the motion is critical: a second-smallest singular value near zero (relative
   to the largest) means a family of solutions (measured: pure translation, rotation about the optical axis,
   a turntable ring of views about one fixed axis), and the call is refused with an InputError.
4. Rank 3 is enforced by dropping the eigenvalue of least magnitude (the sign of ``Omega*`` chosen so that
   most of the other three are positive); those three must then all be positive, else no real metric upgrade exists.
   ``Omega* = H diag(1, 1, 1, 0) H^T`` gives the rectifying homography ``H``; ``P_i H`` are metric cameras.
5. Optional Levenberg-Marquardt refinement (:func:`ibmgpu.optimize.levenberg_marquardt`) of the minimal
   parameters, the first view's focal length and the plane at infinity (4 unknowns), on the same constraints
   made scale-free (off-diagonal entries over the roots of their diagonal ones, differences of diagonal entries
   over their sums; dividing by ``omega*_33`` alone favours small focals): it keeps rank 3 and the form of
   ``Omega*`` exactly while it fits.

One camera (``same_focal=True``): the linear system with the focal known (``omega*_11 = omega*_22 = f^2
omega*_33`` added) from a few starting focals, each refined with every view's focal tied to the first, the least
cost kept; this also solves the turntable (a ring of views), critical for varying focals.

The Kruppa equations are the alternative; the dual quadric is used because it is linear for varying focal
lengths (Kruppa's are quadratic in the unknown ``omega*``, one pair of views at a time, and have extra
degeneracies), gives the plane at infinity and the metric cameras in the same step, and its singular values
give a direct test of critical motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import rq_decompose
from .errors import InputError
from .optimize import levenberg_marquardt, numeric_jacobian
from .views import as_array, check_flag, check_number, check_numbers

CRITICAL_RATIO = 1e-7
"""The linear system's second-smallest / largest singular value under which the motion counts as critical."""

CRITICAL_RATIO_SAME_FOCAL = 1e-4
"""With one focal length: the refinement's Jacobian smallest / largest singular value under which the motion counts
as critical (measured: pure translation 2e-6, rotation about the optical axis 7e-6; general motion 1e-3,
turntables 2e-2)."""

_UPPER = [(j, k) for j in range(4) for k in range(j, 4)]  # the 10 unknowns of the symmetric Omega*


@dataclass(frozen=True)
class SelfCalibration:
    """The result of :func:`self_calibrate`.

    Attributes:
        focals: (V,) float64, each view's focal length in pixels (all the same with ``same_focal``).
        intrinsics: (V, 3, 3) float64, ``K_i`` of the metric cameras (RQ of their left 3x3 block), pixels.
        cameras: (V, 3, 4) float64, metric cameras ``P_i H`` in pixels, each scaled so its left block has a
            positive determinant; world frame = the input's up to the similarity and the mirror image that
            cameras alone cannot fix (cheirality needs points).
        rectification: (4, 4) float64, ``H``: the input cameras times ``H`` are metric; points map by ``H^-1``.
        dual_quadric: (4, 4) float64, ``Omega*`` (rank 3, unit Frobenius norm) in the input's projective frame
            and normalised image coordinates (see ``normalisation``).
        normalisation: (3, 3) float64, ``N`` taking pixels to the normalised image coordinates used.
        singular_values: (10,) float64, of the weighted linear system (descending, unit largest).
        criticality: float, near 0 for a critical motion: ``singular_values[-2]`` (refused under
            :data:`CRITICAL_RATIO`), or with ``same_focal`` the smallest / largest singular value of the
            refinement's Jacobian (refused under :data:`CRITICAL_RATIO_SAME_FOCAL`).
        refined: whether the Levenberg-Marquardt refinement ran.
    """

    focals: np.ndarray
    intrinsics: np.ndarray
    cameras: np.ndarray
    rectification: np.ndarray
    dual_quadric: np.ndarray
    normalisation: np.ndarray
    singular_values: np.ndarray
    criticality: float
    refined: bool


def image_normalisation(image_size, principal_point=None) -> np.ndarray:
    """(3, 3) ``N`` moving pixels to self-calibration coordinates: the principal point (default the image centre
    ``((W - 1) / 2, (H - 1) / 2)``) to the origin, then a division by ``W + H``."""
    width, height = check_numbers(image_size, "image_size", 2, "(width, height) in pixels")
    check_number(width, "image_size width", above=0, unit="pixels")
    check_number(height, "image_size height", above=0, unit="pixels")
    if principal_point is None:
        cx, cy = (width - 1.0) / 2.0, (height - 1.0) / 2.0
    else:
        cx, cy = check_numbers(principal_point, "principal_point", 2, "(cx, cy) in pixels")
    s = width + height
    return np.array([[1.0 / s, 0.0, -cx / s], [0.0, 1.0 / s, -cy / s], [0.0, 0.0, 1.0]])


def _check_cameras(cameras) -> np.ndarray:
    P = as_array(cameras, "cameras")
    if P.dtype == object or not (np.issubdtype(P.dtype, np.number) or P.dtype == bool):
        raise InputError("cameras must be a (V, 3, 4) array of projective camera matrices (numbers)")
    P = P.astype(np.float64)
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise InputError(f"cameras must be (V, 3, 4) projective camera matrices, got shape {P.shape}")
    if len(P) < 3:
        raise InputError(
            f"self-calibration with varying focal lengths needs at least 3 views (4 equations each for the 9 "
            f"degrees of freedom of the absolute dual quadric), got {len(P)}: add views"
        )
    if not np.all(np.isfinite(P)):
        raise InputError("cameras must be finite (no NaN or infinity)")
    ranks = [np.linalg.matrix_rank(p, tol=1e-12 * max(np.abs(p).max(), 1e-300)) for p in P]
    if min(ranks) < 3:
        raise InputError(f"camera {int(np.argmin(ranks))} has rank {min(ranks)} < 3: not a projective camera")
    return P


def _camera_centres(P: np.ndarray) -> np.ndarray:
    """(V, 4) unit homogeneous centres (null vectors), sign fixed by the largest entry."""
    centres = np.linalg.svd(P)[2][:, -1, :]
    signs = np.sign(centres[np.arange(len(P)), np.argmax(np.abs(centres), axis=1)])
    return centres * signs[:, None]


def _check_centres(P: np.ndarray) -> None:
    centres = _camera_centres(P)
    if np.linalg.matrix_rank(centres, tol=1e-9) < 2:
        raise InputError(
            "all cameras share one centre (pure rotation): a projective reconstruction, and so this "
            "self-calibration, needs translation between the views; calibrate rotating cameras from the "
            "inter-image homographies instead"
        )


def _omega_coefficients(P: np.ndarray) -> np.ndarray:
    """(V, 3, 3, 10): ``omega*_i[a, b]`` as a row in the unknowns ``_UPPER`` of Omega*, for cameras (V, 3, 4)."""
    # omega*_ab = sum_jk P_aj P_bk Omega_jk; symmetric Omega: the (j, k) and (k, j) terms share one unknown
    outer = np.einsum("vaj,vbk->vabjk", P, P)
    sym = outer + np.swapaxes(outer, -1, -2)
    return np.stack([sym[..., j, k] if j != k else outer[..., j, k] for j, k in _UPPER], axis=-1)


def _constraint_rows(P: np.ndarray) -> np.ndarray:
    """(V, 4, 10): per view the rows of omega*_12, omega*_13, omega*_23 and omega*_11 - omega*_22."""
    coeff = _omega_coefficients(P)
    return np.stack([coeff[:, 0, 1], coeff[:, 0, 2], coeff[:, 1, 2], coeff[:, 0, 0] - coeff[:, 1, 1]], axis=1)


def _preconditioned(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``G`` (4, 4) making the stacked cameras' columns orthonormal, and the cameras ``P G`` at unit norm."""
    _, s, Vt = np.linalg.svd(P.reshape(-1, 4), full_matrices=False)
    G = Vt.T / s
    Pg = P @ G
    return G, Pg / np.linalg.norm(Pg, axis=(1, 2), keepdims=True)


def _symmetric(x: np.ndarray) -> np.ndarray:
    Omega = np.zeros((4, 4))
    for value, (j, k) in zip(x, _UPPER, strict=True):
        Omega[j, k] = Omega[k, j] = value
    return Omega


def _omega33(P: np.ndarray, Omega: np.ndarray) -> np.ndarray:
    return np.einsum("vj,jk,vk->v", P[:, 2], Omega, P[:, 2])


def dual_quadric_linear(cameras) -> tuple[np.ndarray, np.ndarray]:
    """The linear absolute dual quadric from V >= 3 cameras (V, 3, 4) in normalised image coordinates (principal
    point at the origin): ``Omega*`` (4, 4) (unit Frobenius norm, not yet rank 3)
    and the (10,) singular values (descending, unit largest) of the weighted system. Its sign is the one that
    makes most views' ``omega*_33`` positive; :func:`self_calibrate` fixes it by the eigenvalues once rank 3.

    Raises InputError for a critical motion (second-smallest singular value under :data:`CRITICAL_RATIO`).
    """
    P = _check_cameras(cameras)
    _check_centres(P)
    # precondition space: G makes the stacked cameras' columns orthonormal; Omega* = G Omega' G^T
    G, Pg = _preconditioned(P)
    rows = _constraint_rows(Pg)
    weights = np.ones(len(P))
    for _ in range(2):  # Pollefeys' reweighting by omega*_33 of the previous solution
        A = (rows / weights[:, None, None]).reshape(-1, 10)
        _, singular, Vt10 = np.linalg.svd(A)
        Omega_g = _symmetric(Vt10[-1])
        omega33 = _omega33(Pg, Omega_g)
        if np.count_nonzero(omega33 < 0) > len(P) / 2:
            Omega_g, omega33 = -Omega_g, -omega33
        if np.any(omega33 <= 0):
            break  # no consistent weights: keep the unweighted solution's diagnosis
        weights = omega33
    singular = singular / singular[0]
    if singular[-2] < CRITICAL_RATIO:
        raise InputError(
            f"critical motion for self-calibration: the absolute dual quadric is not unique (second-smallest "
            f"singular value {singular[-2]:.1e} < {CRITICAL_RATIO:.0e}): pure translation, rotation about the "
            "optical axis only, or a turntable (a ring of views rotating about one fixed axis) leaves the focal "
            "lengths ambiguous: add views rotating about another axis, or give the focal length"
        )
    Omega = G @ Omega_g @ G.T
    return Omega / np.linalg.norm(Omega), singular


def _has_metric_upgrade(Omega: np.ndarray) -> bool:
    """Whether the three eigenvalues of Omega* of largest magnitude share one sign (its rank-3 part is PSD up to
    sign: a real rectifying homography exists)."""
    values = np.linalg.eigvalsh(Omega)
    top = values[np.argsort(-np.abs(values))[:3]]
    return bool(np.all(top > 0) or np.all(top < 0))


def _rank3(Omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest rank-3 ``Omega*`` (least-magnitude eigenvalue dropped) and ``H`` with Omega* = H Ĩ H^T."""
    values, vectors = np.linalg.eigh(Omega)
    order = np.argsort(-np.abs(values))
    values, vectors = values[order], vectors[:, order]
    if np.count_nonzero(values[:3] < 0) >= 2:  # Omega* is known up to scale and sign
        values = -values
    if np.any(values[:3] <= 0):
        raise InputError(
            "no real metric upgrade: the absolute dual quadric is not positive semidefinite (eigenvalues "
            f"{np.array2string(values, precision=3)}); the projective cameras are too noisy, the principal point "
            "is far from the one assumed, or the motion is close to critical"
        )
    H = np.column_stack([vectors[:, :3] * np.sqrt(values[:3]), vectors[:, 3]])
    return (vectors[:, :3] * values[:3]) @ vectors[:, :3].T, H


def _refine(
    P: np.ndarray, Omega: np.ndarray, same_focal: bool, focal_start: float | None = None
) -> tuple[np.ndarray, float, float]:
    """LM on (log f_1, plane at infinity p) in the frame where P_1 = [I | 0], with ``omega*_11 / omega*_33 = f_1^2``
    in every view too when ``same_focal`` (each residual scale-free: off-diagonal entries over the roots of their
    diagonal ones, differences of diagonal entries over their sums), from ``Omega`` (its focal, or
    ``focal_start`` in normalised units): the refined rank-3 Omega*, the final cost and the smallest / largest
    singular value of the residuals' Jacobian at the solution (near 0: the minimum is not isolated)."""
    centre = np.linalg.svd(P[0])[2][-1]
    F = np.linalg.inv(np.vstack([P[0], centre]))  # P_1 F = [I | 0]
    Pf = P @ F
    Pf /= np.linalg.norm(Pf, axis=(1, 2), keepdims=True)
    Of = np.linalg.inv(F) @ Omega @ np.linalg.inv(F).T  # Omega* in F's frame
    w1 = Of[:3, :3]
    focal1 = np.sqrt(max((w1[0, 0] + w1[1, 1]) / (2 * w1[2, 2]), 1e-12)) if focal_start is None else focal_start
    p = -np.linalg.lstsq(w1, Of[:3, 3], rcond=None)[0]

    def quadric(x: np.ndarray) -> np.ndarray:
        K1K1 = np.diag([np.exp(2 * x[0]), np.exp(2 * x[0]), 1.0])
        a = -K1K1 @ x[1:]
        return np.block([[K1K1, a[:, None]], [a[None, :], np.array([[x[1:] @ K1K1 @ x[1:]]])]])

    def residuals(x: np.ndarray) -> np.ndarray:
        w = np.einsum("vaj,jk,vbk->vab", Pf[1:], quadric(x), Pf[1:])
        d = np.sqrt(np.maximum(np.diagonal(w, axis1=1, axis2=2), 1e-300))  # w is PSD: a correlation-like scale
        r = [w[:, 0, 1] / (d[:, 0] * d[:, 1]), w[:, 0, 2] / (d[:, 0] * d[:, 2]), w[:, 1, 2] / (d[:, 1] * d[:, 2])]
        r.append((w[:, 0, 0] - w[:, 1, 1]) / (w[:, 0, 0] + w[:, 1, 1]))
        if same_focal:
            f2w33 = np.exp(2 * x[0]) * w[:, 2, 2]
            r.append((w[:, 0, 0] - f2w33) / (w[:, 0, 0] + f2w33))
        return np.concatenate(r)

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # LM refuses the non-finite steps
        fit = levenberg_marquardt(residuals, np.concatenate([[np.log(focal1)], p]), max_iterations=100)
        jacobian = numeric_jacobian(residuals, fit.x, residuals(fit.x))
    if not np.all(np.isfinite(jacobian)):
        return F @ quadric(fit.x) @ F.T, np.inf, 0.0
    singular = np.linalg.svd(jacobian, compute_uv=False)
    return F @ quadric(fit.x) @ F.T, fit.cost, float(singular[-1] / singular[0])


SAME_FOCAL_STARTS = np.geomspace(0.1, 3, 12)
"""Focal lengths (normalised units: times W + H pixels) from which the one-focal refinement starts."""


def _same_focal_solution(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """One focal length for all views: from each of :data:`SAME_FOCAL_STARTS`, the linear dual quadric with that
    focal known (``omega*_11 = omega*_22 = f^2 omega*_33`` in each view besides the zero constraints), then the
    refinement; the solution of least cost: Omega* (4, 4), the (10,) singular values of its linear start and the
    Jacobian ratio (see :func:`_refine`)."""
    G, Pg = _preconditioned(P)
    coeff = _omega_coefficients(Pg)
    zeros = np.stack([coeff[:, 0, 1], coeff[:, 0, 2], coeff[:, 1, 2]], axis=1)
    best = None
    for focal in SAME_FOCAL_STARTS:
        diagonal = np.stack([coeff[:, 0, 0], coeff[:, 1, 1]], axis=1) - focal**2 * coeff[:, 2:3, 2]
        _, singular, Vt = np.linalg.svd(np.concatenate([zeros, diagonal], axis=1).reshape(-1, 10))
        Omega, cost, ratio = _refine(P, G @ _symmetric(Vt[-1]) @ G.T, True, focal)
        if best is None or cost < best[0]:
            best = (cost, Omega, singular / singular[0], ratio)
    return best[1] / np.linalg.norm(best[1]), best[2], best[3]


def self_calibrate(
    cameras, image_size, *, principal_point=None, same_focal: bool = False, refine: bool = True
) -> SelfCalibration:
    """Focal lengths and metric cameras from V >= 3 projective cameras by the absolute dual quadric.

    Args:
        cameras: (V, 3, 4) float64 projective cameras in pixels (any common projective frame, any per-camera scale
            and sign), e.g. from :func:`ibmgpu.cameras_from_trifocal` plus resection.
        image_size: (width, height) in pixels, common to the views.
        principal_point: (cx, cy) in pixels, assumed for every view; default the image centre.
        same_focal: one focal length for every view (one camera, no zoom): the linear system with the focal
            known, for each of a few starting focals, then the refinement with every view's focal tied to the
            first; the least-cost solution.
            It solves the turntable (a ring of views, critical for varying focals), exactly without noise.
        refine: Levenberg-Marquardt refinement after the linear solution (see the module docstring); always
            on with ``same_focal``.

    Assumes zero skew, unit aspect ratio and the principal point given; the focal lengths may vary unless
    ``same_focal``.

    Raises:
        InputError: fewer than 3 views, bad shapes or values, a pure rotation, a critical motion, or no real
            metric upgrade (noise too large).
    """
    same_focal = check_flag(same_focal, "same_focal")
    refine = check_flag(refine, "refine")
    N = image_normalisation(image_size, principal_point)
    P = _check_cameras(cameras)
    Pn = N @ P
    Pn /= np.linalg.norm(Pn, axis=(1, 2), keepdims=True)
    refine = refine or same_focal
    if same_focal:
        _check_centres(P)
        Omega, singular, criticality = _same_focal_solution(Pn)
        if criticality < CRITICAL_RATIO_SAME_FOCAL:
            raise InputError(
                f"critical motion for self-calibration with one focal length: the solution is not isolated "
                f"(Jacobian singular value ratio {criticality:.1e} < {CRITICAL_RATIO_SAME_FOCAL:.0e}); pure "
                "translation or rotation about the optical axis leaves the focal length ambiguous: add views "
                "rotating about another axis, or give the focal length"
            )
    else:
        Omega, singular = dual_quadric_linear(Pn)
        criticality = float(singular[-2])
        if refine:
            Omega = _refine(Pn, _rank3(Omega)[0], False)[0]
    Omega, H = _rank3(Omega)
    norm = np.linalg.norm(Omega)
    Omega, H = Omega / norm, H / np.sqrt(norm)
    omega = np.einsum("vaj,jk,vbk->vab", Pn, Omega, Pn)
    if np.any(omega[:, 2, 2] <= 0) or np.any(omega[:, 0, 0] + omega[:, 1, 1] <= 0):
        raise InputError("no real metric upgrade: some view's image of the absolute conic is not positive")
    scale = N[0, 0]
    focals = np.sqrt((omega[:, 0, 0] + omega[:, 1, 1]) / (2 * omega[:, 2, 2])) / scale
    if same_focal:  # the refinement's one focal, exact in the first view by its parametrisation
        focals = np.full(len(P), focals[0])
    metric = np.linalg.inv(N) @ Pn @ H
    intrinsics, metric_cameras = [], []
    for camera in metric:
        K, _, factor = rq_decompose(camera[:, :3])
        intrinsics.append(K)
        metric_cameras.append(camera / factor)
    return SelfCalibration(
        focals=focals,
        intrinsics=np.array(intrinsics),
        cameras=np.array(metric_cameras),
        rectification=H,
        dual_quadric=Omega,
        normalisation=N,
        singular_values=singular,
        criticality=criticality,
        refined=refine,
    )


def focal_from_self_calibration(cameras, image_size, *, principal_point=None, same_focal: bool = True) -> float:
    """One focal length in pixels (the median of :func:`self_calibrate`'s per-view focals) from V >= 3 projective
    cameras (V, 3, 4): an initial focal for structure from motion when no EXIF focal exists (one camera, so
    ``same_focal`` by default). Raises InputError as :func:`self_calibrate` does (the caller then falls back to its
    prior). :func:`ibmgpu.sfm` with ``focal="self"`` calls it on image triplets
    (:mod:`ibmgpu.structure_from_motion.self_calibrated_focal`) and uses the median only where they agree: from one
    real triplet's projective cameras (templeSparseRing 6-8, dinoSparseRing 6-8, ~22 degree steps, not bundle
    adjusted) it gave 766 and 746 px against calibrated 1520 and 3310; a synthetic replica (3 ring views 22 degrees
    apart, 1520 px, 0.3 px noise) gives a median 410 px, 1472 px at 45 degree steps: too weak a triplet."""
    result = self_calibrate(cameras, image_size, principal_point=principal_point, same_focal=same_focal)
    return float(np.median(result.focals))
