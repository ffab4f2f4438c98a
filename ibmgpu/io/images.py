"""Image files: cheap size reads from headers, completeness checks, and a lazy sequence of images or masks.

Scenes load images lazily: a 1 000-image scene at 12 Mpixel is ~36 GB of RGB, more than a workstation holds,
while most passes touch a subset (``--views``) or stream views one at a time. So ``load_scene`` only reads
each file's header and ending (size, existence, truncation: errors surface at load time, naming the file) and
decodes on access.

Files are read by Python and decoded from memory (``cv2.imdecode``), never opened by OpenCV by name: OpenCV
crashes on paths that are not valid UTF-8. A JPEG without its end-of-image marker ``FF D9`` or a PNG without its
``IEND`` chunk is truncated (libjpeg would decode it with a warning on stderr): refused unless the caller passes
``allow_truncated=True``, which decodes what the file holds (the missing end is grey or absent) and warns once.
"""

from __future__ import annotations

import struct
import warnings
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import SceneFormatError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".pnm", ".bmp", ".tif", ".tiff")
TRUNCATED_FIX = (
    "copy the file again, or use what it holds: --allow-truncated on the command line, allow_truncated=True in Python"
)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = struct.pack(">I4sI", 0, b"IEND", zlib.crc32(b"IEND"))
_JPEG_START, _JPEG_END = b"\xff\xd8", b"\xff\xd9"
_JPEG_SIZE_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame segments
TWELVE_BIT_SHIFT = 4  # read_rgb: a 16-bit image whose values all fit 12 bits holds 12-bit data
_PART, _LARGEST_PART = 1 << 16, 1 << 24  # bytes read from a file's start or end for its header or ending
_warned_truncated: set[str] = set()


def _png_size(data) -> tuple[int, int] | None:
    if len(data) >= 24 and data[:8] == _PNG_SIGNATURE and data[12:16] == b"IHDR":
        return struct.unpack(">II", data[16:24])
    return None


def _png_complete(data: bytes) -> bool:
    """Whether the chunks run whole up to ``IEND`` (other data may follow)."""
    if data.endswith(_PNG_END):
        return True
    position = 8
    while position + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[position : position + 8])
        position += 12 + length
        if position > len(data):
            return False
        if kind == b"IEND":
            return True
    return False


def _jpeg_markers(data):
    """Yield (marker, payload offset, payload length) of a JPEG's segments in order, skipping entropy-coded data,
    until ``EOI`` (yielded) or a byte where a marker should be but is not (a truncated or corrupt stream)."""
    position, end = 2, len(data)
    while position + 2 <= end:
        if data[position] != 0xFF:
            return
        marker = data[position + 1]
        if marker == 0xFF:  # a fill byte before a marker
            position += 1
            continue
        position += 2
        if marker == 0xD9 or marker == 0x01 or 0xD0 <= marker <= 0xD8:  # no length field
            yield marker, position, 0
            if marker == 0xD9:
                return
            continue
        if position + 2 > end:
            return
        (length,) = struct.unpack(">H", data[position : position + 2])
        if length < 2:
            return
        yield marker, position + 2, length - 2
        position += length
        if marker == 0xDA:  # a scan: its data runs to the first FF not followed by 00 (stuffing) or a restart
            while True:
                position = data.find(b"\xff", position)
                if position < 0 or position + 1 >= end:
                    return
                following = data[position + 1]
                if following != 0 and not 0xD0 <= following <= 0xD7:
                    break
                position += 2


def _jpeg_size(data) -> tuple[int, int] | None:
    for marker, offset, length in _jpeg_markers(data):
        if marker in _JPEG_SIZE_MARKERS:
            if length < 5 or offset + 5 > len(data):
                return None
            height, width = struct.unpack(">HH", data[offset + 1 : offset + 5])
            return width, height
    return None


def _jpeg_complete(data: bytes) -> bool:
    """Whether the stream reaches ``EOI``: at the very end before any zero padding (the usual case), or earlier
    with other data after it (e.g. a phone's motion-photo video)."""
    return data.rstrip(b"\0").endswith(_JPEG_END) or any(marker == 0xD9 for marker, _, _ in _jpeg_markers(data))


