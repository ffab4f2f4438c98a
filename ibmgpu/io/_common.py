"""What every scene reader returns, and helpers shared by the readers and writers."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError, SceneFormatError
from .images import image_size


@dataclass
class SceneRecord:
    """Cameras and image files of a scene, as read from its camera file (images not decoded).

    Attributes:
        names: image file names (relative to ``image_dir``), one per view.
        cameras: one :class:`Camera` per view (pinhole; distortion, if any, is undone by ``image_transforms``).
        image_paths: one file per view.
        image_transforms: per-view callables applied to decoded images (undistortion), or None.
        mask_transforms: the same for masks (nearest-neighbour), or None.
        notes: choices the reader made that the user should see (e.g. how images were paired with matrices).
        silhouette_views: indices of the views the scene lists as giving good silhouettes, or None.
    """

    names: list[str]
    cameras: list[Camera]
    image_paths: list[Path]
    image_transforms: list[Callable | None] = field(default_factory=list)
    mask_transforms: list[Callable | None] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    silhouette_views: list[int] | None = None


def read_text(path: Path) -> str:
    """The text of a camera file, without a leading byte-order mark (Windows editors write one), or a
    SceneFormatError for a missing, unreadable or non-text file."""
    try:
        return path.read_text(encoding="utf-8").removeprefix("\ufeff")
    except FileNotFoundError:
        raise SceneFormatError("file not found", path) from None
    except UnicodeDecodeError as error:
        raise SceneFormatError(f"not a text file ({error.reason} at byte {error.start})", path) from None
    except OSError as error:
        raise SceneFormatError(f"cannot read file ({error.strerror})", path) from None


def read_json(path: Path) -> tuple[str, object]:
    """(text, parsed content) of a JSON camera file, or a SceneFormatError naming the file and the line."""
    text = read_text(path)
    return text, parse_json(text, path)


def parse_json(text: str, path: Path):
    """The parsed JSON ``text`` of the file ``path``, or a SceneFormatError naming it (and the line): invalid
    syntax, nesting too deep for Python's parser, or an integer with more digits than Python converts."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise SceneFormatError(f"not valid JSON ({error.msg})", path, error.lineno) from None
    except RecursionError:
        raise SceneFormatError(
            "JSON nested too deeply to read (thousands of [ or {): not a camera file", path
        ) from None
    except ValueError as error:  # Python refuses to convert an integer of more than 4300 digits
        raise SceneFormatError(f"not usable JSON ({str(error).split(';')[0]})", path) from None


# A number as camera files write it: ASCII digits, optional sign, point and exponent. Python's float() and int()
# also take "1_000" and non-ASCII digits ("３"), which no camera file means: refused, not read as 1000 or 3.
_FLOAT = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?", re.ASCII)
_INTEGER = re.compile(r"[+-]?\d{1,18}", re.ASCII)  # ids and sizes: 18 digits fit int64 (int() refuses 4300+)
_NON_FINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.ASCII | re.IGNORECASE)


def shown(token: str, limit: int = 40) -> str:
    """``repr(token)``, cut short: a hostile token may be thousands of characters."""
    return repr(token if len(token) <= limit else token[:limit] + "...")


def is_float(token: str) -> bool:
    """Whether ``token`` is a plain ASCII decimal number (``-1.5``, ``2e-3``; no ``1_000``, ``nan`` or ``３``)."""
    return _FLOAT.fullmatch(token) is not None


def is_integer(token: str) -> bool:
    """Whether ``token`` is a plain ASCII integer of at most 18 digits (``12``, ``-3``; no ``1_000`` or ``３``)."""
    return _INTEGER.fullmatch(token) is not None


def parse_floats(tokens: list[str], path: Path, line: int, what: str) -> np.ndarray:
    """Tokens (plain ASCII decimal numbers) to a finite float64 array, or a SceneFormatError naming the file, the
    line and the token."""
    for token in tokens:
        if _NON_FINITE.fullmatch(token):
            raise SceneFormatError(f"{what}: NaN or infinity ({shown(token)})", path, line)
        if not is_float(token):
            raise SceneFormatError(
                f"{what}: {shown(token)} is not a number (write plain decimal numbers such as -1.5 or 2e-3)",
                path,
                line,
            )
    values = np.array([float(token) for token in tokens], dtype=np.float64)
    if not np.all(np.isfinite(values)):
        token = tokens[int(np.argmin(np.isfinite(values)))]
        raise SceneFormatError(f"{what}: {shown(token)} is beyond float64's range", path, line)
    return values


