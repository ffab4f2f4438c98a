"""Similarity alignment of two reconstructions, and how far one set of cameras is from another.

Structure from motion recovers cameras up to a similarity of the world (scale, rotation, translation). To compare
them with a given calibration, the estimated camera centres are aligned to the reference ones by Umeyama's (1991)
least-squares similarity, and each camera's error is measured in the reference frame.

Convention: a similarity maps estimated-frame points to reference-frame points, ``X_ref = s R X_est + t``. A camera
``x_cam = R_c X_est + t_c`` then sees the reference world as ``x_cam = R_c R^T X_ref + (s t_c - R_c R^T t)`` (its
camera frame scaled by s, which leaves its pixels unchanged): rotations map as ``R_c -> R_c R^T`` and centres as
``c -> s R c + t``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..grid import Volume, VoxelGrid
from ..memory import check_allocation
from ..views import as_points, check_flag

_COLLINEAR = 1e-9  # second singular value of a centred point set below this share of the first: collinear


class Similarity(NamedTuple):
    """``X_ref = scale * rotation @ X_est + translation``; unpacks as ``(s, R, t)``.

    Attributes:
        scale: positive float.
        rotation: (3, 3) float64, det +1.
        translation: (3,) float64, reference-frame units.
    """

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points) -> np.ndarray:
        """(N, 3) float64 points of the estimated frame -> (N, 3) float64 in the reference frame."""
        return self.scale * as_points(points) @ self.rotation.T + self.translation

    def inverse(self) -> Similarity:
        """The similarity from the reference frame back to the estimated one."""
        rotation = self.rotation.T
        return Similarity(1.0 / self.scale, rotation, -rotation @ self.translation / self.scale)

    def apply_camera(self, camera: Camera) -> Camera:
        """The same physical camera (same pixels of the same scene) in the reference frame: ``R_c R^T``, centre
        ``s R c + t`` (see the module docstring); K, image size and cheirality kept."""
        rotation = camera.R @ self.rotation.T
        translation = self.scale * camera.t - rotation @ self.translation
        return Camera(
            camera.K, rotation, translation, width=camera.width, height=camera.height, cheirality=camera.cheirality
        )


def _check_spread(centred: np.ndarray, name: str) -> None:
    """InputError naming ``name`` unless the centred (N, 3) points span a plane or more (not all on one line)."""
    singular = np.linalg.svd(centred, compute_uv=False)
    if singular[0] == 0 or singular[1] < _COLLINEAR * singular[0]:
        what = "all the same point" if singular[0] == 0 else "collinear"
        raise InputError(
            f"{name} points are {what}: a rotation about their line is undetermined; a similarity needs at least "
            "3 points not on one line"
        )


def similarity_transform(source, target, *, with_scale: bool = True) -> Similarity:
    """The least-squares similarity ``target ~ s R source + t`` (Umeyama 1991).

    Minimises ``sum |target_i - (s R source_i + t)|^2`` over rotations R (det +1, never a reflection), s > 0 and t.

    Args:
        source: (N, 3) float64 points (N >= 3, not collinear), e.g. estimated camera centres.
        target: (N, 3) float64 corresponding points, e.g. the reference centres.
        with_scale: fit the scale; False keeps ``s = 1`` (a rigid motion).

    Returns:
        :class:`Similarity` ``(s, R, t)``.

    Raises:
        InputError: shapes differ or are not (N, 3), N < 3, non-finite values, or either set collinear.
    """
    source, target = as_points(source, "source"), as_points(target, "target")
    with_scale = check_flag(with_scale, "with_scale")
    if source.shape != target.shape:
        raise InputError(f"source and target must have the same shape, got {source.shape} and {target.shape}")
    if len(source) < 3:
        raise InputError(f"a similarity needs at least 3 corresponding points (not collinear), got {len(source)}")
    for name, points in (("source", source), ("target", target)):
        if not np.all(np.isfinite(points)):
            raise InputError(f"{name} contains NaN or infinity")
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    source_centred, target_centred = source - source_mean, target - target_mean
    _check_spread(source_centred, "source")
    _check_spread(target_centred, "target")
    covariance = target_centred.T @ source_centred / len(source)  # Umeyama's Sigma_xy (target x source)
    left, singular, right_t = np.linalg.svd(covariance)
    signs = np.array([1.0, 1.0, np.sign(np.linalg.det(left) * np.linalg.det(right_t)) or 1.0])
    rotation = (left * signs) @ right_t
    if with_scale:
        scale = float(singular @ signs / np.mean(np.sum(source_centred**2, axis=1)))
    else:
        scale = 1.0
    translation = target_mean - scale * rotation @ source_mean
    return Similarity(scale, rotation, translation)


def rotation_angle_deg(rotations: np.ndarray) -> np.ndarray:
    """(...,) float64 angles in degrees of (..., 3, 3) rotations, accurate near 0 and near 180 degrees
    (``atan2(|axis sin|, cos)`` rather than ``arccos`` of the trace)."""
    rotations = np.asarray(rotations, dtype=np.float64)
    skew = rotations - np.swapaxes(rotations, -1, -2)
    sine = np.linalg.norm(np.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], axis=-1), axis=-1) / 2.0
    cosine = (np.trace(rotations, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arctan2(sine, cosine))


@dataclass(frozen=True, eq=False)
class CameraAlignment:
    """Estimated cameras aligned to reference ones, and each camera's error in the reference frame.

    Per-camera arrays have one entry per reference camera, NaN where there is no estimate.

    Attributes:
        similarity: estimated frame -> reference frame (:class:`Similarity`), fitted to the camera centres.
        aligned: V estimated cameras in the reference frame (None where there is none).
        used: (V,) bool, where an estimate exists (and so took part in the fit).
        ring_radius: reference-frame units, the median distance of the reference centres from their centroid
            (the unit of ``center_error``).
        rotation_error_deg: (V,) float64 degrees, the angle of ``R_ref^T R_aligned``.
        center_error: (V,) float64 ``|c_aligned - c_ref| / ring_radius``.
        focal_error: (V,) float64 ``|f_est - f_ref| / f_ref`` with ``f = K[0, 0]`` (pixels; scale-free).
    """

    similarity: Similarity
    aligned: list[Camera | None]
    used: np.ndarray
    ring_radius: float
    rotation_error_deg: np.ndarray
    center_error: np.ndarray
    focal_error: np.ndarray

    def to_reference(self, points) -> np.ndarray:
        """(N, 3) float64 points of the estimated frame -> the reference frame."""
        return self.similarity.apply(points)

    def summary(self) -> dict[str, float | int]:
        """Medians and maxima of the three errors over the estimated cameras, and their count (JSON-ready)."""
        figures: dict[str, float | int] = {"cameras": int(self.used.sum()), "of": len(self.used)}
        for name, values in (
            ("rotation_error_deg", self.rotation_error_deg),
            ("center_error", self.center_error),
            ("focal_error", self.focal_error),
        ):
            figures[f"median_{name}"] = float(np.median(values[self.used]))
            figures[f"max_{name}"] = float(np.max(values[self.used]))
        figures["scale"] = float(self.similarity.scale)
        return figures

    @property
    def median_rotation_error_deg(self) -> float:
        return float(np.median(self.rotation_error_deg[self.used]))

    @property
    def max_rotation_error_deg(self) -> float:
        return float(np.max(self.rotation_error_deg[self.used]))

    @property
    def median_center_error(self) -> float:
        return float(np.median(self.center_error[self.used]))

    @property
    def max_center_error(self) -> float:
        return float(np.max(self.center_error[self.used]))

    @property
    def median_focal_error(self) -> float:
        return float(np.median(self.focal_error[self.used]))

    @property
    def max_focal_error(self) -> float:
        return float(np.max(self.focal_error[self.used]))


def align_cameras(
    estimated: Sequence[Camera | None], reference: Sequence[Camera], *, with_scale: bool = True
) -> CameraAlignment:
    """Align estimated cameras to reference ones by their centres and measure each camera's error.

    Args:
        estimated: V cameras in the estimated frame (an SfM result), None for a view with no estimate.
        reference: V cameras of the same views in the reference frame (a given calibration).
        with_scale: fit the scale (False: a rigid motion, for estimates known to be metric).

    Returns:
        :class:`CameraAlignment`.

    Raises:
        InputError: the lists differ in length or hold something other than cameras, fewer than 3 estimates, or
            their centres (or the matching reference centres) are collinear.
    """
    estimated, reference = list(estimated), list(reference)
    if len(estimated) != len(reference):
        raise InputError(f"{len(estimated)} estimated cameras but {len(reference)} reference cameras: one per view")
    for view, camera in enumerate(reference):
        if not isinstance(camera, Camera):
            raise InputError(f"reference camera {view} is a {type(camera).__name__}, not an ibmgpu.Camera")
    for view, camera in enumerate(estimated):
        if camera is not None and not isinstance(camera, Camera):
            raise InputError(f"estimated camera {view} is a {type(camera).__name__}, not an ibmgpu.Camera or None")
    used = np.array([camera is not None for camera in estimated], dtype=bool)
    if used.sum() < 3:
        raise InputError(
            f"aligning cameras needs at least 3 estimated cameras (centres not on one line), got {int(used.sum())}"
        )
    reference_centres = np.array([camera.center for camera in reference])
    ring_radius = float(np.median(np.linalg.norm(reference_centres - reference_centres.mean(axis=0), axis=1)))
    if not ring_radius > 0:
        raise InputError("the reference cameras' centres coincide: their spread (the error unit) is 0")
    views = np.flatnonzero(used)
    estimated_centres = np.array([estimated[view].center for view in views])
    for name, centres in (
        ("the estimated cameras'", estimated_centres),
        ("the matching reference cameras'", reference_centres[views]),
    ):
        _check_spread(centres - centres.mean(axis=0), f"cannot align the cameras: {name} centre")
    similarity = similarity_transform(estimated_centres, reference_centres[views], with_scale=with_scale)

    aligned: list[Camera | None] = [None] * len(estimated)
    rotation_error = np.full(len(estimated), np.nan)
    center_error = np.full(len(estimated), np.nan)
    focal_error = np.full(len(estimated), np.nan)
    for view in views:
        camera = similarity.apply_camera(estimated[view])
        aligned[view] = camera
        rotation_error[view] = rotation_angle_deg(reference[view].R.T @ camera.R)
        center_error[view] = np.linalg.norm(camera.center - reference_centres[view]) / ring_radius
        focal_reference = reference[view].K[0, 0]
        focal_error[view] = abs(camera.K[0, 0] - focal_reference) / focal_reference
    return CameraAlignment(similarity, aligned, used, ring_radius, rotation_error, center_error, focal_error)


def resample_volume(volume: Volume, similarity: Similarity, grid: VoxelGrid) -> Volume:
    """A volume of the estimated frame on a grid of the reference frame, by nearest-voxel lookup.

    Each voxel centre of ``grid`` is mapped back into the estimated frame (``similarity.inverse()``) and takes the
    occupancy (and colour, score) of the voxel of ``volume`` it falls in; outside ``volume``'s box it is empty
    (colour 0, score NaN).

    Args:
        volume: a :class:`Volume` in the estimated frame.
        similarity: estimated frame -> reference frame.
        grid: the reference-frame grid to fill.

    Returns:
        :class:`Volume` on ``grid``.
    """
    check_allocation(int(np.prod(grid.shape)) * 96, "voxel centres to resample (about 96 bytes a voxel)")
    axes = [np.arange(n, dtype=np.float64) for n in grid.shape]
    centres = (
        grid.origin + (np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3) + 0.5) * grid.voxel_size
    )
    source = similarity.inverse().apply(centres)
    indices = np.floor((source - volume.grid.origin) / volume.grid.voxel_size).astype(np.int64)
    inside = np.all((indices >= 0) & (indices < np.array(volume.grid.shape)), axis=1)
    picked = tuple(indices[inside].T)
    occupancy = np.zeros(len(centres), dtype=bool)
    occupancy[inside] = volume.occupancy[picked]
    colors = score = None
    if volume.colors is not None:
        colors = np.zeros((len(centres), 3), dtype=np.uint8)
        colors[inside] = volume.colors[picked]
        colors = colors.reshape(*grid.shape, 3)
    if volume.score is not None:
        score = np.full(len(centres), np.nan, dtype=np.float32)
        score[inside] = volume.score[picked]
        score = score.reshape(grid.shape)
    return Volume(grid, occupancy.reshape(grid.shape), colors=colors, score=score)
