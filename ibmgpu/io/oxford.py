"""Oxford VGG multi-view sets: projection matrices only, from ``viff.xml`` (OpenCV FileStorage, keys
``viffNNN_matrix``) or a MATLAB ``.mat`` holding a cell array ``P`` (one 3x4 per image, in image order).

Matrices are known up to scale and sign: :func:`orient_projections` picks the sign that puts the scene in front,
then :meth:`Camera.from_P` recovers K, R, t by RQ decomposition. The dinosaur turntable is a mirror-image
calibration (det < 0 once oriented), so its cameras come out with ``cheirality = -1``.

Pairing images with matrices (matrix number: NNN of ``viffNNN_matrix``, or the index i of ``P{i+1}``):
images named ``viff.NNN.<ext>`` pair by number, and must match the matrices exactly (other images are then
ignored); a folder without such names pairs its images in natural sort order (``img2`` before ``img10``), only when
it holds exactly one image per matrix. The rule applied is reported in :attr:`SceneRecord.notes`.
"""

from __future__ import annotations

import re
import zlib
from pathlib import Path

import numpy as np

from ..camera import Camera, orient_projections
from ..errors import SceneFormatError
from ._common import SceneRecord, read_text
from .images import folder_images, image_size

_VIFF_KEY = re.compile(r"<(viff(\d+)_matrix)\b", re.ASCII)
_VIFF_IMAGE = re.compile(r"viff\.(\d{1,9})\.[^.]+", re.ASCII)


