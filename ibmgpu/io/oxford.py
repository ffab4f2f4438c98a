"""Oxford VGG multi-view sets: projection matrices only, from ``viff.xml`` (OpenCV FileStorage, keys
``viffNNN_matrix``) or a MATLAB ``.mat`` holding a cell array ``P`` (one 3x4 per image, in image order).

Matrices are known up to scale and sign: :func:`orient_projections` picks the sign that puts the scene in front,
then :meth:`Camera.from_P` recovers K, R, t by RQ decomposition. The dinosaur turntable is a mirror-image
calibration (det < 0 once oriented), so its cameras come out with ``cheirality = -1``.
Images are matched by number: ``viffNNN_matrix`` <-> ``viff.NNN.*``; for a ``.mat``, the folder's images sorted.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..camera import Camera, orient_projections
from ..errors import SceneFormatError
from ._common import SceneRecord
from .images import folder_images, image_size

_VIFF_KEY = re.compile(r"<(viff(\d+)_matrix)\b")


def _cameras_from_matrices(matrices: list[np.ndarray], paths: list[Path], source: Path) -> SceneRecord:
    sizes = [image_size(path) for path in paths]
    for index, P in enumerate(matrices):
        if not np.all(np.isfinite(P)):
            raise SceneFormatError(f"matrix {index} ({paths[index].name}) contains NaN or infinity", source)
    try:
        matrices = orient_projections(matrices, sizes)
    except np.linalg.LinAlgError:
        raise SceneFormatError("a matrix has a singular left 3x3 block (not a finite camera)", source) from None
    cameras = []
    for index, (P, path, (width, height)) in enumerate(zip(matrices, paths, sizes, strict=True)):
        try:
            cameras.append(Camera.from_P(P, width=width, height=height))
        except ValueError as error:
            raise SceneFormatError(f"matrix {index} ({path.name}): {error}", source) from None
    return SceneRecord([p.name for p in paths], cameras, paths)


def read_viff_xml(xml_file: str | Path) -> SceneRecord:
    """Read ``viff.xml``: one ``viffNNN_matrix`` (3x4) per image ``viff.NNN.<ext>`` beside it."""
    import cv2

    xml_file = Path(xml_file)
    keys = sorted({(int(number), key) for key, number in _VIFF_KEY.findall(xml_file.read_text(errors="replace"))})
    if not keys:
        raise SceneFormatError("no viffNNN_matrix entries (expected an OpenCV FileStorage of 3x4 matrices)", xml_file)
    try:
        storage = cv2.FileStorage(str(xml_file), cv2.FILE_STORAGE_READ)
        opened = storage.isOpened()
    except (cv2.error, SystemError) as error:  # OpenCV's parser raises through a SystemError on malformed XML
        raise SceneFormatError(
            f"OpenCV cannot parse this FileStorage file ({str(error).strip()[:200]})", xml_file
        ) from None
    if not opened:
        raise SceneFormatError("OpenCV cannot parse this FileStorage file", xml_file)
    images = {}
    for path in folder_images(xml_file.parent):
        match = re.fullmatch(r"viff\.(\d+)", path.stem)
        if match:
            images[int(match.group(1))] = path
    matrices, paths = [], []
    for number, key in keys:
        try:
            matrix = storage.getNode(key).mat()
        except (cv2.error, SystemError):
            matrix = None
        if matrix is None or matrix.shape != (3, 4):
            raise SceneFormatError(f"{key} is not a 3x4 matrix", xml_file)
        if number not in images:
            raise SceneFormatError(f"{key} has no image viff.{number:03d}.<png|ppm|jpg> beside it", xml_file)
        matrices.append(matrix.astype(np.float64))
        paths.append(images[number])
    storage.release()
    return _cameras_from_matrices(matrices, paths, xml_file)


def read_projection_mat(mat_file: str | Path) -> SceneRecord:
    """Read a MATLAB ``.mat`` with a cell array ``P`` of 3x4 matrices, one per image of the folder (sorted)."""
    import scipy.io

    mat_file = Path(mat_file)
    try:
        contents = scipy.io.loadmat(str(mat_file))
    except Exception as error:  # scipy raises several types for corrupt files
        raise SceneFormatError(f"not a readable MATLAB file ({error})", mat_file) from None
    if "P" not in contents:
        raise SceneFormatError(f"no variable 'P' (found: {[k for k in contents if not k.startswith('__')]})", mat_file)
    cells = np.asarray(contents["P"]).ravel()
    matrices = [np.asarray(cell, dtype=np.float64) for cell in cells] if cells.dtype == object else []
    if not matrices or any(m.shape != (3, 4) for m in matrices):
        raise SceneFormatError("'P' must be a cell array of 3x4 matrices", mat_file)
    paths = folder_images(mat_file.parent)
    if len(paths) != len(matrices):
        raise SceneFormatError(
            f"'P' holds {len(matrices)} matrices but the folder has {len(paths)} images; they pair in sorted order",
            mat_file,
        )
    return _cameras_from_matrices(matrices, paths, mat_file)