def _header_size(data) -> tuple[int, int] | None:
    if data[:8] == _PNG_SIGNATURE:
        return _png_size(data)
    if data[:2] == _JPEG_START:
        return _jpeg_size(data)
    return None


def _truncation(data: bytes) -> tuple[str, bytes] | None:
    """(why the file is truncated, the end marker that lets a decoder finish), or None: complete or not a PNG or
    JPEG (whose decoders refuse a truncated file by themselves)."""
    if data[:8] == _PNG_SIGNATURE and not _png_complete(data):
        return "truncated PNG: the file ends before its IEND chunk", _PNG_END
    if data[:2] == _JPEG_START and not _jpeg_complete(data):
        return "truncated JPEG: the file ends before its end-of-image marker FF D9", _JPEG_END
    return None


def _read(path: Path, what: str, part: int | None = None) -> bytes:
    """The file's bytes, or only its first ``part`` (> 0) or last ``-part`` (< 0) bytes; a SceneFormatError
    naming the file when it cannot be read. (Plain reads, not mmap: a file cut meanwhile reads short, not SIGBUS.)"""
    try:
        with open(path, "rb") as f:
            if part is None:
                return f.read()
            if part < 0:
                f.seek(max(0, f.seek(0, 2) + part))
            return f.read(abs(part))
    except FileNotFoundError:
        raise SceneFormatError(f"{what} file not found", path) from None
    except IsADirectoryError:
        raise SceneFormatError(f"{what} file not found (a folder has this name)", path) from None
    except OSError as error:
        raise SceneFormatError(f"cannot read {what} file ({error.strerror})", path) from None


def _refuse_or_warn(path: Path, reason: str, allow_truncated: bool) -> None:
    if not allow_truncated:
        raise SceneFormatError(f"{reason}; {TRUNCATED_FIX}", path)
    if str(path) not in _warned_truncated:
        _warned_truncated.add(str(path))
        warnings.warn(f"{path}: {reason}; decoding what it holds (allow_truncated=True)", UserWarning, stacklevel=2)


def check_complete(path: str | Path, *, allow_truncated: bool = False, what: str = "image") -> bool:
    """Whether a PNG or JPEG file is truncated, reading its first and last bytes (and the whole file only when its
    end is not the usual one).

    Returns:
        True when truncated and ``allow_truncated`` (it warns once), False when complete or another format.

    Raises:
        SceneFormatError: the file is missing, or truncated and not allowed, naming it and the fix.
    """
    path = Path(path)
    head, tail = _read(path, what, 8), _read(path, what, -_PART)
    if head[:2] == _JPEG_START and tail.rstrip(b"\0").endswith(_JPEG_END):
        return False
    if head[:8] == _PNG_SIGNATURE and tail.endswith(_PNG_END):
        return False
    found = _truncation(_read(path, what)) if head[:2] == _JPEG_START or head[:8] == _PNG_SIGNATURE else None
    if found is not None:
        _refuse_or_warn(path, found[0], allow_truncated)
    return found is not None


