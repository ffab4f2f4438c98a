"""The result of structure from motion: cameras of the registered images, points, tracks, errors, choices.

Conventions: ibmgpu's (DESIGN.md): ``x_cam = R X + t``, pixel centres at integer coordinates. Keypoint and
observation pixels are as measured in the (distorted) input image; a camera's lens distortion is COLMAP's RADIAL
model in normalised coordinates, ``(x, y) (1 + k1 r^2 + k2 r^4)``, applied before ``K``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera import Camera


@dataclass
class Observations:
    """Which image saw which point where: O observations as parallel arrays.

    Attributes:
        point: (O,) int64 index into ``Reconstruction.points``.
        image: (O,) int64 index into ``Reconstruction.names``.
        feature: (O,) int64 index into that image's ``Reconstruction.keypoints``.
        pixel: (O, 2) float64 measured pixel (distorted image).
    """

    point: np.ndarray
    image: np.ndarray
    feature: np.ndarray
    pixel: np.ndarray

    def __len__(self) -> int:
        return len(self.point)


@dataclass
class Reconstruction:
    """Cameras and points recovered from N input images (registered or not).

    Attributes:
        names: N image names (file names), in input order.
        image_sizes: N (width, height).
        cameras: N :class:`Camera` (pinhole ``K``, ``R``, ``t``) or None for an image that was not registered.
        distortion: (N, 2) float64 RADIAL ``k1, k2`` of each image's camera (zeros when not registered).
        keypoints: N (K_i, 2) float64 keypoint pixels of each image.
        points: (P, 3) float64 world points; colors: (P, 3) uint8 RGB (mean over the observations).
        observations: the tracks, :class:`Observations`.
        reprojection_error: (N,) float64 mean reprojection error (pixels) of each image's observations, NaN when
            it has none.
        unregistered: name -> why an image has no camera.
        focal_source: how the focal length was chosen ("exif", "given", "prior ...", "self-calibration ...") and
            what became of it (held fixed, refined by bundle adjustment).
        choices: every automatic choice of the run (name -> value), printed and stored with the result.
    """

    names: list[str]
    image_sizes: list[tuple[int, int]]
    cameras: list[Camera | None]
    distortion: np.ndarray
    keypoints: list[np.ndarray]
    points: np.ndarray
    colors: np.ndarray
    observations: Observations
    reprojection_error: np.ndarray
    unregistered: dict[str, str] = field(default_factory=dict)
    focal_source: str = ""
    choices: dict[str, object] = field(default_factory=dict)

    @property
    def registered(self) -> list[int]:
        """Indices of the images that have a camera."""
        return [i for i, camera in enumerate(self.cameras) if camera is not None]

    def track_lengths(self) -> np.ndarray:
        """(P,) number of images that see each point."""
        return np.bincount(self.observations.point, minlength=len(self.points))