def parse_int(token: str, path: Path, line: int, what: str) -> int:
    """A plain ASCII integer token, or a SceneFormatError naming the file, the line, ``what`` and the token."""
    if not is_integer(token):
        raise SceneFormatError(f"{what} must be an integer (plain digits), got {shown(token)}", path, line)
    return int(token)


def camera_image_size(
    path: Path, source: Path, line: int | None, *, declared: tuple[int, int] | None = None, where: str = ""
) -> tuple[int, int]:
    """(width, height) of an image a camera file names, from its header; with ``declared`` (the size the camera
    file gives), an image of another size is refused with both sizes. Errors name the image, the camera file and
    its line (``where`` prefixes the message, e.g. "frame 3: ")."""
    try:
        size = image_size(path)
    except SceneFormatError as error:
        raise SceneFormatError(f"{where}{error} (named here)", source, line) from None
    if declared is not None and size != tuple(declared):
        raise SceneFormatError(
            f"{where}image {path} is {size[0]}x{size[1]} but its camera is {declared[0]}x{declared[1]}: "
            "give the camera the image's size or use the image the camera was calibrated with",
            source,
            line,
        )
    return size


class UniqueViews:
    """Refuses an image name (or id) a camera file lists twice, naming both places: each view appears once."""

    def __init__(self, source: Path, what: str = "image", fix: str = "list each view once"):
        self.source, self.what, self.fix, self._seen = source, what, fix, {}

    def add(self, key, shown: str, line: int | None, place: str | None = None) -> None:
        """Record ``key`` (shown as ``shown``) at ``line`` / ``place`` (e.g. "frame 3"), or raise if seen."""
        place = place or (f"line {line}" if line is not None else "earlier")
        if key in self._seen:
            raise SceneFormatError(
                f"{self.what} {shown} appears twice (first at {self._seen[key]}, again at {place}): {self.fix}",
                self.source,
                line,
            )
        self._seen[key] = place


def path_key(path: Path) -> str:
    """A key under which two spellings of one file (``./a.png``, ``a.png``) compare equal."""
    return os.path.normcase(os.path.normpath(str(path)))


def json_key_lines(text: str, key: str, count: int) -> list[int | None]:
    """The 1-based line of each ``"key":`` in a JSON text, when it occurs exactly ``count`` times (one per entry
    of a list), else ``count`` Nones: line numbers for messages about JSON list entries."""
    starts = [match.start() for match in re.finditer(rf'"{re.escape(key)}"\s*:', text)]
    if len(starts) != count:
        return [None] * count
    lines, line, previous = [], 1, 0
    for start in starts:
        line += text.count("\n", previous, start)
        lines.append(line)
        previous = start
    return lines


def make_camera(K, R, t, width: int, height: int, path: Path, line: int | None, *, where: str = "") -> Camera:
    """A Camera, with any validation failure re-raised as a SceneFormatError naming the file and line."""
    try:
        return Camera(K, R, t, width=width, height=height)
    except ValueError as error:
        raise SceneFormatError(f"{where}{error}", path, line) from None


def check_writable(cameras, names, writer: str, *, skew: bool = True) -> None:
    """Refuse what a camera file cannot hold: a count mismatch, an unknown image size, a mirror-image camera
    (``cheirality = -1``: K, R, t files assume the scene in front), or skew when the format has none."""
    if len(cameras) != len(names):
        raise InputError(f"{writer}: {len(cameras)} cameras but {len(names)} names")
    for camera, name in zip(cameras, names, strict=True):
        if camera.image_size is None:
            raise InputError(f"{writer}: the camera for {name} has no image size")
        if camera.cheirality != 1:
            raise InputError(
                f"{writer}: the camera for {name} is a mirror-image calibration (cheirality -1), "
                "which K, R, t files cannot hold"
            )
        if not skew and abs(camera.K[0, 1]) > 1e-12 * camera.K[0, 0]:
            raise InputError(f"{writer}: the camera for {name} has skew, which this format cannot hold")


def fmt(value: float) -> str:
    """Shortest text that reads back to the same float64."""
    return repr(float(value))


