"""Tomasi-Kanade affine factorization (Tomasi & Kanade 1992; weak perspective: Poelman & Kanade 1997).

Model: point ``p`` seen in frame ``f`` projects to ``x_fp = scale_f * R_f[:2] @ S_p + t_f`` (an affine camera: the
first two rows of a world-to-camera rotation, a scale, an image translation), with image y down like every ibmgpu
camera. Orthographic cameras have ``scale_f = 1``, so the shape is in pixels; weak-perspective (scaled
orthographic) cameras take the first frame's scale as 1, so the shape is in the first frame's pixels.

The steps, as in the paper: subtract each frame's centroid (the translation), stack the 2F x P measurement matrix
``W``, truncate its SVD to rank 3 (``W ~ M S``), then upgrade the affine factors to metric ones: ``L = Q Q^T``
from the linear constraints on each frame's two rows of ``M Q`` (orthonormal rows; for weak perspective equal
norms and orthogonal), ``Q`` by Cholesky, ``M <- M Q``, ``S <- Q^-1 S``, and a rotation that makes the first
frame's camera the identity. Each frame's rows are then orthonormalised (nearest rotation), and the shape is
refitted to those cameras by least squares, so :meth:`Factorization.reproject` gives exactly the reported
``reprojection_rms``.

Reflection (Necker reversal): an affine camera cannot tell a shape from its mirror image in depth. With
``D = diag(1, 1, -1)``, the shape ``D S`` seen by the rotations ``D R_f D`` gives the very same images, and the
first frame stays the identity. :func:`factorization` returns one of the two (the one its Cholesky factor gives:
arbitrary); :meth:`Factorization.reflected` returns the other. Perspective cues (or more than affine cameras) are
needed to choose.

Initialising a perspective sequence (:meth:`Factorization.perspective_initialisation`): a weak-perspective camera
of scale ``s_f`` is a perspective camera of focal length ``focal`` whose centroid distance is ``D_f = focal / s_f``
(up to the scale of the whole scene: frame 0's distance is taken as 1, so the points are ``shape / focal``). The
affine rotation ``R_f`` is that of a *virtual* camera looking straight at the centroid; the real camera sees the
centroid at ``t_f``, along the unit ray ``d_f = normalise(((t_f - c) / focal, 1))``, and is that virtual camera
turned by ``A_f^T``, the smallest rotation taking ``e_z`` to ``d_f`` (the image change this makes near ``t_f`` is
of second order in the ray's angle, which the affine model does not see): ``R = A_f^T R_f``, ``t = D_f d_f``.
The Necker reversal is resolved by bundle-adjusting both twins and keeping the one with the smaller reprojection
error: the unadjusted perspective reprojection error is no test (its residuals are the weak-perspective
approximation's, of the same order as the perspective cue: in sequences like the tests' it preferred the mirror
image in 14 of 15 at distances of 1.5 to 3 object sizes, 1 of 5 at 10).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..views import as_array, check_choice, check_number, check_numbers
from .bundle import INTRINSIC_NAMES, BundleProblem, BundleResult, Fixed, bundle_adjust

Model = Literal["orthographic", "weak_perspective"]
Missing = Literal["refuse", "complete_block"]
Reflection = Literal["adjust", "keep", "reflect"]

_MIN_FRAMES = 3  # two affine views leave a one-parameter family of shapes (Huang & Lee 1989): the metric step fails
_MIN_POINTS = 4  # four non-coplanar points span the rank-3 space of the centred measurements
_RANK_GAP = 1e-9  # sigma_3 / sigma_1 below this: the centred measurements have rank < 3 (coplanar points, no motion)
_METRIC_RANK = 1e-9  # a singular value of the metric constraint system below this share of the largest: degenerate
_REFLECTION = np.diag([1.0, 1.0, -1.0])
# the mirror twin's extra squared error after adjustment, in units of the kept one's per-coordinate noise variance,
# below which the choice is reported as uncertain (a 5-sigma margin for one discrete choice)
_DECISIVE = 25.0


@dataclass(frozen=True, eq=False)
class Factorization:
    """Affine cameras and shape from point tracks (see the module docstring for the model and the conventions).

    Attributes:
        model: "orthographic" or "weak_perspective".
        rotations: (F, 3, 3) float64 world-to-camera rotations, rows ``(m_f, n_f, m_f x n_f)``; frame 0's is the
            identity.
        scales: (F,) float64 image scale of each frame (all 1 for orthographic; frame 0's is 1).
        translations: (F, 2) float64 pixels, each frame's centroid of the tracked points (where the shape's centroid,
            the world origin, projects).
        shape: (P, 3) float64 points, centroid at the origin; pixels (orthographic) or frame 0's pixels (weak
            perspective).
        singular_values: (min(2F, P),) float64 singular values of the centred measurement matrix, largest first;
            a good rank-3 fit has a large gap after the third.
        residual_rms: pixels, root mean square over the F x P observations of the 2-D distance between the
            measurement and the rank-3 affine fit (the best any affine model does): ``sqrt(sum(sv[3:]^2) / (F P))``.
        reprojection_rms: pixels, the same for the metric cameras and shape returned (>= ``residual_rms``; equal
            for noise-free tracks).
        frames: (F,) int64 indices into the input frames of the frames used (all of them unless tracks had missing
            entries and ``missing="complete_block"``).
        points: (P,) int64 indices into the input points of the points used.
        warnings: what went less than right, one sentence each, each starting with "warning:" (the metric
            constraints gave an indefinite ``L``; missing entries were left out).
    """

    model: Model
    rotations: np.ndarray
    scales: np.ndarray
    translations: np.ndarray
    shape: np.ndarray
    singular_values: np.ndarray
    residual_rms: float
    reprojection_rms: float
    frames: np.ndarray
    points: np.ndarray
    warnings: tuple[str, ...] = field(default=())

    @property
    def affine_cameras(self) -> np.ndarray:
        """(F, 2, 4) float64 affine projection matrices ``[scale_f R_f[:2] | t_f]``: ``x = A @ [X, 1]`` in pixels."""
        return affine_cameras_from(self.rotations, self.scales, self.translations)

    def reproject(self, points: np.ndarray | None = None) -> np.ndarray:
        """Pixels of ``points`` ((N, 3) float64, the shape's frame; default: :attr:`shape`) in every frame.

        Returns:
            (F, N, 2) float64 pixels.
        """
        points = self.shape if points is None else np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise InputError(f"points must have shape (N, 3), got {points.shape}")
        return reproject(self.affine_cameras, points)

    def reflected(self) -> Factorization:
        """The Necker twin: shape ``D S`` and rotations ``D R_f D`` with ``D = diag(1, 1, -1)``; same images."""
        return Factorization(
            model=self.model,
            rotations=_REFLECTION @ self.rotations @ _REFLECTION,
            scales=self.scales,
            translations=self.translations,
            shape=self.shape @ _REFLECTION,
            singular_values=self.singular_values,
            residual_rms=self.residual_rms,
            reprojection_rms=self.reprojection_rms,
            frames=self.frames,
            points=self.points,
            warnings=self.warnings,
        )

    def perspective_initialisation(
        self,
        tracks: np.ndarray,
        focal: float,
        *,
        principal_point: tuple[float, float] | None = None,
        image_size: tuple[int, int] | None = None,
        reflection: Reflection = "adjust",
    ) -> PerspectiveInitialisation:
        """Perspective cameras and points to start bundle adjustment from (the module docstring gives the model).

        Args:
            tracks: (F', P', 2) float64 pixels, the tracks this factorization was computed from (its
                :attr:`frames` x :attr:`points` block is used, and must have no missing entry).
            focal: focal length in pixels (> 0), the same in every frame.
            principal_point: ``(cx, cy)`` pixels; default the image centre ``((width - 1) / 2, (height - 1) / 2)``
                (pixel centres at integers), which needs ``image_size``.
            image_size: ``(width, height)`` pixels, for the default principal point.
            reflection: how the Necker reversal is resolved. "adjust": bundle-adjust both twins (squared loss,
                intrinsics fixed, the default gauge) and keep the one with the smaller reprojection RMS; "keep" or
                "reflect": take this factorization or its :meth:`reflected` twin as they are (no adjustment).

        Returns:
            :class:`PerspectiveInitialisation`; world frame: origin at the shape's centroid, frame 0's centroid
            distance 1.

        Raises:
            InputError: a focal length that is not a positive number, no principal point or image size, tracks that
                do not hold this factorization's block, or an unknown ``reflection``.

        How far it holds (the tests: a 1 x 1 x 1 cube of 100 points, 10 frames over a 40 degree arc, each camera
        turned ~3 degrees off the object, focal 800 px, 0.3 px noise): the initial rotations are 0.4-0.8 degrees
        from the truth at a camera distance of 10 object sizes, 0.9-1.6 at 3 and 3.7-5.7 at 1, and adjustment from
        them reaches the optimum that adjustment from the true cameras reaches, at every distance tried. The limit
        met is cheirality: the initial depths are ``D_f`` plus the relief, which stays positive while the object's
        depth extent is below its distance; at 1 object size (the nearest corner 0.13 sizes away) a few
        observations start behind their camera (a warning says how many) and bundle adjustment leaves them out,
        which leaves their points where the initialisation put them if no observation of theirs is used. Far away
        (100 object sizes) the twins fit equally well and a warning says the reflection is uncertain.
        """
        focal = float(check_number(focal, "focal", above=0, unit="pixels"))
        reflection = check_choice(reflection, "reflection", ("adjust", "keep", "reflect"))
        centre = _principal_point(principal_point, image_size)
        pixels = _block(tracks, self.frames, self.points)
        intrinsics = np.array([focal, centre[0], centre[1], 0.0, 0.0])
        twins = {"keep": (self,), "reflect": (self.reflected(),), "adjust": (self, self.reflected())}[reflection]
        trials: list[tuple[np.ndarray, np.ndarray, BundleProblem, BundleResult | None]] = []
        for twin in twins:
            poses, points = _perspective_poses(twin, focal, centre)
            problem = _bundle_problem(poses, intrinsics, points, pixels)
            adjusted = None
            if reflection == "adjust":
                adjusted = bundle_adjust(problem, loss="squared", fix=Fixed(intrinsics=INTRINSIC_NAMES))
            trials.append((poses, points, problem, adjusted))
        warnings = list(self.warnings)
        rms = (np.nan, np.nan)
        kept = 0 if reflection != "reflect" else 1
        if reflection == "adjust":
            rms = tuple(float(np.sqrt(np.nanmean(trial[3].residual_norms ** 2))) for trial in trials)
            kept = int(rms[1] < rms[0])
            best, other = trials[kept][3], trials[1 - kept][3]
            used = int(best.used.sum())
            variance = 2.0 * best.final_cost / (2 * used)  # per coordinate: cost = 1/2 sum |r|^2
            if 2.0 * (other.final_cost - best.final_cost) < _DECISIVE * variance:
                warnings.append(
                    f"warning: the Necker reversal is uncertain: after adjustment the kept twin's reprojection RMS is "
                    f"{rms[kept]:.3g} px over {used} observations, the mirror image's {rms[1 - kept]:.3g} px over "
                    f"{int(other.used.sum())}: the tracks hold little perspective (a distant or shallow object)"
                )
            if not best.converged:
                warnings.append(
                    f"warning: the adjustment of the kept twin stopped at its iteration limit ({best.iterations}), "
                    f"reprojection RMS {rms[kept]:.3g} px"
                )
        poses, points, problem, adjusted = trials[kept if reflection == "adjust" else 0]
        behind = int(np.count_nonzero(_depths(poses, points) <= 0))
        if behind:
            warnings.append(
                f"warning: {behind} of {pixels.shape[0] * pixels.shape[1]} observations are behind their camera in "
                "the initialisation (the object's depth extent is comparable with its distance, beyond weak "
                "perspective); bundle adjustment leaves them out"
            )
        return PerspectiveInitialisation(
            poses=poses,
            points=points,
            intrinsics=intrinsics,
            problem=problem,
            reflected=bool(kept),
            adjusted=adjusted,
            adjusted_rms=rms,
            frames=self.frames,
            point_indices=self.points,
            warnings=tuple(warnings),
        )


@dataclass(frozen=True, eq=False)
class PerspectiveInitialisation:
    """Perspective cameras and points from a factorization, in :mod:`bundle`'s conventions (world-to-camera
    ``x_cam = R X + t``, camera along +z, image y down, pixel centres at integers).

    Attributes:
        poses: (F, 6) float64 axis-angle rotation (radians) then translation t (world units) of each frame used
            (row i is input frame ``frames[i]``).
        points: (P, 3) float64 world points (row j is input point ``point_indices[j]``); world units: frame 0's
            distance to the points' centroid, the origin.
        intrinsics: (5,) float64 ``f, cx, cy, k1, k2`` = ``focal, cx, cy, 0, 0``.
        problem: :class:`BundleProblem` of these poses, one intrinsics row, these points and all F x P observations
            (frame-major), ready for :func:`bundle_adjust`.
        reflected: True when the Necker twin (:meth:`Factorization.reflected`) was kept.
        adjusted: with ``reflection="adjust"``, the kept twin's :class:`BundleResult` (squared loss, intrinsics
            fixed); else None.
        adjusted_rms: pixels, the reprojection RMS after adjustment of (this factorization, its twin) over the
            observations each adjustment used; NaN when not adjusted.
        frames: (F,) int64 input frames used (the factorization's).
        point_indices: (P,) int64 input points used (the factorization's ``points``).
        warnings: the factorization's, then what went less than right here, each starting with "warning:".
    """

    poses: np.ndarray
    points: np.ndarray
    intrinsics: np.ndarray
    problem: BundleProblem
    reflected: bool
    adjusted: BundleResult | None
    adjusted_rms: tuple[float, float]
    frames: np.ndarray
    point_indices: np.ndarray
    warnings: tuple[str, ...] = field(default=())


def _principal_point(principal_point, image_size) -> np.ndarray:
    """(2,) float64 principal point: the one given, else the centre of ``image_size``."""
    if principal_point is not None:
        return np.array(check_numbers(principal_point, "principal_point", 2, "(cx, cy) in pixels"))
    if image_size is None:
        raise InputError(
            "perspective_initialisation needs the principal point: pass principal_point=(cx, cy) or "
            "image_size=(width, height) for the image centre"
        )
    width, height = check_numbers(image_size, "image_size", 2, "(width, height) in pixels")
    check_number(width, "image_size width", above=0, unit="pixels")
    check_number(height, "image_size height", above=0, unit="pixels")
    return np.array([(width - 1.0) / 2.0, (height - 1.0) / 2.0])


def _block(tracks, frames: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(F, P, 2) float64 the factorized block of ``tracks``, InputError unless it is there and complete."""
    tracks = _check_tracks(tracks)
    if tracks.shape[0] <= frames.max() or tracks.shape[1] <= points.max():
        raise InputError(
            f"tracks {tracks.shape} do not hold the factorization's frames (up to {frames.max()}) and points (up to "
            f"{points.max()}): pass the tracks it was computed from"
        )
    block = tracks[np.ix_(frames, points)]
    if np.isnan(block).any():
        raise InputError(
            "tracks has missing (NaN) entries in the factorization's frames x points block: pass the tracks it was "
            "computed from"
        )
    return block


def _perspective_poses(twin: Factorization, focal: float, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 6) poses and (P, 3) points of one twin (module docstring: ``R = A_f^T R_f``, ``t = D_f d_f``)."""
    rays = np.concatenate([(twin.translations - centre) / focal, np.ones((len(twin.scales), 1))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    # A_f^T: the smallest rotation taking e_z to d_f (Rodrigues with v = e_z x d_f, cos = d_f[2] > 0)
    v = np.stack([-rays[:, 1], rays[:, 0], np.zeros(len(rays))], axis=1)
    skew = np.zeros((len(rays), 3, 3))
    skew[:, 0, 2], skew[:, 1, 2], skew[:, 2, 0], skew[:, 2, 1] = v[:, 1], -v[:, 0], -v[:, 1], v[:, 0]
    turn = np.eye(3) + skew + skew @ skew / (1.0 + rays[:, 2])[:, None, None]
    rotations = turn @ twin.rotations
    distances = 1.0 / twin.scales
    poses = np.concatenate([Rotation.from_matrix(rotations).as_rotvec(), distances[:, None] * rays], axis=1)
    return poses, twin.shape / focal


def _bundle_problem(poses: np.ndarray, intrinsics: np.ndarray, points: np.ndarray, pixels: np.ndarray) -> BundleProblem:
    """All F x P observations of ``pixels`` (F, P, 2), frame-major, with one shared intrinsics row."""
    n_frames, n_points = pixels.shape[:2]
    return BundleProblem(
        poses=poses,
        intrinsics=intrinsics[None],
        points=points,
        pose_index=np.repeat(np.arange(n_frames, dtype=np.int32), n_points),
        intrinsic_index=np.zeros(n_frames * n_points, np.int32),
        point_index=np.tile(np.arange(n_points, dtype=np.int32), n_frames),
        pixels=pixels.reshape(-1, 2),
    )


def _depths(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(F, P) camera-frame depths of every point in every pose."""
    rotations = Rotation.from_rotvec(poses[:, :3]).as_matrix()
    return np.einsum("fj,pj->fp", rotations[:, 2], points) + poses[:, None, 5]


def affine_cameras_from(rotations: np.ndarray, scales: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """Affine projection matrices from factors.

    Args:
        rotations: (F, 3, 3) float64 world-to-camera rotations (only the first two rows are used).
        scales: (F,) float64 image scales.
        translations: (F, 2) float64 pixels.

    Returns:
        (F, 2, 4) float64 ``[scale_f R_f[:2] | t_f]``.
    """
    rotations, scales, translations = (np.asarray(a, dtype=np.float64) for a in (rotations, scales, translations))
    frames = len(rotations)
    if rotations.shape != (frames, 3, 3) or scales.shape != (frames,) or translations.shape != (frames, 2):
        raise InputError(
            f"rotations (F, 3, 3), scales (F,) and translations (F, 2) must agree, got {rotations.shape}, "
            f"{scales.shape}, {translations.shape}"
        )
    return np.concatenate([scales[:, None, None] * rotations[:, :2], translations[:, :, None]], axis=2)


def reproject(cameras: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Project points with affine cameras.

    Args:
        cameras: (F, 2, 4) float64 affine projection matrices (:func:`affine_cameras_from`).
        points: (N, 3) float64 points.

    Returns:
        (F, N, 2) float64 pixels ``A_f @ [X, 1]``.
    """
    cameras, points = np.asarray(cameras, dtype=np.float64), np.asarray(points, dtype=np.float64)
    return np.einsum("fij,nj->fni", cameras[:, :, :3], points) + cameras[:, None, :, 3]


def _check_tracks(tracks) -> np.ndarray:
    """(F, P, 2) float64 tracks, NaN kept (missing), anything else that is not a finite number refused."""
    array = as_array(tracks, "tracks")
    if array.dtype.kind not in "iuf":
        raise InputError(f"tracks must be an (F, P, 2) array of pixel coordinates (numbers), got {array.dtype}")
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 3 or array.shape[2] != 2:
        raise InputError(f"tracks must have shape (F, P, 2): P points tracked through F frames, got {array.shape}")
    if np.isinf(array).any():
        frame, point = np.argwhere(np.isinf(array))[0][:2]
        raise InputError(f"tracks contains infinity (frame {frame}, point {point}); mark a missing entry with NaN")
    return array


def _largest_complete_block(seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frames and points of a large all-seen block of the (F, P) visibility (greedy: the exact problem, the maximum
    edge biclique, is NP-hard): repeatedly drop the frame or point with the largest share of missing entries."""
    frames, points = np.arange(seen.shape[0]), np.arange(seen.shape[1])
    while len(frames) and len(points):
        block = seen[np.ix_(frames, points)]
        if block.all():
            break
        frame_missing = 1.0 - block.mean(axis=1)
        point_missing = 1.0 - block.mean(axis=0)
        if frame_missing.max() > point_missing.max():
            frames = np.delete(frames, np.argmax(frame_missing))
        else:
            points = np.delete(points, np.argmax(point_missing))
    return frames, points


def _symmetric_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 6) rows g with ``g @ l = a_i^T L b_i`` for the symmetric L with upper entries
    ``l = (L00, L01, L02, L11, L12, L22)``; a, b: (N, 3)."""
    return np.stack(
        [
            a[:, 0] * b[:, 0],
            a[:, 0] * b[:, 1] + a[:, 1] * b[:, 0],
            a[:, 0] * b[:, 2] + a[:, 2] * b[:, 0],
            a[:, 1] * b[:, 1],
            a[:, 1] * b[:, 2] + a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 2],
        ],
        axis=1,
    )


def _metric_matrix(affine: np.ndarray, model: Model) -> np.ndarray:
    """The symmetric L = Q Q^T from the affine motion (2F, 3) (rows m_0, n_0, m_1, n_1, ...).

    Orthographic: least squares of ``m L m^T = n L n^T = 1``, ``m L n^T = 0`` (3F equations, 6 unknowns).
    Weak perspective: the null vector of ``m L m^T - n L n^T = 0``, ``m L n^T = 0`` (2F equations), scaled so that
    frame 0 has ``(m L m^T + n L n^T) / 2 = 1``.
    """
    m, n = affine[0::2], affine[1::2]
    mm, nn, mn = _symmetric_rows(m, m), _symmetric_rows(n, n), _symmetric_rows(m, n)
    if model == "orthographic":
        system = np.vstack([mm, nn, mn])
        right = np.concatenate([np.ones(2 * len(m)), np.zeros(len(m))])
        needed = 6
    else:
        system = np.vstack([mm - nn, mn])
        needed = 5
    # columns differ in scale (1/sigma per entry of L): equilibrate them so the rank test is about the motion
    column_norms = np.linalg.norm(system, axis=0)
    column_norms[column_norms == 0] = 1.0
    _, singular, right_vectors = np.linalg.svd(system / column_norms, full_matrices=True)
    singular = np.concatenate([singular, np.zeros(6 - len(singular))])
    if singular[needed - 1] < _METRIC_RANK * singular[0]:
        raise InputError(
            f"the frames' motion does not determine the metric upgrade ({model}: the constraint system has rank < "
            f"{needed}, singular values {np.array2string(singular, precision=3)}): the frames hold fewer than three "
            "distinct viewing directions (repeated frames, or frames that differ only by a rotation in the image "
            "plane, add no depth information); add frames seen from other directions"
        )
    if model == "orthographic":
        solution = np.linalg.lstsq(system / column_norms, right, rcond=None)[0] / column_norms
    else:
        solution = right_vectors[-1] / column_norms
        solution /= (mm[0] + nn[0]) @ solution / 2.0
    l00, l01, l02, l11, l12, l22 = solution
    return np.array([[l00, l01, l02], [l01, l11, l12], [l02, l12, l22]])


def _metric_factor(L: np.ndarray, warnings: list[str]) -> np.ndarray:
    """Q with ``Q Q^T = L``: Cholesky, or eigenvalues clamped to a small positive share when L is indefinite."""
    try:
        return np.linalg.cholesky(L)
    except np.linalg.LinAlgError:
        pass
    values, vectors = np.linalg.eigh(L)
    if values[-1] <= 0:
        raise InputError(
            "the metric constraints have no positive definite solution (L's eigenvalues "
            f"{np.array2string(values, precision=3)}): the tracks do not fit the affine camera model"
        )
    floor = 1e-6 * values[-1]
    warnings.append(
        f"warning: the metric matrix L = Q Q^T is not positive definite (eigenvalues "
        f"{np.array2string(values / values[-1], precision=3)} of the largest); the negative ones were clamped to "
        f"{floor / values[-1]:g} of it: the tracks fit the affine model poorly (noise, perspective or outliers)"
    )
    return vectors * np.sqrt(np.maximum(values, floor))


def _nearest_rows(rows: np.ndarray) -> tuple[np.ndarray, float]:
    """The rotation whose first two rows are the orthonormal pair nearest (Frobenius) to ``rows / scale``, and that
    scale: polar decomposition ``rows = U diag(sv) V^T`` -> ``U V^T``, scale ``mean(sv)``."""
    left, singular, right = np.linalg.svd(rows, full_matrices=False)
    orthonormal = left @ right
    rotation = np.vstack([orthonormal, np.cross(orthonormal[0], orthonormal[1])])
    return rotation, float(singular.mean())


def factorization(
    tracks: np.ndarray,
    *,
    model: Model = "orthographic",
    missing: Missing = "refuse",
) -> Factorization:
    """Affine cameras and the shape of points tracked through frames, by Tomasi-Kanade factorization.

    Args:
        tracks: (F, P, 2) float64 pixels ``(u, v)`` of P points in F frames (F >= 3, P >= 4). A missing entry is NaN
            (either coordinate).
        model: "orthographic" (unit scale in every frame: the shape in pixels) or "weak_perspective" (a scale per
            frame, frame 0's = 1).
        missing: what to do with NaN entries. "refuse": every point must be seen in every frame (InputError
            otherwise). "complete_block": factorize a large block of frames x points with no missing entry (chosen
            greedily), report the frames and points used and add a warning.

    Returns:
        :class:`Factorization`; one of the two Necker-reversed solutions (see the module docstring).

    Raises:
        InputError: tracks of the wrong shape or type, infinite, with missing entries (``missing="refuse"``), fewer
            than 3 frames or 4 points, coplanar points or no motion (rank < 3), motion that leaves the metric
            upgrade undetermined (rotation about a single axis), or tracks no affine camera explains.
    """
    model = check_choice(model, "model", ("orthographic", "weak_perspective"))
    missing = check_choice(missing, "missing", ("refuse", "complete_block"))
    tracks = _check_tracks(tracks)
    n_frames, n_points = tracks.shape[:2]
    warnings: list[str] = []
    seen = ~np.isnan(tracks).any(axis=2)
    frames, points = np.arange(n_frames), np.arange(n_points)
    if not seen.all():
        if missing == "refuse":
            frames_missing = np.flatnonzero(~seen.all(axis=1))
            raise InputError(
                f"every point must be seen in every frame: tracks has {int((~seen).sum())} missing (NaN) entries, in "
                f"frames {frames_missing[:10].tolist()}{' ...' if len(frames_missing) > 10 else ''}; drop the "
                'incomplete points or frames, or pass missing="complete_block" to factorize the largest complete '
                "block"
            )
        frames, points = _largest_complete_block(seen)
        warnings.append(
            f"warning: tracks has missing entries: factorized the complete block of {len(frames)} frames x "
            f"{len(points)} points (of {n_frames} x {n_points}); {int(seen.sum()) - len(frames) * len(points)} "
            "observations outside it are unused"
        )
        tracks = tracks[np.ix_(frames, points)]
    n_frames, n_points = tracks.shape[:2]
    if n_frames < _MIN_FRAMES or n_points < _MIN_POINTS:
        block = " (the largest complete block)" if len(warnings) else ""
        raise InputError(
            f"factorization needs at least {_MIN_FRAMES} frames and {_MIN_POINTS} points seen in all of them, got "
            f"{n_frames} frames and {n_points} points{block}: two affine views leave the shape's depth undetermined"
        )

    translations = tracks.mean(axis=1)  # (F, 2)
    centred = tracks - translations[:, None, :]
    measurements = centred.transpose(0, 2, 1).reshape(2 * n_frames, n_points)  # rows u_0, v_0, u_1, v_1, ...
    left, singular, right = np.linalg.svd(measurements, full_matrices=False)
    if singular[0] == 0 or singular[2] < _RANK_GAP * singular[0]:
        raise InputError(
            "the centred tracks have rank < 3 (singular values "
            f"{np.array2string(singular[:4], precision=3)}): the points are coplanar or collinear, or the frames do "
            "not move relative to them; factorization needs a 3-D point set seen from different directions"
        )
    residual_rms = float(np.sqrt(np.sum(singular[3:] ** 2) / (n_frames * n_points)))
    root = np.sqrt(singular[:3])
    affine = left[:, :3] * root  # (2F, 3); the affine shape is root[:, None] * right[:3]

    Q = _metric_factor(_metric_matrix(affine, model), warnings)
    motion = affine @ Q
    first, _ = _nearest_rows(motion[:2])
    motion = motion @ first.T  # frame 0's camera becomes the identity

    rotations = np.empty((n_frames, 3, 3))
    scales = np.ones(n_frames)
    for frame in range(n_frames):
        rotations[frame], scales[frame] = _nearest_rows(motion[2 * frame : 2 * frame + 2])
    scales = np.ones(n_frames) if model == "orthographic" else scales / scales[0]
    cameras = scales[:, None, None] * rotations[:, :2]  # (F, 2, 3)
    # the shape that best explains the tracks with these metric cameras (least squares; centred like the tracks)
    shape = np.linalg.lstsq(cameras.reshape(2 * n_frames, 3), measurements, rcond=None)[0].T
    errors = measurements - cameras.reshape(2 * n_frames, 3) @ shape.T
    reprojection_rms = float(np.sqrt(np.sum(errors**2) / (n_frames * n_points)))
    return Factorization(
        model=model,
        rotations=rotations,
        scales=scales,
        translations=translations,
        shape=shape,
        singular_values=singular,
        residual_rms=residual_rms,
        reprojection_rms=reprojection_rms,
        frames=frames.astype(np.int64),
        points=points.astype(np.int64),
        warnings=tuple(warnings),
    )
