"""Middlebury multi-view ``*_par.txt``: line 1 = count, then ``name k11..k33 r11..r33 t1 t2 t3`` (P = K [R t]).

Middlebury's calibration uses the OpenCV convention (pixel centres at integers), so values pass through as they are.
An optional ``<prefix>_good_silhouette_images.txt`` beside ``<prefix>_par.txt`` lists, one name per line, the
views whose silhouettes the authors found usable; it becomes :attr:`SceneRecord.silhouette_views`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ..camera import Camera
from ..errors import InputError, SceneFormatError
from ..outputs import write_text
from . import _common as common

FIELDS_PER_LINE = 22  # name + 9 K + 9 R + 3 t
PAR_SUFFIX = "_par.txt"
SILHOUETTE_SUFFIX = "_good_silhouette_images.txt"


def _content_lines(path: Path) -> list[tuple[int, str]]:
    return [(number, text) for number, text in enumerate(common.read_text(path).splitlines(), 1) if text.strip()]


def read_middlebury(par_file: str | Path) -> common.SceneRecord:
    """Read a ``*_par.txt``; images are looked up beside it, and so is its good-silhouette list.

    Raises:
        SceneFormatError: a wrong count, a short or long line, a non-number, NaN, a non-rotation R, a name listed
            twice, or a missing image, naming the file and the 1-based line.
    """
    par_file = Path(par_file)
    lines = _content_lines(par_file)
    if not lines:
        raise SceneFormatError("empty camera file (expected a count on line 1)", par_file, 1)
    first_number, first = lines[0]
    if not common.is_integer(first.split()[0]):
        raise SceneFormatError(
            f"line 1 must hold the number of cameras (plain digits), got {first!r}", par_file, first_number
        )
    count = int(first.split()[0])
    if count <= 0 or len(first.split()) != 1:
        raise SceneFormatError(f"line 1 must hold a positive camera count alone, got {first!r}", par_file, first_number)
    records = lines[1:]
    if len(records) != count:
        last = records[-1][0] if records else first_number
        raise SceneFormatError(
            f"the file announces {count} cameras but holds {len(records)} camera lines "
            f"({'truncated' if len(records) < count else 'miscounted'})",
            par_file,
            last,
        )
    names, cameras, paths = [], [], []
    unique = common.UniqueViews(par_file, "image name")
    for number, text in records:
        tokens = text.split()
        if len(tokens) != FIELDS_PER_LINE:
            raise SceneFormatError(
                f"expected {FIELDS_PER_LINE} fields (name, 9 K, 9 R, 3 t), got {len(tokens)}", par_file, number
            )
        values = common.parse_floats(tokens[1:], par_file, number, "camera parameters")
        image_path = par_file.parent / tokens[0]
        unique.add(common.path_key(image_path), tokens[0], number)
        width, height = common.camera_image_size(image_path, par_file, number)
        K, R, t = values[:9].reshape(3, 3), values[9:18].reshape(3, 3), values[18:]
        cameras.append(common.make_camera(K, R, t, width, height, par_file, number))
        names.append(tokens[0])
        paths.append(image_path)
    record = common.SceneRecord(names, cameras, paths)
    stem = par_file.name[: -len(PAR_SUFFIX)] if par_file.name.endswith(PAR_SUFFIX) else par_file.stem
    silhouette_file = par_file.with_name(stem + SILHOUETTE_SUFFIX)
    if silhouette_file.is_file():
        record.silhouette_views = read_silhouette_list(silhouette_file, paths)
        listed = set(record.silhouette_views)
        left_out = [name for view, name in enumerate(names) if view not in listed]
        record.notes.append(
            f"{silhouette_file.name} lists {len(record.silhouette_views)} of the {len(names)} views as giving good "
            f"silhouettes (not listed: {', '.join(left_out) or 'none'})"
        )
    return record


def read_silhouette_list(path: Path, image_paths: Sequence[Path]) -> list[int]:
    """Indices (into ``image_paths``, in its order) of the views a good-silhouette list names.

    Raises:
        SceneFormatError: an empty list, a line that is not one name, a name not in the par file or listed twice.
    """
    index = {common.path_key(p): i for i, p in enumerate(image_paths)}
    views, unique = [], common.UniqueViews(path, "image name")
    for number, text in _content_lines(path):
        if len(text.split()) != 1:
            raise SceneFormatError(f"expected one image name per line, got {text.strip()!r}", path, number)
        name = text.strip()
        key = common.path_key(path.parent / name)
        if key not in index:
            raise SceneFormatError(
                f"{name} is not an image of the par file: list only images it names, or remove this line", path, number
            )
        unique.add(key, name, number)
        views.append(index[key])
    if not views:
        raise SceneFormatError("lists no images: list the views with good silhouettes, or remove the file", path)
    return sorted(views)


def write_middlebury(par_file: str | Path, cameras: Sequence[Camera], names: Sequence[str]) -> None:
    """Write cameras as a ``*_par.txt`` (full float64 precision), atomically."""
    common.check_writable(cameras, names, "write_middlebury")
    lines = [str(len(cameras))]
    for name, camera in zip(names, cameras, strict=True):
        if any(c.isspace() for c in name):
            raise InputError(f"write_middlebury: image name {name!r} contains white space, which the format forbids")
        numbers = [*camera.K.ravel(), *camera.R.ravel(), *camera.t]
        lines.append(" ".join([name, *map(common.fmt, numbers)]))
    write_text(par_file, "\n".join(lines) + "\n")