def natural_key(name: str) -> list:
    """Sort key comparing digit runs as numbers: ``img2`` < ``img10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def _listing(names: list[str], limit: int = 5) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def pair_images(numbers: list[int], folder: Path, source: Path) -> tuple[list[Path], list[str]]:
    """The image of each matrix number (in the order given) and a note saying how they were paired.

    Raises:
        SceneFormatError: viff.NNN images that do not match the matrices one to one, two images of one number, or
            (without viff.NNN names) another number of images than matrices; naming the numbers or counts.
    """
    images = folder_images(folder)
    numbered: dict[int, Path] = {}
    for path in images:
        match = _VIFF_IMAGE.fullmatch(path.name)
        if match:
            number = int(match.group(1))
            if number in numbered:
                raise SceneFormatError(
                    f"two images have number {number}: {numbered[number].name} and {path.name}; keep one", folder
                )
            numbered[number] = path
    matrices = f"the {len(numbers)} matrices of {source.name}"
    if numbered:
        without_image = [n for n in numbers if n not in numbered]
        without_matrix = sorted(set(numbered) - set(numbers))
        if without_image or without_matrix:
            problems = []
            if without_image:
                problems.append(f"no image viff.NNN.* for matrix {_listing([f'{n:03d}' for n in without_image])}")
            if without_matrix:
                problems.append(f"no matrix for {_listing([numbered[n].name for n in without_matrix])}")
            raise SceneFormatError(
                f"images viff.NNN.* pair with matrix NNN, one to one: {'; '.join(problems)} "
                f"({len(numbered)} viff images, {len(numbers)} matrices); add or remove images to match",
                source,
            )
        notes = [f"paired {len(numbers)} images viff.NNN.* with {matrices} by number"]
        others = [path.name for path in images if path not in numbered.values()]
        if others:
            notes.append(f"ignored {len(others)} image(s) not named viff.NNN.*: {_listing(others)}")
        return [numbered[n] for n in numbers], notes
    if len(images) != len(numbers):
        raise SceneFormatError(
            f"{source.name} holds {len(numbers)} matrices but the folder has {len(images)} images; images not named "
            "viff.NNN.* pair in natural sort order only when there is exactly one per matrix: remove the extra "
            "images, or name them viff.NNN.<ext> after their matrix",
            source,
        )
    ordered = sorted(images, key=lambda path: (natural_key(path.name), path.name))
    return ordered, [
        f"paired {len(numbers)} images with {matrices} in natural sort order "
        f"({ordered[0].name} with the first matrix, {ordered[-1].name} with the last)"
    ]


def _cameras_from_matrices(
    matrices: list[np.ndarray], paths: list[Path], source: Path, labels: list[str]
) -> SceneRecord:
    """Cameras of the matrices (``labels[i]`` names matrix i in ``source``: ``viff003_matrix``, ``P{4}``), each
    refused naming its index, label and image."""
    sizes = [image_size(path) for path in paths]

    def which(index: int) -> str:
        return f"matrix {index} ({labels[index]}, image {paths[index].name})"

    for index, P in enumerate(matrices):
        if not np.all(np.isfinite(P)):
            raise SceneFormatError(f"{which(index)} contains NaN or infinity", source)
        M = P[:, :3]
        if not np.any(M) or np.linalg.matrix_rank(M, tol=1e-12 * np.abs(M).max()) < 3:
            raise SceneFormatError(
                f"{which(index)} has a singular left 3x3 block (rank < 3: not a finite camera): "
                "fix or remove that matrix and its image",
                source,
            )
    try:
        matrices = orient_projections(matrices, sizes)
    except np.linalg.LinAlgError:  # not expected after the rank check above
        raise SceneFormatError("a matrix has a singular left 3x3 block (not a finite camera)", source) from None
    cameras = []
    for index, (P, (width, height)) in enumerate(zip(matrices, sizes, strict=True)):
        try:
            cameras.append(Camera.from_P(P, width=width, height=height))
        except ValueError as error:
            raise SceneFormatError(f"{which(index)}: {error}", source) from None
    return SceneRecord([p.name for p in paths], cameras, paths)


_NON_FINITE_TOKEN = re.compile(r"[+-]?\.?(?:nan|inf|infinity)", re.ASCII | re.IGNORECASE)


def _viff_matrix_problem(text: str, key: str) -> str:
    """Why OpenCV could not read ``key`` as a 3x4 matrix, from its ``<data>`` text: NaN / infinity (which OpenCV's
    parser refuses unless spelled ``.nan`` / ``.inf``), a wrong count of numbers, or a malformed entry."""
    element = re.search(rf"<{key}\b(.*?)</{key}>", text, flags=re.S)
    match = None if element is None else re.search(r"<data>(.*?)</data>", element.group(1), flags=re.S)
    if match is None:
        return "is not a 3x4 matrix (expected an opencv-matrix with rows 3, cols 4 and its <data>)"
    tokens = match.group(1).split()
    if any(_NON_FINITE_TOKEN.fullmatch(token) for token in tokens):
        return "holds NaN or infinity: a camera matrix needs 12 finite numbers"
    if len(tokens) != 12:
        return f"holds {len(tokens)} values in <data>, but a 3x4 matrix has 12"
    return "is not a 3x4 matrix of numbers (check its rows, cols, dt and <data>)"


def _viff_keys(text: str, xml_file: Path) -> list[tuple[int, str]]:
    """(number, key) of each ``viffNNN_matrix`` in the text, sorted by number; a number given twice is refused."""
    lines: dict[int, tuple[str, int]] = {}
    for number, line in enumerate(text.splitlines(), 1):
        for key, digits in _VIFF_KEY.findall(line):
            if len(digits) > 9:  # int() refuses 4300+ digits; no set has a billion images
                raise SceneFormatError(
                    f"viff{digits[:9]}..._matrix: a matrix number of {len(digits)} digits (at most 9)", xml_file, number
                )
            if int(digits) in lines:
                first_key, first_line = lines[int(digits)]
                raise SceneFormatError(
                    f"{key} repeats matrix {int(digits)} ({first_key} on line {first_line}): keep one", xml_file, number
                )
            lines[int(digits)] = (key, number)
    return sorted((number, key) for number, (key, _) in lines.items())


def read_viff_xml(xml_file: str | Path) -> SceneRecord:
    """Read ``viff.xml``: one ``viffNNN_matrix`` (3x4) per image, paired as the module docstring says."""
    import cv2

    xml_file = Path(xml_file)
    text = read_text(xml_file).lstrip("\ufeff")
    keys = _viff_keys(text, xml_file)
    if not keys:
        raise SceneFormatError("no viffNNN_matrix entries (expected an OpenCV FileStorage of 3x4 matrices)", xml_file)
    if not text.lstrip().startswith("<?xml"):  # in memory, OpenCV tells XML by its declaration
        text = '<?xml version="1.0"?>\n' + text
    try:  # parsed from memory: OpenCV crashes on a file name that is not valid UTF-8
        storage = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        opened = storage.isOpened()
    except (cv2.error, SystemError) as error:  # OpenCV's parser raises through a SystemError on malformed XML
        raise SceneFormatError(
            f"OpenCV cannot parse this FileStorage file ({str(error).strip()[:200]})", xml_file
        ) from None
    if not opened:
        raise SceneFormatError("OpenCV cannot parse this FileStorage file", xml_file)
    matrices = []
    for _, key in keys:
        try:
            matrix = storage.getNode(key).mat()
        except (cv2.error, SystemError):
            matrix = None
        if matrix is None:
            raise SceneFormatError(f"{key} {_viff_matrix_problem(text, key)}", xml_file)
        if matrix.shape != (3, 4):
            raise SceneFormatError(f"{key} is a {'x'.join(map(str, matrix.shape))} matrix, not 3x4", xml_file)
        matrices.append(matrix.astype(np.float64))
    storage.release()
    paths, notes = pair_images([number for number, _ in keys], xml_file.parent, xml_file)
    record = _cameras_from_matrices(matrices, paths, xml_file, [key for _, key in keys])
    record.notes.extend(notes)
    return record


# MAT-file v5 (MATLAB 5 to 7): https://www.mathworks.com/help/pdf_doc/matlab/matfile_format.pdf
_MAT_NUMBERS = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 9: "f8", 12: "i8", 13: "u8"}
_MI_MATRIX, _MI_COMPRESSED, _MX_CELL = 14, 15, 1
_MX_NUMERIC = range(6, 16)  # double, single, int8 ... uint64
_MAT_MAX_INFLATED = 1 << 26  # a camera file inflating beyond 64 MB is corrupt, not a camera file


class _MatError(ValueError):
    """A malformed MAT-file element (its message says which)."""


def _mat_elements(data: bytes, order: str):
    """Yield (type, payload) of the data elements in ``data``, every length checked against it."""
    position = 0
    while position + 8 <= len(data):
        kind, size = np.frombuffer(data, order + "u4", 2, position)
        if kind >> 16:  # small element: the size in the upper half, the payload in the 4 bytes after the tag
            kind, size, start, end = kind & 0xFFFF, kind >> 16, position + 4, position + 8
            if size > 4:
                raise _MatError(f"a small data element of {size} bytes (at most 4)")
        else:
            start = position + 8
            end = start + int(size) + (0 if kind == _MI_COMPRESSED else -int(size) % 8)
        if start + int(size) > len(data):
            raise _MatError(f"a data element of {int(size)} bytes runs past the end of the file (truncated)")
        yield int(kind), data[start : start + int(size)]
        position = end


def _inflate(payload: bytes) -> bytes:
    inflater = zlib.decompressobj()
    try:
        data = inflater.decompress(payload, _MAT_MAX_INFLATED)
    except zlib.error as error:
        raise _MatError(f"a compressed element is corrupt ({error})") from None
    if inflater.unconsumed_tail:
        raise _MatError(f"a compressed element inflates beyond {_MAT_MAX_INFLATED >> 20} MB")
    return data


def _mat_matrix(payload: bytes, order: str) -> tuple[str, int, object]:
    """(name, class, value) of a miMATRIX payload: a numeric array (real part), a list of cells, or None."""
    elements = _mat_elements(payload, order)
    try:
        (flags_type, flags), (dims_type, dims), (name_type, name) = next(elements), next(elements), next(elements)
    except StopIteration:
        raise _MatError("a matrix without its flags, dimensions and name") from None
    if flags_type != 6 or len(flags) != 8 or dims_type != 5 or len(dims) % 4 or name_type not in (1, 2):
        raise _MatError("a matrix whose flags, dimensions or name are malformed")
    array_class = int(np.frombuffer(flags, order + "u4", 1)[0] & 0xFF)
    shape = tuple(int(n) for n in np.frombuffer(dims, order + "i4"))
    if any(n < 0 for n in shape):
        raise _MatError(f"negative dimensions {shape}")
    count = int(np.prod(shape, dtype=np.int64))
    value = None
    if array_class == _MX_CELL:
        value = []
        for kind, cell in elements:
            if kind != _MI_MATRIX:
                raise _MatError("a cell that is not a matrix")
            value.append(_mat_matrix(cell, order)[2] if cell else np.zeros((0, 0)))
        if len(value) != count:
            raise _MatError(f"a cell array of shape {shape} holding {len(value)} cells")
    elif array_class in _MX_NUMERIC:
        kind, real = next(elements, (None, b""))
        if kind not in _MAT_NUMBERS or len(real) != count * int(_MAT_NUMBERS[kind][1]):
            raise _MatError(f"a numeric array of shape {shape} whose data does not match it")
        value = np.frombuffer(real, order + _MAT_NUMBERS[kind]).astype(np.float64).reshape(shape, order="F")
    return name.decode("latin-1"), array_class, value


def read_mat_variables(mat_file: Path) -> dict[str, tuple[int, object]]:
    """The variables of a MAT-file v5 (uncompressed or compressed, either byte order): name -> (class, value), a
    value being a float64 array (numeric), a list of values (cell) or None (other classes). Every length is
    checked, so a corrupt file raises SceneFormatError (scipy.io.loadmat can crash on one)."""
    try:
        data = mat_file.read_bytes()
    except FileNotFoundError:
        raise SceneFormatError("file not found", mat_file) from None
    except OSError as error:
        raise SceneFormatError(f"cannot read file ({error.strerror})", mat_file) from None
    order = {b"IM": "<", b"MI": ">"}.get(data[126:128])
    version = data[124:126] == (b"\x00\x01" if order == "<" else b"\x01\x00")
    if len(data) < 128 or order is None or not version:
        raise SceneFormatError(
            "not a MATLAB v5/v7 MAT-file (MATLAB 7.3 files are HDF5: save with -v7; v4 files cannot hold cells)",
            mat_file,
        )
    variables = {}
    try:
        for kind, payload in _mat_elements(data[128:], order):
            if kind == _MI_COMPRESSED:
                kind, payload = next(_mat_elements(_inflate(payload), order), (None, b""))
            if kind == _MI_MATRIX:
                name, array_class, value = _mat_matrix(payload, order)
                variables[name] = (array_class, value)
    except _MatError as error:
        raise SceneFormatError(f"not a readable MAT-file: {error}", mat_file) from None
    return variables


def read_projection_mat(mat_file: str | Path) -> SceneRecord:
    """Read a MATLAB ``.mat`` with a cell array ``P`` of 3x4 matrices, paired as the module docstring says
    (matrix i, MATLAB's ``P{i+1}`` in column-major order, with ``viff.i.*``)."""
    mat_file = Path(mat_file)
    variables = read_mat_variables(mat_file)
    if "P" not in variables:
        raise SceneFormatError(f"no variable 'P' (found: {sorted(variables)})", mat_file)
    array_class, cells = variables["P"]
    matrices = cells if array_class == _MX_CELL else []
    if not matrices or any(not isinstance(m, np.ndarray) or m.shape != (3, 4) for m in matrices):
        raise SceneFormatError("'P' must be a cell array of 3x4 matrices", mat_file)
    paths, notes = pair_images(list(range(len(matrices))), mat_file.parent, mat_file)
    record = _cameras_from_matrices(matrices, paths, mat_file, [f"P{{{i + 1}}}" for i in range(len(matrices))])
    record.notes.extend(notes)
    return record
