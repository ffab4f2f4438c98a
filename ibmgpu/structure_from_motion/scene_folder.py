"""The scene folder a structure-from-motion run writes, which :func:`ibmgpu.load_scene` reads unchanged.

Layout (DESIGN.md, "SfM output")::

    SCENE_DIR/images/NAME           the registered images: byte-for-byte copies, or symbolic links to the inputs
    SCENE_DIR/sparse/cameras.txt    COLMAP text model in COLMAP's pixel convention (top-left pixel centre at 0.5):
    SCENE_DIR/sparse/images.txt       RADIAL cameras (OPENCV where fx != fy), one per distinct set of intrinsics;
    SCENE_DIR/sparse/points3D.txt     poses with every keypoint as a POINTS2D entry; points with their tracks
    SCENE_DIR/sparse/points.ply     the points, coloured (binary PLY)
    SCENE_DIR/masks/STEM.png        the registered images' masks (0 / 255) when the run was given masks
    SCENE_DIR/sfm.json              the run's automatic choices, focal source, unregistered images and why,
                                    per-image reprojection errors (null where an image has no observation)

Only registered images enter the model (image ids 1.. in input order). Images share a COLMAP camera exactly when
their intrinsics (K, k1, k2, image size) are identical, as photos of one lens refined together are; the loader
gives every view its own :class:`~ibmgpu.Camera` either way. The folder is filled under a temporary name and
renamed into place (:func:`ibmgpu.outputs.atomic_folder`): it is complete or absent, never half-written.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import InputError, SceneFormatError
from ..io._common import path_key
from ..io.colmap import check_image_name, write_colmap
from ..io.images import image_size, read_mask
from ..mesh import save_points
from ..outputs import atomic_folder, check_output_folder, write_bytes, write_text
from ..scene import MASK_FOLDER
from .reconstruction import Reconstruction

IMAGE_FOLDER = "images"
MODEL_FOLDER = "sparse"
POINTS_FILE = "points.ply"
SUMMARY_FILE = "sfm.json"
KEYPOINT_PIXEL_ATOL = 1e-6  # px: an observation's pixel is its keypoint's (the same float, copied)


def json_safe(value):
    """``value`` as JSON can hold it: NumPy scalars and arrays as numbers and lists, NaN and infinities as None,
    tuples and sets as lists, dict keys as strings, paths as strings, dataclasses as dicts, anything else by its
    ``str``."""
    if isinstance(value, dict):
        return {str(key): json_safe(item) for key, item in value.items()}
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, list | tuple | set | frozenset):
        return [json_safe(item) for item in value]
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return json_safe(dataclasses.asdict(value))
    return str(value)


def _check_names(reconstruction: Reconstruction, registered: list[int]) -> None:
    """Refuse image names that cannot be files under ``images/`` or lines of images.txt, or that repeat."""
    seen: dict[str, str] = {}
    for index in registered:
        name = reconstruction.names[index]
        check_image_name(name, "write_scene")
        parts = Path(name).parts
        if Path(name).is_absolute() or ".." in parts or not parts:
            raise InputError(f"write_scene: image name {name!r} must be a relative path inside {IMAGE_FOLDER}/")
        key = path_key(Path(name))
        if key in seen:
            raise InputError(f"write_scene: images {seen[key]!r} and {name!r} are one file under {IMAGE_FOLDER}/")
        seen[key] = name


def _check_images(reconstruction: Reconstruction, image_paths: list[Path], registered: list[int]) -> None:
    """Refuse a registered image whose file is missing or whose size is not its camera's."""
    for index in registered:
        name, camera = reconstruction.names[index], reconstruction.cameras[index]
        if tuple(reconstruction.image_sizes[index]) != camera.image_size:
            raise InputError(
                f"write_scene: image {name} is listed as {reconstruction.image_sizes[index]} but its camera is "
                f"{camera.image_size} (width, height)"
            )
        try:
            size = image_size(image_paths[index])
        except SceneFormatError as error:
            raise InputError(f"write_scene: image {name}: {error}") from None
        if size != camera.image_size:
            raise InputError(
                f"write_scene: image {name} ({image_paths[index]}) is {size[0]}x{size[1]} but its camera is "
                f"{camera.width}x{camera.height}"
            )


