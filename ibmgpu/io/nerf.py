"""NeRF / instant-ngp / nerfstudio ``transforms.json``.

Conventions converted on the way in and out:
- ``transform_matrix`` is camera-to-world with OpenGL camera axes (x right, y up, looking along -z). OpenCV axes
  are (x right, y down, looking along +z): ``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``, then ``R = c2w_cv[:3, :3]^T``,
  ``t = -R c``.
- Pixel coordinates put the top-left pixel *centre* at (0.5, 0.5): ``cx_ours = cx - 0.5``; when cx / cy are
  absent the principal point is the image centre ``w / 2``.
- Intrinsics (``fl_x fl_y cx cy w h`` or ``camera_angle_x [camera_angle_y]``, distortion ``k1 k2 p1 p2``) are read
  from the top level and may be overridden per frame. Distortion is undone when images are decoded.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import SceneFormatError
from ..outputs import write_text
from ._common import (
    SceneRecord,
    UniqueViews,
    camera_image_size,
    check_distortion,
    check_writable,
    json_key_lines,
    make_camera,
    path_key,
    read_json,
    undistortion_transforms,
)

PIXEL_CENTRE_OFFSET = 0.5
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
# Widest camera_angle_x / _y read: a pinhole's focal length goes to 0 as its field of view nears 180 degrees, where
# a lens is a fisheye (camera_angle_x = 3.14159265 gives fx ~ 1e-7 pixels); 179 degrees is already far beyond any
# rectilinear lens.
MAX_FIELD_OF_VIEW = math.radians(179.0)
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y", "k1", "k2", "p1", "p2")


def _resolve_image(folder: Path, file_path, json_file: Path, frame: int, line: int | None) -> Path:
    """The image a frame's ``file_path`` names (the Blender sets omit the extension)."""
    if not isinstance(file_path, str) or not file_path.strip():
        raise SceneFormatError(
            f"frame {frame}: file_path must be a non-empty string, got {_shown(file_path)}", json_file, line
        )
    path = folder / file_path
    if path.is_file():
        return path
    for suffix in (".png", ".jpg", ".jpeg"):
        candidate = path.parent / (path.name + suffix)
        if path.name and candidate.is_file():
            return candidate
    return path