def to_grey(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey levels 0..255 of an RGB or grey image."""
    image = np.asarray(image)
    if image.ndim == 3:
        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY).astype(np.float32)
    return image.astype(np.float32)


def folder_images(folder: str | Path) -> list[Path]:
    """Image files directly in ``folder``, sorted by name (empty when there are none).

    Raises:
        SceneFormatError: the folder is missing, or holds a symbolic link named as an image whose target is gone
            (a photo that is not there: refused rather than left out unsaid).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneFormatError("folder not found", folder)
    named = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
    for path in sorted(named):
        if path.is_symlink() and not path.exists():
            raise SceneFormatError(
                f"a symbolic link to {path.readlink()}, which does not exist: restore the file or remove the link",
                path,
            )
    return sorted(p for p in named if p.is_file())


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file, from its header where the format allows (PNG, JPEG), else by decoding.

    Raises:
        SceneFormatError: the file is missing or not a readable image.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneFormatError("image file not found", path)
    size, part = None, _PART
    while size is None and part:  # a JPEG's frame header usually lies in its first 64 kB, behind EXIF
        head = _read(path, "image", part)
        size = _header_size(head)
        part = 16 * part if len(head) == part and part < _LARGEST_PART else 0
    if size is None:
        image = _decode(path, allow_truncated=False, what="image")
        size = (image.shape[1], image.shape[0])
    return int(size[0]), int(size[1])


def _decode(path: Path, *, allow_truncated: bool, what: str) -> np.ndarray:
    """The file decoded as it is stored (no EXIF rotation), after the truncation check; its size must be the
    header's."""
    path = Path(path)
    data = _read(path, what)
    found = _truncation(data)
    if found is not None:
        _refuse_or_warn(path, found[0], allow_truncated)
        data += found[1]  # lets the decoder finish instead of failing on the missing end
    # a PNG cut inside its pixel data: libpng gives up on it (and says so on stderr), Pillow keeps the rows it has
    image = _decode_what_is_there(data) if found is not None and data[:8] == _PNG_SIGNATURE else None
    if image is None:
        try:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
        except cv2.error:
            image = None
    if image is None or image.size == 0:
        detail = f" ({found[0]})" if found else ""
        raise SceneFormatError(f"not a readable {what}{detail}", path)
    size = _header_size(data)
    if size is not None and size != (image.shape[1], image.shape[0]):
        raise SceneFormatError(
            f"the header says {size[0]}x{size[1]} but the {what} decodes to {image.shape[1]}x{image.shape[0]}", path
        )
    return image


def _decode_what_is_there(data: bytes) -> np.ndarray | None:
    """A truncated file decoded by Pillow, which keeps the rows it could read (the rest black), in OpenCV's channel
    order (BGR, BGRA) and depth; None when Pillow cannot either."""
    import io

    from PIL import Image, ImageFile

    previous = ImageFile.LOAD_TRUNCATED_IMAGES
    ImageFile.LOAD_TRUNCATED_IMAGES = True
    try:
        with Image.open(io.BytesIO(data)) as opened:
            opened.load()
            array = np.asarray(opened)
    except (OSError, ValueError, SyntaxError):
        return None
    finally:
        ImageFile.LOAD_TRUNCATED_IMAGES = previous
    if array.dtype == np.int32:  # Pillow's 16-bit grey
        array = array.astype(np.uint16)
    if array.ndim == 3 and array.shape[2] in (3, 4):
        array = np.concatenate([array[:, :, 2::-1], array[:, :, 3:]], axis=2)
    return np.ascontiguousarray(array)


def read_rgb(path: str | Path, *, allow_truncated: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 RGB image (grey images are replicated, alpha dropped, 16-bit scaled to 8-bit).

    16-bit files: cameras often store 12-bit data in them (0..4095), which the top 8 bits would make almost black.
    An image whose largest value is below 4096 is read as 12-bit data (shifted right by 4 bits), any other as
    16-bit (shifted right by 8). So every image of a 12-bit camera gets the same scale; a 16-bit image darker
    than 1/16 of full scale is read as 12-bit too (brighter by 16x): keep the views of one scene in one format.
    """
    image = _decode(path, allow_truncated=allow_truncated, what="image")
    if image.dtype == np.uint16:
        shift = TWELVE_BIT_SHIFT if int(image.max()) < 1 << 12 else 8
        image = (image >> shift).astype(np.uint8)
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        image = image[:, :, :3]
    return np.ascontiguousarray(image[:, :, ::-1])


def read_mask(path: str | Path, *, allow_truncated: bool = False) -> np.ndarray:
    """(H, W) bool mask: non-zero (in any colour channel) is object; in an image with an alpha channel that is not
    constant (a cut-out), non-zero alpha is object instead."""
    image = _decode(path, allow_truncated=allow_truncated, what="mask image")
    if image.ndim == 2:
        return image != 0
    if image.shape[2] in (2, 4):  # grey + alpha, BGRA
        alpha = image[:, :, -1]
        if alpha.min() != alpha.max():
            return alpha != 0
        image = image[:, :, :-1]
    return image.any(axis=2)


@dataclass(frozen=True)
class _Composed:
    """``then(first(image))``: a picklable composition (Dask workers decode the views themselves)."""

    first: Callable[[np.ndarray], np.ndarray]
    then: Callable[[np.ndarray], np.ndarray]

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return self.then(self.first(image))


@dataclass(frozen=True)
class Resized:
    """An image (or a mask) resized to ``size`` (width, height): area-averaged colours, nearest-neighbour masks."""

    size: tuple[int, int]

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if image.dtype == bool:
            return cv2.resize(image.astype(np.uint8), self.size, interpolation=cv2.INTER_NEAREST) > 0
        return cv2.resize(image, self.size, interpolation=cv2.INTER_AREA)


class LazyImages(Sequence):
    """A read-only sequence of images decoded on access.

    ``images[i]`` decodes file i (then applies ``transform``, e.g. undistortion); ``images[a:b]`` is a lazy
    sub-sequence; ``images.stack()`` decodes all into one array.

    Args:
        paths: one file per view.
        reader: ``reader(path, allow_truncated=...)`` -> array, e.g. :func:`read_rgb` (H, W, 3) uint8 or
            :func:`read_mask` (H, W) bool.
        transforms: optional per-view callables applied after decoding (None = identity).
        sizes: optional per-view (width, height) the files had when the scene was loaded: a file that decodes to
            another size (changed since) raises SceneFormatError instead of reaching the kernels.
        allow_truncated: passed to ``reader``.
    """

    def __init__(
        self,
        paths: Sequence[Path],
        reader: Callable[..., np.ndarray],
        transforms: Sequence[Callable[[np.ndarray], np.ndarray] | None] | None = None,
        *,
        sizes: Sequence[tuple[int, int] | None] | None = None,
        allow_truncated: bool = False,
    ):
        self.paths = [Path(p) for p in paths]
        self._reader = reader
        self._transforms = list(transforms) if transforms is not None else [None] * len(self.paths)
        self._sizes = list(sizes) if sizes is not None else [None] * len(self.paths)
        self.allow_truncated = allow_truncated

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.subset(range(len(self))[index])
        path = self.paths[index]
        image = self._reader(path, allow_truncated=self.allow_truncated)
        expected = self._sizes[index]
        if expected is not None and (image.shape[1], image.shape[0]) != tuple(expected):
            raise SceneFormatError(
                f"decodes to {image.shape[1]}x{image.shape[0]} but was {expected[0]}x{expected[1]} when the scene "
                "was loaded (the file changed since): load the scene again",
                path,
            )
        transform = self._transforms[index]
        return image if transform is None else transform(image)

    def subset(self, indices: Sequence[int]) -> LazyImages:
        """The views at ``indices``, still lazy."""
        return LazyImages(
            [self.paths[i] for i in indices],
            self._reader,
            [self._transforms[i] for i in indices],
            sizes=[self._sizes[i] for i in indices],
            allow_truncated=self.allow_truncated,
        )

    def then(self, transforms: Sequence[Callable[[np.ndarray], np.ndarray] | None]) -> LazyImages:
        """The same files, each view's own transform followed by ``transforms[i]`` (None: nothing more)."""
        composed = [
            first if then is None else then if first is None else _Composed(first, then)
            for first, then in zip(self._transforms, transforms, strict=True)
        ]
        return LazyImages(self.paths, self._reader, composed, sizes=self._sizes, allow_truncated=self.allow_truncated)

    def stack(self) -> np.ndarray:
        """All views decoded into one (V, H, W[, 3]) array (they must share one size)."""
        return np.stack([self[i] for i in range(len(self))])

    def __repr__(self) -> str:
        return f"LazyImages({len(self)} files, first={self.paths[0].name if self.paths else None})"