def _keypoint_points(reconstruction: Reconstruction, registered: list[int]) -> list[np.ndarray]:
    """Per registered image, (K_i,) int64: the point each keypoint observes, -1 for none; the observations
    checked (indices in range, in registered images, pixel = keypoint, a keypoint in at most one track)."""
    observations, points = reconstruction.observations, reconstruction.points
    point, image, feature = (
        np.asarray(indices, dtype=np.int64).reshape(-1)
        for indices in (observations.point, observations.image, observations.feature)
    )
    pixel = np.asarray(observations.pixel, dtype=np.float64).reshape(-1, 2)
    if not len(point) == len(image) == len(feature) == len(pixel):
        raise InputError(
            f"write_scene: the observations' arrays differ in length (point {len(point)}, image {len(image)}, "
            f"feature {len(feature)}, pixel {len(pixel)})"
        )
    if len(point) and (point.min() < 0 or point.max() >= len(points)):
        raise InputError(f"write_scene: observations name points outside 0..{len(points) - 1}")
    if len(image) and (image.min() < 0 or image.max() >= len(reconstruction.names)):
        raise InputError(f"write_scene: observations name images outside 0..{len(reconstruction.names) - 1}")
    unregistered = sorted(set(image.tolist()) - set(registered))
    if unregistered:
        raise InputError(
            f"write_scene: observations in image {reconstruction.names[unregistered[0]]}, which has no camera "
            f"({len(unregistered)} unregistered image(s) with observations): a track lies in registered images"
        )
    ids = []
    for index in registered:
        keypoints = np.asarray(reconstruction.keypoints[index], dtype=np.float64).reshape(-1, 2)
        mine = np.flatnonzero(image == index)
        name = reconstruction.names[index]
        if len(mine) and (feature[mine].min() < 0 or feature[mine].max() >= len(keypoints)):
            raise InputError(f"write_scene: observations in {name} name keypoints outside 0..{len(keypoints) - 1}")
        offset = np.abs(keypoints[feature[mine]] - pixel[mine]).max(initial=0.0)
        if not offset <= KEYPOINT_PIXEL_ATOL:
            raise InputError(
                f"write_scene: an observation in {name} lies {offset:.3g} px from its keypoint: the observation's "
                "pixel must be the keypoint it names"
            )
        owners = np.full(len(keypoints), -1, np.int64)
        owners[feature[mine]] = point[mine]
        taken = np.bincount(feature[mine], minlength=len(keypoints))
        if taken.max(initial=0) > 1:
            raise InputError(
                f"write_scene: keypoint {int(np.argmax(taken))} of {name} is in {taken.max()} observations: a "
                "keypoint belongs to one track"
            )
        ids.append(owners)
    return ids


def _check_arrays(reconstruction: Reconstruction, image_paths: Sequence) -> list[int]:
    """The registered indices, after checking the per-image lists have N entries and the points are usable."""
    n = len(reconstruction.names)
    lengths = {
        "image_sizes": len(reconstruction.image_sizes),
        "cameras": len(reconstruction.cameras),
        "distortion": len(reconstruction.distortion),
        "keypoints": len(reconstruction.keypoints),
        "reprojection_error": len(reconstruction.reprojection_error),
        "image_paths": len(image_paths),
    }
    for what, length in lengths.items():
        if length != n:
            raise InputError(f"write_scene: {n} image names but {length} {what}")
    registered = reconstruction.registered
    if not registered:
        raise InputError("write_scene: no image is registered (no camera): there is no scene to write")
    if np.asarray(reconstruction.distortion).shape != (n, 2):
        raise InputError(f"write_scene: distortion must be ({n}, 2) k1, k2, got {np.shape(reconstruction.distortion)}")
    if len(reconstruction.points) == 0:
        raise InputError("write_scene: the reconstruction has no points (a sparse model needs at least one)")
    return registered


def _check_inputs_outside(image_paths: list[Path], out_dir: Path) -> None:
    """Refuse an output folder holding input images: replacing it would delete (or, linked, dangle) them."""
    root = out_dir.resolve()
    for path in image_paths:
        if Path(path).resolve().is_relative_to(root):
            raise InputError(
                f"write_scene: input image {path} lies inside the output folder {out_dir}, which is written anew: "
                "choose another output folder"
            )


def summary(reconstruction: Reconstruction) -> dict:
    """The content of ``sfm.json``: counts, the run's choices, focal source, why images were not registered, and
    each image's mean reprojection error (pixels; None where it has no observation), all JSON-safe."""
    registered = reconstruction.registered
    errors = np.asarray(reconstruction.reprojection_error, dtype=np.float64)
    observations = len(reconstruction.observations)
    return json_safe(
        {
            "images": len(reconstruction.names),
            "registered": [reconstruction.names[i] for i in registered],
            "unregistered": dict(reconstruction.unregistered),
            "points": len(reconstruction.points),
            "observations": observations,
            "mean_track_length": observations / len(reconstruction.points) if len(reconstruction.points) else None,
            "focal_source": reconstruction.focal_source,
            "reprojection_error_px": dict(zip(reconstruction.names, errors, strict=True)),
            "choices": dict(reconstruction.choices),
        }
    )


