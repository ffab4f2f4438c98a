"""``cameras.json``: what ``ibmgpu calibrate`` writes, and ``load_scene`` reads.

One calibrated camera::

    {"format": "ibmgpu-cameras", "version": 1, "image_size": [w, h], "K": 3x3, "dist": [k1, k2, p1, p2, k3],
     "rms": px, "board": {"columns": 9, "rows": 6, "square": s},
     "views": [{"image": "left01.jpg", "R": 3x3, "t": [3], "rms": px}, ...]}

A stereo pair has ``"left"`` and ``"right"`` objects of that form (without ``format``/``version``) and the pair's
``"R"``, ``"t"`` (``x_right = R x_left + t``) and ``"rms"``. Poses map the board's frame (z = 0 on the board, in
``square`` units) to each camera. Image paths are relative to the file's folder when they lie below it. Scenes
read from it undo the lens distortion when images are decoded.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import SceneFormatError
from ..outputs import write_text
from ._common import (
    SceneRecord,
    UniqueViews,
    camera_image_size,
    check_distortion,
    json_key_lines,
    make_camera,
    parse_json,
    path_key,
    read_json,
    read_text,
    undistortion_transforms,
)

FORMAT = "ibmgpu-cameras"
FILE_NAME = "cameras.json"


def _camera_block(calibration, image_paths, folder: Path) -> dict:
    views = []
    for path, R, t, residual in zip(
        image_paths, calibration.rotations, calibration.translations, calibration.residuals, strict=True
    ):
        path = Path(path).resolve()
        name = os.path.relpath(path, folder) if path.is_relative_to(folder) else str(path)
        rms = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
        views.append({"image": name, "R": np.asarray(R).tolist(), "t": np.asarray(t).tolist(), "rms": rms})
    return {
        "image_size": list(calibration.image_size),
        "K": np.asarray(calibration.K).tolist(),
        "dist": np.asarray(calibration.dist).tolist(),
        "rms": float(calibration.rms),
        "views": views,
    }


def write_calibration(path, calibration, image_paths, board: dict, *, right_image_paths=None) -> None:
    """Write a :class:`~ibmgpu.calibration.Calibration` (or a ``StereoCalibration`` with ``right_image_paths``)
    with the images it came from, atomically."""
    path = Path(path)
    folder = path.parent.resolve()
    content: dict = {"format": FORMAT, "version": 1, "board": board}
    if right_image_paths is None:
        content.update(_camera_block(calibration, image_paths, folder))
    else:
        content["left"] = _camera_block(calibration.left, image_paths, folder)
        content["right"] = _camera_block(calibration.right, right_image_paths, folder)
        content.update(R=np.asarray(calibration.R).tolist(), t=np.asarray(calibration.t).tolist())
        content["rms"] = float(calibration.rms)
    write_text(path, json.dumps(content, indent=1))


def is_calibration_file(path: Path) -> bool:
    """Whether ``path`` is a cameras.json of this format (not, e.g., a NeRF transforms.json)."""
    try:
        content = parse_json(read_text(path), path)
    except SceneFormatError:
        return False
    return isinstance(content, dict) and content.get("format") == FORMAT


def _array(block: dict, key: str, shape, path: Path, where: str) -> np.ndarray:
    try:
        value = np.asarray(block[key], dtype=np.float64)
    except KeyError:
        raise SceneFormatError(f"{where}: missing {key!r}", path) from None
    except (TypeError, ValueError):
        raise SceneFormatError(f"{where}: {key!r} is not numeric", path) from None
    except OverflowError:  # a JSON integer beyond float64's range
        raise SceneFormatError(f"{where}: {key!r} holds a number beyond float64's range", path) from None
    if (shape is not None and value.shape != shape) or not np.all(np.isfinite(value)):
        raise SceneFormatError(f"{where}: {key!r} must be finite numbers of shape {shape}, got {value.shape}", path)
    return value


def read_calibration(path) -> SceneRecord:
    """The views of a cameras.json (left then right for a pair) as a scene record.

    Raises:
        SceneFormatError: not JSON, a missing or malformed field, an image listed twice, missing or of another size.
    """
    path = Path(path)
    text, content = read_json(path)
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        raise SceneFormatError(f'not an {FORMAT} file (missing "format": "{FORMAT}")', path)
    blocks = [content.get("left"), content.get("right")] if "left" in content else [content]
    views = [block.get("views") if isinstance(block, dict) else None for block in blocks]
    views = [entries if isinstance(entries, list) else [] for entries in views]
    count = sum(map(len, views))
    in_text_order = len(blocks) == 1 or text.find('"left"') < text.find('"right"')
    lines = iter(json_key_lines(text, "image", count) if in_text_order else [None] * count)
    record = SceneRecord([], [], [], [], [])
    unique = UniqueViews(path, "image")
    for number, block in enumerate(blocks):
        where = ("left", "right")[number] if len(blocks) == 2 else "camera"
        if not views[number]:
            raise SceneFormatError(f'{where}: expected a non-empty list "views"', path)
        K = _array(block, "K", (3, 3), path, where)
        dist = _array(block, "dist", None, path, where).ravel()
        if len(dist) not in (4, 5):
            raise SceneFormatError(f'{where}: "dist" must hold k1 k2 p1 p2 [k3], got {len(dist)} numbers', path)
        size = _array(block, "image_size", (2,), path, where)
        if np.any(size <= 0) or np.any(size != np.round(size)):
            raise SceneFormatError(f'{where}: "image_size" must be two whole numbers > 0, got {size.tolist()}', path)
        width, height = (int(v) for v in size)
        check_distortion(K, dist, width, height, path, where=f"{where}: ")
        for index, view in enumerate(views[number]):
            label, line = f"{where} view {index}", next(lines)
            if not isinstance(view, dict) or not isinstance(view.get("image"), str):
                raise SceneFormatError(f'{label}: expected an object with "image"', path, line)
            try:
                image_path = (path.parent / view["image"]).resolve()
            except (OSError, ValueError, RuntimeError) as error:  # a NUL byte, a symbolic-link loop
                message = f"{label}: image {view['image']!r} is not a usable path ({error})"
                raise SceneFormatError(message, path, line) from None
            unique.add(path_key(image_path), view["image"], line, label + (f" (line {line})" if line else ""))
            camera_image_size(image_path, path, line, declared=(width, height), where=f"{label}: ")
            R = _array(view, "R", (3, 3), path, label)
            t = _array(view, "t", (3,), path, label)
            record.names.append(view["image"])
            record.cameras.append(make_camera(K, R, t, width, height, path, line, where=f"{label}: "))
            record.image_paths.append(image_path)
            image_transform, mask_transform = undistortion_transforms(K, dist, width, height)
            record.image_transforms.append(image_transform)
            record.mask_transforms.append(mask_transform)
    return record
