"""Helpers that build small scene folders on disk for the reader tests."""

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from ibmgpu.synthetic import ring_cameras


def unavailable(message: str):
    """What a test does when something it needs is missing: fail under CI (``CI=true``), skip elsewhere."""
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(message)
    pytest.skip(message)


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


def write_oxford(folder: Path, cameras, names=None, *, xml: bool = True, mat: bool = True) -> list[str]:
    """An Oxford VGG folder: images (default ``viff.NNN.png``), ``viff.xml`` and/or ``cams_Ps.mat`` with each
    camera's P, matrix i for image i. Returns the image names."""
    import scipy.io

    names = names or [f"viff.{i:03d}.png" for i in range(len(cameras))]
    write_blank_images(folder, names, cameras)
    if xml:
        entries = [
            f'<viff{i:03d}_matrix type_id="opencv-matrix"><rows>3</rows><cols>4</cols><dt>d</dt>'
            f"<data>{' '.join(repr(float(v)) for v in camera.P.ravel())}</data></viff{i:03d}_matrix>"
            for i, camera in enumerate(cameras)
        ]
        text = '<?xml version="1.0"?>\n<opencv_storage>\n' + "\n".join(entries) + "\n</opencv_storage>\n"
        (folder / "viff.xml").write_text(text)
    if mat:
        cells = np.empty((1, len(cameras)), dtype=object)
        for i, camera in enumerate(cameras):
            cells[0, i] = camera.P
        scipy.io.savemat(str(folder / "cams_Ps.mat"), {"P": cells})
    return names


def write_cameras_json(folder: Path, cameras, names) -> None:
    """An ibmgpu ``cameras.json`` (one camera model, no distortion) with a black image per view."""
    import json

    write_blank_images(folder, names, cameras)
    views = [
        {"image": name, "R": camera.R.tolist(), "t": camera.t.tolist(), "rms": 0.1}
        for name, camera in zip(names, cameras, strict=True)
    ]
    content = {
        "format": "ibmgpu-cameras",
        "version": 1,
        "image_size": [cameras[0].width, cameras[0].height],
        "K": cameras[0].K.tolist(),
        "dist": [0.0, 0.0, 0.0, 0.0, 0.0],
        "rms": 0.1,
        "board": {"columns": 9, "rows": 6, "square": 1.0},
        "views": views,
    }
    (folder / "cameras.json").write_text(json.dumps(content, indent=1))