class Undistorter:
    """Undo lens distortion (OpenCV model ``k1 k2 p1 p2``) so the view becomes the pinhole camera ``K``.

    The undistorted image keeps the size and intrinsics K; its maps are built on first use and kept.
    ``image(rgb)`` resamples bilinearly, ``mask(mask)`` by nearest neighbour (masks stay binary).
    """

    def __init__(self, K: np.ndarray, coefficients, width: int, height: int):
        self.K = np.asarray(K, dtype=np.float64)
        self.coefficients = np.asarray(coefficients, dtype=np.float64)
        self.size = (int(width), int(height))
        self._maps = None

    @property
    def is_identity(self) -> bool:
        return not np.any(self.coefficients)

    def _get_maps(self):
        import cv2

        if self._maps is None:
            self._maps = cv2.initUndistortRectifyMap(self.K, self.coefficients, None, self.K, self.size, cv2.CV_32FC1)
        return self._maps

    def image(self, image: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.remap(image, *self._get_maps(), interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def mask(self, mask: np.ndarray) -> np.ndarray:
        import cv2

        resampled = cv2.remap(mask.astype(np.uint8), *self._get_maps(), interpolation=cv2.INTER_NEAREST)
        return resampled.astype(bool)


MIN_UNDISTORTED_INSIDE = 0.5  # share of an undistorted image that must come from inside the photographed one


def check_distortion(K, coefficients, width: int, height: int, path, line: int | None = None, where: str = "") -> None:
    """SceneFormatError (naming ``path`` and ``line``) for lens distortion (OpenCV ``k1 k2 p1 p2 [k3]``) that cannot
    be a lens over this image.

    The distorted radius ``r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` must be positive and increasing in the undistorted
    radius r from the centre out to the image's farthest corner (normalised coordinates): otherwise two radii map
    to one pixel and the undistortion folds the image (``k1=-50``). And at least
    :data:`MIN_UNDISTORTED_INSIDE` of the undistorted image must come from inside the photographed one
    (``k1=1e6`` sends every pixel outside: a black image that later passes blame on the masks).
    """
    k = np.zeros(5)
    values = np.asarray(coefficients, dtype=np.float64).ravel()[:5]
    k[: len(values)] = values
    if not np.any(k):
        return
    k1, k2, p1, p2, k3 = k
    shown_k = " ".join(f"{name}={value:g}" for name, value in zip(("k1", "k2", "p1", "p2", "k3"), k, strict=True))
    if not np.all(np.isfinite(k)):
        raise SceneFormatError(f"{where}distortion {shown_k} must be finite numbers", path, line)
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    corners_u, corners_v = (np.array([0.0, width - 1.0]) - cx) / fx, (np.array([0.0, height - 1.0]) - cy) / fy
    r_max = float(np.sqrt(np.max(corners_u**2) + np.max(corners_v**2)))
    r = np.linspace(0.0, r_max, 2001)
    r2 = r * r
    factor = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    slope = 1 + 3 * k1 * r2 + 5 * k2 * r2**2 + 7 * k3 * r2**3  # d/dr of r * factor
    bad = (factor <= 0) | (slope <= 0)
    if bad.any():
        first = float(r[np.argmax(bad)])
        raise SceneFormatError(
            f"{where}distortion {shown_k} is not a lens over this {width}x{height} image: the distorted radius stops "
            f"increasing at normalised radius {first:.3g} (the corners are at {r_max:.3g}), so the undistortion "
            "would fold the image; check the coefficients (their order is k1 k2 p1 p2 [k3]) and the focal length",
            path,
            line,
        )
    u, v = np.meshgrid(np.linspace(0, width - 1, 64), np.linspace(0, height - 1, 48))
    x, y = (u - cx) / fx, (v - cy) / fy
    q = x * x + y * y
    radial = 1 + k1 * q + k2 * q**2 + k3 * q**3
    xd = x * radial + 2 * p1 * x * y + p2 * (q + 2 * x * x)
    yd = y * radial + p1 * (q + 2 * y * y) + 2 * p2 * x * y
    ud, vd = fx * xd + cx, fy * yd + cy
    inside = float(np.mean((ud >= -0.5) & (ud <= width - 0.5) & (vd >= -0.5) & (vd <= height - 0.5)))
    if inside < MIN_UNDISTORTED_INSIDE:
        raise SceneFormatError(
            f"{where}distortion {shown_k} sends {1 - inside:.0%} of the undistorted {width}x{height} image outside "
            "the photographed one (it would come out black): check the coefficients (their order is k1 k2 p1 p2 "
            "[k3]) and the focal length",
            path,
            line,
        )


def undistortion_transforms(K, coefficients, width, height) -> tuple[Callable | None, Callable | None]:
    """(image transform, mask transform) for a view, or (None, None) when there is no distortion."""
    undistorter = Undistorter(K, coefficients, width, height)
    if undistorter.is_identity:
        return None, None
    return undistorter.image, undistorter.mask