def _shown(value, limit: int = 40) -> str:
    """``repr(value)``, cut short (a JSON integer may have thousands of digits)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _number(value, key: str, path: Path, frame: int | None, line: int | None = None) -> float:
    where = f"frame {frame}: " if frame is not None else ""
    number = None
    if not isinstance(value, bool) and isinstance(value, int | float):
        try:
            number = float(value)
        except OverflowError:  # an integer beyond float64's range
            number = None
    if number is None or not math.isfinite(number):
        raise SceneFormatError(f"{where}{key} must be a finite number, got {_shown(value)}", path, line)
    return number


def _focal_from_angle(angle: float, pixels: int, key: str, path: Path, frame: int, line: int | None) -> float:
    """The focal length (pixels) of a pinhole whose field of view across ``pixels`` is ``angle`` radians."""
    if not 0 < angle <= MAX_FIELD_OF_VIEW:
        hint = " (it is in radians, not degrees)" if angle > math.pi else ""
        raise SceneFormatError(
            f"frame {frame}: {key} must be the field of view in radians, 0 < {key} <= {MAX_FIELD_OF_VIEW:.4f} "
            f"({math.degrees(MAX_FIELD_OF_VIEW):.0f} degrees; wider is not a pinhole lens), got {angle!r}{hint}",
            path,
            line,
        )
    focal = 0.5 * pixels / math.tan(0.5 * angle)
    if not math.isfinite(focal):
        raise SceneFormatError(
            f"frame {frame}: {key} = {angle!r} is too small to give a focal length: write fl_x / fl_y instead",
            path,
            line,
        )
    return focal


def _pixels(value, key: str, path: Path, frame: int, line: int | None) -> int:
    number = _number(value, key, path, frame, line)
    if number <= 0 or not number.is_integer():
        raise SceneFormatError(
            f"frame {frame}: {key} must be a whole number of pixels > 0, got {_shown(value)}", path, line
        )
    return int(number)


def read_nerf(json_file: str | Path) -> SceneRecord:
    """Read a ``transforms.json``; ``file_path`` entries are relative to its folder.

    Raises:
        SceneFormatError: invalid JSON, a missing key, a non-rigid transform, a fisheye model, an image listed
            twice, missing or of another size than w, h say.
    """
    json_file = Path(json_file)
    text, data = read_json(json_file)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
        raise SceneFormatError("expected an object with a non-empty list 'frames'", json_file)
    model = data.get("camera_model", "OPENCV")
    if model not in ("OPENCV", "PINHOLE"):
        raise SceneFormatError(f"camera_model {_shown(model)} is not supported (OPENCV, PINHOLE)", json_file)
    shared = {key: data[key] for key in INTRINSIC_KEYS if key in data}
    lines = json_key_lines(text, "file_path", len(data["frames"]))
    record = SceneRecord([], [], [], [], [])
    unique = UniqueViews(json_file, "image")
    for index, (frame, line) in enumerate(zip(data["frames"], lines, strict=True)):
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise SceneFormatError(f"frame {index} needs 'file_path' and 'transform_matrix'", json_file, line)
        intrinsics = {**shared, **{key: frame[key] for key in INTRINSIC_KEYS if key in frame}}

        def number(key, default=None, frame=index, line=line, intrinsics=intrinsics):
            return _number(intrinsics.get(key, default), key, json_file, frame, line)

        path = _resolve_image(json_file.parent, frame["file_path"], json_file, index, line)
        name = (path.relative_to(json_file.parent) if path.is_relative_to(json_file.parent) else path).as_posix()
        unique.add(path_key(path), name, line, f"frame {index}" + (f" (line {line})" if line else ""))
        where = f"frame {index}: "
        actual = camera_image_size(path, json_file, line, where=where)
        width = _pixels(intrinsics.get("w", actual[0]), "w", json_file, index, line)
        height = _pixels(intrinsics.get("h", actual[1]), "h", json_file, index, line)
        camera_image_size(path, json_file, line, declared=(width, height), where=where)
        if "fl_x" in intrinsics:
            fx = number("fl_x")
        elif "camera_angle_x" in intrinsics:
            fx = _focal_from_angle(number("camera_angle_x"), width, "camera_angle_x", json_file, index, line)
        else:
            raise SceneFormatError(f"frame {index}: no focal length (fl_x or camera_angle_x)", json_file, line)
        if "fl_y" in intrinsics:
            fy = number("fl_y")
        elif "camera_angle_y" in intrinsics:
            fy = _focal_from_angle(number("camera_angle_y"), height, "camera_angle_y", json_file, index, line)
        else:
            fy = fx
        cx = number("cx", width / 2) - PIXEL_CENTRE_OFFSET
        cy = number("cy", height / 2) - PIXEL_CENTRE_OFFSET
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        c2w = np.asarray(frame["transform_matrix"], dtype=object)
        if c2w.shape not in ((4, 4), (3, 4)):
            raise SceneFormatError(
                f"frame {index}: transform_matrix must be 4x4 or 3x4, got {c2w.shape}", json_file, line
            )
        c2w_gl = np.eye(4)
        c2w_gl[:3] = [[_number(v, "transform_matrix", json_file, index, line) for v in row] for row in c2w[:3]]
        c2w_cv = c2w_gl @ OPENGL_TO_OPENCV
        R = c2w_cv[:3, :3].T
        t = -R @ c2w_cv[:3, 3]
        camera = make_camera(K, R, t, width, height, json_file, line, where=where)
        distortion = [number(key, 0.0) for key in ("k1", "k2", "p1", "p2")]
        check_distortion(K, distortion, width, height, json_file, line, where=where)
        image_transform, mask_transform = undistortion_transforms(K, distortion, width, height)
        record.names.append(name)
        record.cameras.append(camera)
        record.image_paths.append(path)
        record.image_transforms.append(image_transform)
        record.mask_transforms.append(mask_transform)
    return record


def write_nerf(json_file: str | Path, cameras: Sequence[Camera], names: Sequence[str]) -> None:
    """Write a ``transforms.json`` with per-frame pinhole intrinsics; ``names`` are paths relative to its folder."""
    check_writable(cameras, names, "write_nerf", skew=False)
    frames = []
    for camera, name in zip(cameras, names, strict=True):
        c2w_cv = np.eye(4)
        c2w_cv[:3, :3] = camera.R.T
        c2w_cv[:3, 3] = camera.center
        c2w_gl = c2w_cv @ OPENGL_TO_OPENCV  # the axis flip is its own inverse
        frames.append(
            {
                "file_path": name,
                "fl_x": float(camera.K[0, 0]),
                "fl_y": float(camera.K[1, 1]),
                "cx": float(camera.K[0, 2] + PIXEL_CENTRE_OFFSET),
                "cy": float(camera.K[1, 2] + PIXEL_CENTRE_OFFSET),
                "w": int(camera.width),
                "h": int(camera.height),
                "transform_matrix": c2w_gl.tolist(),
            }
        )
    write_text(json_file, json.dumps({"camera_model": "OPENCV", "frames": frames}, indent=2) + "\n")
