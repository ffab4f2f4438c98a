"""Helpers that build small scene folders on disk for the reader tests."""

from pathlib import Path

import cv2
import numpy as np

from ibmgpu.synthetic import ring_cameras


def write_blank_images(folder: Path, names, cameras) -> None:
    """A black PNG of each camera's size under ``folder`` for every name."""
    for name, camera in zip(names, cameras, strict=True):
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), np.zeros((camera.height, camera.width, 3), np.uint8))


def small_cameras(n_views: int = 5):
    """Exactly orthonormal cameras with a non-centred principal point (so half-pixel shifts show)."""
    cameras = ring_cameras(n_views, radius=2.5, elevation_deg=30.0, width=40, height=30, focal=57.3)
    from ibmgpu import Camera

    K = cameras[0].K.copy()
    K[0, 2], K[1, 2] = 17.25, 11.75
    return [Camera(K, c.R, c.t, width=c.width, height=c.height) for c in cameras]
