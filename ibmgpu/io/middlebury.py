"""Middlebury multi-view ``*_par.txt``: line 1 = count, then ``name k11..k33 r11..r33 t1 t2 t3`` (P = K [R t]).

Middlebury's calibration uses the OpenCV convention (pixel centres at integers), so values pass through as they are.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ..camera import Camera
from ..errors import InputError, SceneFormatError
from ._common import SceneRecord, atomic_write_text, check_writable, fmt, make_camera, parse_floats, read_text
from .images import image_size

FIELDS_PER_LINE = 22  # name + 9 K + 9 R + 3 t


def read_middlebury(par_file: str | Path) -> SceneRecord:
    """Read a ``*_par.txt``; images are looked up beside it.

    Raises:
        SceneFormatError: a wrong count, a short or long line, a non-number, NaN, a non-rotation R, or a missing
            image, naming the file and the 1-based line.
    """
    par_file = Path(par_file)
    lines = [(number, text) for number, text in enumerate(read_text(par_file).splitlines(), 1) if text.strip()]
    if not lines:
        raise SceneFormatError("empty camera file (expected a count on line 1)", par_file, 1)
    first_number, first = lines[0]
    try:
        count = int(first.split()[0])
    except ValueError:
        raise SceneFormatError(
            f"line 1 must hold the number of cameras, got {first!r}", par_file, first_number
        ) from None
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
    for number, text in records:
        tokens = text.split()
        if len(tokens) != FIELDS_PER_LINE:
            raise SceneFormatError(
                f"expected {FIELDS_PER_LINE} fields (name, 9 K, 9 R, 3 t), got {len(tokens)}", par_file, number
            )
        values = parse_floats(tokens[1:], par_file, number, "camera parameters")
        image_path = par_file.parent / tokens[0]
        try:
            width, height = image_size(image_path)
        except SceneFormatError as error:
            raise SceneFormatError(f"{error} (named on this line)", par_file, number) from None
        cameras.append(
            make_camera(
                values[:9].reshape(3, 3), values[9:18].reshape(3, 3), values[18:], width, height, par_file, number
            )
        )
        names.append(tokens[0])
        paths.append(image_path)
    return SceneRecord(names, cameras, paths)


def write_middlebury(par_file: str | Path, cameras: Sequence[Camera], names: Sequence[str]) -> None:
    """Write cameras as a ``*_par.txt`` (full float64 precision), atomically."""
    check_writable(cameras, names, "write_middlebury")
    lines = [str(len(cameras))]
    for name, camera in zip(names, cameras, strict=True):
        if any(c.isspace() for c in name):
            raise InputError(f"write_middlebury: image name {name!r} contains white space, which the format forbids")
        numbers = [*camera.K.ravel(), *camera.R.ravel(), *camera.t]
        lines.append(" ".join([name, *map(fmt, numbers)]))
    atomic_write_text(par_file, "\n".join(lines) + "\n")