def _place_images(
    reconstruction: Reconstruction, image_paths: list[Path], registered: list[int], folder: Path, link: bool
) -> None:
    """Copy (byte for byte) or link (absolute symbolic links) each registered image to ``folder/NAME``."""
    for index in registered:
        target = folder / reconstruction.names[index]
        target.parent.mkdir(parents=True, exist_ok=True)
        if link:
            os.symlink(Path(image_paths[index]).resolve(), target)
        else:
            shutil.copyfile(image_paths[index], target)


def write_scene(
    reconstruction: Reconstruction,
    out_dir: str | Path,
    image_paths: Sequence[str | Path],
    *,
    link: bool = False,
    overwrite: bool = False,
    mask_paths: Sequence[str | Path] | None = None,
) -> Path:
    """Write a reconstruction as a scene folder (module docstring) that :func:`ibmgpu.load_scene` reads.

    Args:
        reconstruction: the result, N images (registered or not).
        out_dir: the scene folder to create; its parent must exist.
        image_paths: N input image files, in ``reconstruction.names`` order (only registered ones are used).
        link: symbolic links to the input images (absolute paths) instead of copies.
        overwrite: replace an existing ``out_dir`` as a whole (after the new folder is complete).
        mask_paths: N mask files (non-zero = object), in ``reconstruction.names`` order, or None; the registered
            images' masks go to ``masks/STEM.png`` (0 / 255), where ``load_scene`` finds them.

    Returns:
        The scene folder written (a symbolic link given as ``out_dir`` is followed).

    Raises:
        InputError: before anything is written: an existing ``out_dir`` without ``overwrite``, a missing or
            unwritable parent, inputs inside ``out_dir``, arrays that disagree, observations outside the
            registered images or off their keypoints, missing images or images of another size than the camera.
        WriteError: writing failed (full disk, ...); nothing is left at ``out_dir`` (or the old folder is kept).
    """
    if not isinstance(reconstruction, Reconstruction):
        raise InputError(f"write_scene: reconstruction must be a Reconstruction, got {type(reconstruction).__name__}")
    out_dir = check_output_folder(out_dir, overwrite=overwrite)
    image_paths = [Path(path) for path in image_paths]
    registered = _check_arrays(reconstruction, image_paths)
    _check_names(reconstruction, registered)
    _check_images(reconstruction, image_paths, registered)
    _check_inputs_outside(image_paths, out_dir)
    keypoint_points = _keypoint_points(reconstruction, registered)
    with atomic_folder(out_dir, overwrite=overwrite) as folder:
        write_colmap(
            folder / MODEL_FOLDER,
            [reconstruction.cameras[i] for i in registered],
            [reconstruction.names[i] for i in registered],
            distortion=np.asarray(reconstruction.distortion, dtype=np.float64)[registered],
            shared_intrinsics=True,
            keypoints=[reconstruction.keypoints[i] for i in registered],
            keypoint_points=keypoint_points,
            points=reconstruction.points,
            colors=reconstruction.colors,
        )
        save_points(reconstruction.points, folder / MODEL_FOLDER / POINTS_FILE, reconstruction.colors)
        write_text(folder / SUMMARY_FILE, json.dumps(summary(reconstruction), indent=2, allow_nan=False) + "\n")
        _place_images(reconstruction, image_paths, registered, folder / IMAGE_FOLDER, link)
        if mask_paths is not None:
            _write_masks(reconstruction, [Path(p) for p in mask_paths], registered, folder / MASK_FOLDER)
    return out_dir


def _write_masks(reconstruction: Reconstruction, mask_paths: list[Path], registered: list[int], folder: Path) -> None:
    """Each registered image's mask as ``folder/STEM.png`` (0 / 255, the image's size)."""
    import cv2

    for index in registered:
        mask = read_mask(mask_paths[index])
        width, height = reconstruction.image_sizes[index]
        if mask.shape != (height, width):
            raise InputError(
                f"write_scene: mask {mask_paths[index]} is {mask.shape[1]}x{mask.shape[0]}, its image "
                f"{reconstruction.names[index]} {width}x{height}"
            )
        target = (folder / reconstruction.names[index]).with_suffix(".png")
        target.parent.mkdir(parents=True, exist_ok=True)
        _, encoded = cv2.imencode(".png", mask.astype(np.uint8) * 255)
        write_bytes(target, encoded.tobytes())
