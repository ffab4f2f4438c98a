"""COLMAP text models: ``cameras.txt``, ``images.txt`` (and ``points3D.txt``), images in ``images/``.

Conventions converted on the way in and out:
- COLMAP puts the top-left pixel *centre* at (0.5, 0.5); ibmgpu at (0, 0): ``cx_ours = cx_colmap - 0.5``.
- ``images.txt`` stores world-to-camera ``QW QX QY QZ TX TY TZ`` (Hamilton quaternion), the same R, t as ours.
  It holds two lines per image: the pose line, then the POINTS2D line (``X Y POINT3D_ID`` triples, possibly empty);
  a pose line where a POINTS2D line belongs is refused (read as COLMAP does, it would drop every other image).
  A ``# Number of images: N`` (``cameras``) header, as COLMAP writes, must match the entries.
- Distortion (SIMPLE_RADIAL, RADIAL, OPENCV) is undone when images and masks are decoded: the scene's cameras are
  pinhole with the same K, so every kernel sees ideal perspective images of the original size.
  Supported models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV; others raise with the list.
The writer writes PINHOLE cameras (our cameras are pinhole; undistorted images go with them), or RADIAL ones with
the lens distortion of structure from motion, POINTS2D lines and ``points3D.txt`` with tracks as COLMAP does.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError, SceneFormatError
from ..outputs import write_text
from ._common import (
    SceneRecord,
    UniqueViews,
    camera_image_size,
    check_distortion,
    check_writable,
    fmt,
    is_float,
    is_integer,
    make_camera,
    parse_floats,
    path_key,
    read_text,
    shown,
    undistortion_transforms,
)
from .images import IMAGE_SUFFIXES

PIXEL_CENTRE_OFFSET = 0.5  # COLMAP pixel coordinate of the top-left pixel centre

# model -> (parameter count, function params -> (fx, fy, cx, cy, [k1, k2, p1, p2]))
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": (3, lambda p: (p[0], p[0], p[1], p[2], [0, 0, 0, 0])),
    "PINHOLE": (4, lambda p: (p[0], p[1], p[2], p[3], [0, 0, 0, 0])),
    "SIMPLE_RADIAL": (4, lambda p: (p[0], p[0], p[1], p[2], [p[3], 0, 0, 0])),
    "RADIAL": (5, lambda p: (p[0], p[0], p[1], p[2], [p[3], p[4], 0, 0])),
    "OPENCV": (8, lambda p: (p[0], p[1], p[2], p[3], list(p[4:8]))),
}


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a unit Hamilton quaternion (w, x, y, z); the input is normalised first (divided by its
    largest |component| before its norm is taken, so neither 1e200 nor 1e-200 components overflow or underflow).

    Raises:
        InputError: a quaternion that is zero or not finite (no rotation).
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise InputError(f"the quaternion QW QX QY QZ must be 4 finite numbers, got {q.tolist()}")
    largest = float(np.abs(q).max())
    if largest < np.finfo(np.float64).tiny:  # zero, or subnormal: too few digits left to give a direction
        raise InputError(f"the quaternion QW QX QY QZ {q.tolist()} is zero, which is no rotation: write a unit one")
    q = q / largest
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method, stable for all angles)."""
    trace = np.trace(R)
    candidates = np.array([trace, R[0, 0], R[1, 1], R[2, 2]])
    i = int(np.argmax(candidates))
    if i == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        j, k = (i % 3) + 1, ((i + 1) % 3) + 1
        a, b, c = i - 1, j - 1, k - 1
        s = 2.0 * np.sqrt(1.0 + R[a, a] - R[b, b] - R[c, c])
        q = np.empty(4)
        q[0] = (R[c, b] - R[b, c]) / s
        q[i] = 0.25 * s
        q[j] = (R[a, b] + R[b, a]) / s
        q[k] = (R[a, c] + R[c, a]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


_COUNT_HEADER = re.compile(r"#\s*Number of (cameras|images)\s*:\s*(\d+)", re.ASCII)


def _check_count(lines: list[str], what: str, found: int, path: Path) -> None:
    """Refuse a ``# Number of <what>: N`` header that disagrees with the ``found`` entries."""
    for number, text in enumerate(lines, 1):
        match = _COUNT_HEADER.match(text.strip())
        if not match or match.group(1) != what:
            continue
        digits = match.group(2).lstrip("0") or "0"
        announced = int(digits) if len(digits) <= 18 else None  # int() refuses 4300+ digits: no count is that big
        if announced != found:
            count = digits if announced is not None else f"{digits[:18]}... ({len(digits)} digits)"
            fewer = announced is None or found < announced
            raise SceneFormatError(
                f"the header announces {count} {what} but the file holds {found} "
                f"({'truncated or lines commented out' if fewer else 'miscounted'})",
                path,
                number,
            )


def find_colmap_model(folder: Path) -> Path | None:
    """The folder holding ``cameras.txt`` and ``images.txt``: the scene folder, ``sparse/0`` or ``sparse``."""
    for candidate in (folder, folder / "sparse" / "0", folder / "sparse"):
        if (candidate / "cameras.txt").is_file() and (candidate / "images.txt").is_file():
            return candidate
    return None


def scene_root(model_dir: Path) -> Path:
    """The scene folder of a model folder: the folder holding ``sparse/`` for ``sparse/N`` or ``sparse``, else the
    model folder itself (where ``images/`` is looked for)."""
    model_dir = Path(model_dir)
    if model_dir.parent.name == "sparse":
        return model_dir.parent.parent
    return model_dir.parent if model_dir.name == "sparse" else model_dir


def _read_cameras(path: Path) -> dict[int, tuple]:
    intrinsics, lines = {}, read_text(path).splitlines()
    unique = UniqueViews(path, "camera id", "give each camera its own id")
    for number, text in enumerate(lines, 1):
        if not text.strip() or text.lstrip().startswith("#"):
            continue
        tokens = text.split()
        if len(tokens) < 4:
            raise SceneFormatError("expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...", path, number)
        model = tokens[1]
        if model not in CAMERA_MODELS:
            raise SceneFormatError(
                f"camera model {model!r} is not supported; supported: {', '.join(CAMERA_MODELS)}", path, number
            )
        expected, unpack = CAMERA_MODELS[model]
        if len(tokens) - 4 != expected:
            raise SceneFormatError(f"{model} takes {expected} parameters, got {len(tokens) - 4}", path, number)
        if not all(is_integer(token) for token in (tokens[0], tokens[2], tokens[3])):
            raise SceneFormatError(
                f"CAMERA_ID, WIDTH and HEIGHT must be integers (plain digits), got {shown(' '.join(tokens[:4]), 60)}",
                path,
                number,
            )
        camera_id, width, height = int(tokens[0]), int(tokens[2]), int(tokens[3])
        if width <= 0 or height <= 0:
            raise SceneFormatError(f"image size must be positive, got {width}x{height}", path, number)
        unique.add(camera_id, str(camera_id), number)
        fx, fy, cx, cy, distortion = unpack(parse_floats(tokens[4:], path, number, f"{model} parameters"))
        K = np.array([[fx, 0, cx - PIXEL_CENTRE_OFFSET], [0, fy, cy - PIXEL_CENTRE_OFFSET], [0, 0, 1]])
        check_distortion(K, distortion, width, height, path, number, where=f"camera {camera_id} ({model}): ")
        intrinsics[camera_id] = (K, np.array(distortion, dtype=np.float64), width, height, number)
    if not intrinsics:
        raise SceneFormatError("no cameras in file", path)
    _check_count(lines, "cameras", len(intrinsics), path)
    return intrinsics


def _is_pose_line(tokens: list[str], intrinsics: dict) -> bool:
    """Whether tokens read as ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` of a known camera and image file."""
    if len(tokens) < 10 or not tokens[-1].lower().endswith(IMAGE_SUFFIXES):
        return False
    if not (is_integer(tokens[0]) and is_integer(tokens[8]) and all(map(is_float, tokens[1:8]))):
        return False
    return int(tokens[8]) in intrinsics


def _check_points_line(text: str, path: Path, number: int, pose_number: int, intrinsics: dict) -> None:
    """Refuse a line that is not the POINTS2D line (``X Y POINT3D_ID`` triples, or empty) of the pose above."""
    tokens = text.split()
    if _is_pose_line(tokens, intrinsics):
        raise SceneFormatError(
            f"this is the pose line of image {' '.join(tokens[9:])}, but the POINTS2D line of the image on line "
            f"{pose_number} belongs here: images.txt holds two lines per image, the pose line then its 2D points "
            "(X Y POINT3D_ID triples, an empty line when there are none); add an empty line after each pose line",
            path,
            number,
        )
    valid = len(tokens) % 3 == 0 and all(map(is_float, tokens))
    if valid and tokens:
        ids = np.array(tokens, dtype=np.float64).reshape(-1, 3)[:, 2]
        valid = bool(np.all(ids == np.round(ids)))
    if not valid:
        raise SceneFormatError(
            f"expected the POINTS2D line of the image on line {pose_number} (X Y POINT3D_ID triples, or an empty "
            f"line), got {len(tokens)} fields: {text.strip()[:60]!r}",
            path,
            number,
        )


def _read_image_lines(path: Path, intrinsics: dict) -> list[tuple[int, list[str]]]:
    """(line number, tokens) of each pose line of images.txt, checked: ids, names, the POINTS2D line after it."""
    lines = read_text(path).splitlines()
    entries, index = [], 0
    ids, names = UniqueViews(path, "IMAGE_ID"), UniqueViews(path, "image name")
    while index < len(lines):
        number, text = index + 1, lines[index]
        index += 1
        if not text.strip() or text.lstrip().startswith("#"):
            continue
        tokens = text.split()
        if len(tokens) < 10:
            raise SceneFormatError(
                f"expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {len(tokens)} fields", path, number
            )
        if not (is_integer(tokens[0]) and is_integer(tokens[8])):
            raise SceneFormatError(
                f"IMAGE_ID and CAMERA_ID must be integers (plain digits), got {shown(tokens[0])} and "
                f"{shown(tokens[8])}",
                path,
                number,
            )
        image_id = int(tokens[0])
        ids.add(image_id, str(image_id), number)
        names.add(path_key(Path(" ".join(tokens[9:]))), " ".join(tokens[9:]), number)
        entries.append((number, tokens))
        if index < len(lines):  # the last pose line may end the file without its (empty) POINTS2D line
            _check_points_line(lines[index], path, index + 1, number, intrinsics)
        index += 1
    if not entries:
        raise SceneFormatError("no images in file", path)
    _check_count(lines, "images", len(entries), path)
    return entries


def read_colmap(model_dir: str | Path, image_dir: str | Path | None = None) -> SceneRecord:
    """Read a COLMAP text model; images from ``image_dir`` (default: ``images/`` beside ``sparse/`` or the model).

    Raises:
        SceneFormatError: malformed lines, unknown camera ids or models, missing images (file and line named).
    """
    model_dir = Path(model_dir)
    image_dir = Path(image_dir) if image_dir is not None else scene_root(model_dir) / "images"
    cameras_file, images_file = model_dir / "cameras.txt", model_dir / "images.txt"
    intrinsics = _read_cameras(cameras_file)
    entries = sorted(_read_image_lines(images_file, intrinsics), key=lambda entry: int(entry[1][0]))
    names, cameras, paths, image_transforms, mask_transforms = [], [], [], [], []
    for number, tokens in entries:
        pose = parse_floats(tokens[1:8], images_file, number, "pose")
        camera_id = int(tokens[8])
        if camera_id not in intrinsics:
            raise SceneFormatError(f"camera id {camera_id} is not in {cameras_file.name}", images_file, number)
        K, distortion, width, height, _ = intrinsics[camera_id]
        name = " ".join(tokens[9:])
        try:
            R = quaternion_to_rotation(pose[:4])
        except ValueError as error:
            raise SceneFormatError(str(error), images_file, number) from None
        path = image_dir / name
        camera_image_size(path, images_file, number, declared=(width, height), where=f"camera {camera_id}: ")
        cameras.append(make_camera(K, R, pose[4:], width, height, images_file, number))
        names.append(name)
        paths.append(path)
        image_transform, mask_transform = undistortion_transforms(K, distortion, width, height)
        image_transforms.append(image_transform)
        mask_transforms.append(mask_transform)
    return SceneRecord(names, cameras, paths, image_transforms, mask_transforms)


def _camera_params(camera: Camera, distortion: np.ndarray | None) -> tuple[str, list[float]]:
    """COLMAP model and parameters of a camera: PINHOLE without ``distortion``, RADIAL (one focal length) with
    ``(k1, k2)``, OPENCV (``k1 k2 0 0``) when a distorted camera's fx and fy differ; principal point shifted into
    COLMAP's pixel convention."""
    K = camera.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + PIXEL_CENTRE_OFFSET, K[1, 2] + PIXEL_CENTRE_OFFSET
    if distortion is None:
        return "PINHOLE", [fx, fy, cx, cy]
    k1, k2 = distortion
    if fx == fy:
        return "RADIAL", [fx, cx, cy, k1, k2]
    return "OPENCV", [fx, fy, cx, cy, k1, k2, 0.0, 0.0]


def check_image_name(name: str, who: str) -> None:
    """Refuse (InputError prefixed ``who``) an image name that cannot be one token at the end of an images.txt
    line: empty, holding a line break, or with white space at either end."""
    if name != name.strip() or "\n" in name or "\r" in name or not name:
        raise InputError(
            f"{who}: image name {name!r} cannot be written to images.txt (empty, a line break, or white space at "
            "either end): rename the file"
        )


def _check_model(cameras, names, distortion, keypoints, keypoint_points, points, colors):
    """The model's arrays as float64 / int64 / uint8, checked against each other; InputError naming what is wrong."""
    views = len(cameras)
    for name in names:
        check_image_name(name, "write_colmap")
    if distortion is not None:
        distortion = np.asarray(distortion, dtype=np.float64)
        if distortion.shape != (views, 2) or not np.all(np.isfinite(distortion)):
            raise InputError(f"write_colmap: distortion must be ({views}, 2) finite k1, k2, got {distortion.shape}")
        for camera, name, (k1, k2) in zip(cameras, names, distortion, strict=True):
            check_distortion(
                camera.K, [k1, k2, 0, 0], camera.width, camera.height, None, where=f"write_colmap: {name}: "
            )
    if points is None:
        points, colors = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise InputError(f"write_colmap: points must be (P, 3) finite world points, got shape {points.shape}")
    colors = np.asarray(colors) if colors is not None else None
    if colors is None or colors.shape != points.shape or colors.dtype != np.uint8:
        shown_colors = "none" if colors is None else f"{colors.dtype} {colors.shape}"
        raise InputError(f"write_colmap: colors must be uint8 of shape {points.shape}, got {shown_colors}")
    if keypoints is None:
        if keypoint_points is not None:
            raise InputError("write_colmap: keypoint_points needs the keypoints they belong to")
        keypoints = [np.zeros((0, 2))] * views
    if keypoint_points is None:
        keypoint_points = [np.full(len(k), -1, np.int64) for k in keypoints]
    if len(keypoints) != views or len(keypoint_points) != views:
        raise InputError(
            f"write_colmap: {views} cameras but {len(keypoints)} keypoint arrays and {len(keypoint_points)} "
            "keypoint_points arrays"
        )
    checked_keypoints, checked_ids = [], []
    for name, pixels, ids in zip(names, keypoints, keypoint_points, strict=True):
        pixels, ids = np.asarray(pixels, dtype=np.float64).reshape(-1, 2), np.asarray(ids)
        if not np.all(np.isfinite(pixels)):
            raise InputError(f"write_colmap: the keypoints of {name} contain NaN or infinity")
        if ids.shape != (len(pixels),) or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
            raise InputError(
                f"write_colmap: keypoint_points of {name} must be ({len(pixels)},) integers, got {ids.dtype} "
                f"{ids.shape}"
            )
        ids = ids.astype(np.int64)
        if ids.size and (ids.min() < -1 or ids.max() >= len(points)):
            raise InputError(
                f"write_colmap: keypoint_points of {name} must be -1 or a point index 0..{len(points) - 1}, got "
                f"{ids.min()}..{ids.max()}"
            )
        checked_keypoints.append(pixels)
        checked_ids.append(ids)
    return distortion, checked_keypoints, checked_ids, points, colors


def _point_errors(cameras, distortion, keypoints, keypoint_points, points) -> np.ndarray:
    """(P,) mean distance in pixels between each point's projection (through the lens) and its keypoints; -1 for
    a point no keypoint sees (COLMAP's "undefined")."""
    from ..calibration import project

    total, count = np.zeros(len(points)), np.zeros(len(points))
    for view, (camera, pixels, ids) in enumerate(zip(cameras, keypoints, keypoint_points, strict=True)):
        seen = ids >= 0
        if not seen.any():
            continue
        lens = np.zeros(2) if distortion is None else distortion[view]
        projected = project(camera.K, lens, camera.R, camera.t, points[ids[seen]])
        np.add.at(total, ids[seen], np.linalg.norm(projected - pixels[seen], axis=1))
        np.add.at(count, ids[seen], 1)
    return np.where(count > 0, total / np.maximum(count, 1), -1.0)


def write_colmap(
    model_dir: str | Path,
    cameras: Sequence[Camera],
    names: Sequence[str],
    *,
    distortion: np.ndarray | None = None,
    shared_intrinsics: bool = False,
    keypoints: Sequence[np.ndarray] | None = None,
    keypoint_points: Sequence[np.ndarray] | None = None,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
) -> None:
    """Write a COLMAP text model: ``cameras.txt``, ``images.txt`` (pose and POINTS2D lines) and ``points3D.txt``.

    With only ``cameras`` and ``names``: one PINHOLE camera per view, empty POINTS2D lines, no points. Image ids
    are 1.. in the order given (the reader returns the views in that order); point ids are point index + 1.

    Args:
        model_dir: the model folder (created if missing; ``sparse`` or ``sparse/0`` of a scene folder).
        cameras: V pinhole cameras with image sizes, no skew.
        names: V image names (relative to the scene's ``images/``).
        distortion: (V, 2) float64 RADIAL ``k1, k2`` of each view (normalised coordinates, applied before K), or
            None for PINHOLE cameras. A distorted camera is written RADIAL (one focal length), or OPENCV
            ``fx fy cx cy k1 k2 0 0`` when its fx and fy differ.
        shared_intrinsics: write one camera for views whose model, size and parameters are identical (as COLMAP
            does for photos of one lens), instead of one camera per view.
        keypoints: V arrays (K_i, 2) float64 keypoint pixels, ibmgpu's convention (written +0.5 for COLMAP's).
        keypoint_points: V arrays (K_i,) int64: the index into ``points`` each keypoint observes, -1 for none.
            The tracks of ``points3D.txt`` are these, as (IMAGE_ID, POINT2D_IDX).
        points: (P, 3) float64 world points; colors: (P, 3) uint8 RGB (required with ``points``). Each point's
            ERROR is its mean reprojection error (pixels, through the lens) over its track, -1 for an empty track.

    Raises:
        InputError: arrays that disagree, names images.txt cannot hold, distortion that is no lens over the image.
    """
    check_writable(cameras, names, "write_colmap", skew=False)
    names = [str(name) for name in names]
    distortion, keypoints, keypoint_points, points, colors = _check_model(
        cameras, names, distortion, keypoints, keypoint_points, points, colors
    )
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)  # a model is a folder of its own (sparse/0, ...)
    camera_ids, camera_rows = [], []  # per view; the distinct rows (model, width, height, params)
    for view, camera in enumerate(cameras):
        model, params = _camera_params(camera, None if distortion is None else distortion[view])
        row = (model, camera.width, camera.height, *map(fmt, params))
        if not (shared_intrinsics and row in camera_rows):
            camera_rows.append(row)
        camera_ids.append(camera_rows.index(row) + 1 if shared_intrinsics else len(camera_rows))
    camera_lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(camera_rows)}",
        *(" ".join(map(str, (index, *row))) for index, row in enumerate(camera_rows, 1)),
    ]
    observations = sum(int(np.count_nonzero(ids >= 0)) for ids in keypoint_points)
    image_lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(cameras)}, mean observations per image: {observations / len(cameras):g}",
    ]
    for index, (camera, name, pixels, ids) in enumerate(
        zip(cameras, names, keypoints, keypoint_points, strict=True), 1
    ):
        pose = [*rotation_to_quaternion(camera.R), *camera.t]
        image_lines.append(" ".join([str(index), *map(fmt, pose), str(camera_ids[index - 1]), name]))
        shifted = pixels + PIXEL_CENTRE_OFFSET
        image_lines.append(
            " ".join(
                f"{fmt(x)} {fmt(y)} {point + 1 if point >= 0 else -1}"
                for (x, y), point in zip(shifted, ids, strict=True)
            )
        )
    errors = _point_errors(cameras, distortion, keypoints, keypoint_points, points)
    tracks = [[] for _ in points]
    for index, ids in enumerate(keypoint_points, 1):
        for feature in np.flatnonzero(ids >= 0):
            tracks[ids[feature]].append(f"{index} {feature}")
    point_lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(points)}, mean track length: {observations / max(len(points), 1):g}",
    ]
    for index, (point, color, error, track) in enumerate(zip(points, colors, errors, tracks, strict=True), 1):
        point_lines.append(" ".join([str(index), *map(fmt, point), *map(str, color), fmt(error), *track]))
    write_text(model_dir / "cameras.txt", "\n".join(camera_lines) + "\n")
    write_text(model_dir / "images.txt", "\n".join(image_lines) + "\n")
    write_text(model_dir / "points3D.txt", "\n".join(point_lines) + "\n")
