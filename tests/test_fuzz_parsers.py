"""Hypothesis drives the readers with random and mutated files: each either loads or raises SceneFormatError.

Every camera file format and the image files themselves are truncated, byte-flipped and reordered (lines, and
entries: camera lines, image pairs, frames, matrices, views). Whatever loads must have a view for every image the
mutated file still names, valid cameras, and images that decode or raise SceneFormatError; a reordering of entries
must load the same cameras under the same names.
"""

import json
import re
import shutil
import warnings

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ibmgpu
from ibmgpu import SceneFormatError
from ibmgpu.io.colmap import write_colmap
from ibmgpu.io.middlebury import write_middlebury
from ibmgpu.io.nerf import write_nerf

from .scenes import small_cameras as make_cameras
from .scenes import write_blank_images, write_cameras_json, write_oxford

FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
NAMES = ["a.png", "b.png", "c.png"]
CAMERAS = make_cameras(3)


def write_textured_images(folder, names, suffix=None) -> list[str]:
    """Noise images (so JPEG scans hold real entropy-coded data) of the cameras' size; returns the names."""
    rng = np.random.default_rng(5)
    names = [name if suffix is None else name.rsplit(".", 1)[0] + suffix for name in names]
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        cv2.imwrite(str(folder / name), rng.integers(0, 256, (30, 40, 3), dtype=np.uint8))
    return names


@pytest.fixture(scope="module")
def valid_folders(tmp_path_factory):
    import scipy.io

    cameras, names = CAMERAS, NAMES
    root = tmp_path_factory.mktemp("valid")
    middlebury, colmap, nerf = root / "middlebury", root / "colmap", root / "nerf"
    write_blank_images(middlebury, names, cameras)
    write_middlebury(middlebury / "s_par.txt", cameras, names)
    (middlebury / "s_good_silhouette_images.txt").write_text("a.png\nc.png\n")
    write_blank_images(colmap / "images", names, cameras)
    write_colmap(colmap, cameras, names)
    write_blank_images(nerf, names, cameras)
    write_nerf(nerf / "transforms.json", cameras, names)
    write_oxford(root / "oxford-xml", cameras, mat=False)
    write_oxford(root / "oxford-mat", cameras, xml=False)
    write_oxford(root / "oxford-mat-compressed", cameras, xml=False)
    cells = scipy.io.loadmat(str(root / "oxford-mat" / "cams_Ps.mat"))["P"]
    scipy.io.savemat(str(root / "oxford-mat-compressed" / "cams_Ps.mat"), {"P": cells}, do_compression=True)
    write_cameras_json(root / "calibration", cameras, names)
    jpeg = root / "jpeg"
    write_middlebury(jpeg / "s_par.txt", cameras, write_textured_images(jpeg, names, ".jpg"))
    png = root / "png"
    write_textured_images(png / "images", names)
    write_colmap(png, cameras, names)
    return {
        "middlebury": (middlebury, "s_par.txt"),
        "silhouettes": (middlebury, "s_good_silhouette_images.txt"),
        "colmap": (colmap, "images.txt"),
        "colmap-cameras": (colmap, "cameras.txt"),
        "nerf": (nerf, "transforms.json"),
        "oxford-xml": (root / "oxford-xml", "viff.xml"),
        "oxford-mat": (root / "oxford-mat", "cams_Ps.mat"),
        "oxford-mat-compressed": (root / "oxford-mat-compressed", "cams_Ps.mat"),
        "calibration": (root / "calibration", "cameras.json"),
        "jpeg": (jpeg, "b.jpg"),
        "png": (png, "images/b.png"),
    }


def mutate(text: str, data) -> str:
    """Delete, duplicate, replace or insert a random span of tokens or characters."""
    tokens = text.split(" ")
    kind = data.draw(st.sampled_from(["delete", "duplicate", "replace", "insert", "truncate", "swap-lines"]))
    i = data.draw(st.integers(0, max(len(tokens) - 1, 0)))
    if kind == "delete":
        del tokens[i]
    elif kind == "duplicate":
        tokens.insert(i, tokens[i])
    elif kind == "replace":
        tokens[i] = data.draw(st.sampled_from(["nan", "inf", "-0", "1e308", "x", "", "\n", "1.5", "{", "]", "null"]))
    elif kind == "insert":
        tokens.insert(i, data.draw(st.text(max_size=12)))
    elif kind == "truncate":
        return text[: data.draw(st.integers(0, len(text)))]
    else:
        lines = text.splitlines()
        if not lines:
            return text
        j, k = data.draw(st.integers(0, len(lines) - 1)), data.draw(st.integers(0, len(lines) - 1))
        lines[j], lines[k] = lines[k], lines[j]
        return "\n".join(lines)
    return " ".join(tokens)


def named_views(which: str, content: bytes) -> int:
    """How many of the scene's images a (mutated) camera file still names: a loose count, independent of the
    readers, that a loaded scene must reach. Names in COLMAP comment lines do not count; viff.xml names its images
    by matrix number; a .mat's count is unknown after a byte-level mutation (0)."""
    text = content.decode("utf-8", errors="replace")
    if which in ("jpeg", "png", "colmap-cameras", "silhouettes"):
        return len(NAMES)  # the file naming the views is intact
    if which.startswith("oxford-mat"):
        return 0
    if which == "oxford-xml":
        numbers = {int(n) for n in re.findall(r"<viff(\d+)_matrix\b", text)}
        return len(numbers & set(range(len(NAMES))))
    if which == "colmap":
        text = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    return sum(1 for name in NAMES if re.search(rf"(?<![\w.]){re.escape(name)}(?![\w.])", text))


def load_or_format_error(folder, named: int = 0, *, allow_truncated: bool = False):
    """The scene, or None after a SceneFormatError; a loaded scene has at least ``named`` views, valid cameras,
    and images and masks that decode or raise SceneFormatError."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # allow_truncated warns
            scene = ibmgpu.load_scene(folder, allow_truncated=allow_truncated)
    except SceneFormatError as error:
        assert str(error)
        return None
    assert len(scene) >= named, f"{len(scene)} views loaded but the file names {named}"
    for camera in scene.cameras:  # whatever loads is a valid camera
        assert np.all(np.isfinite(camera.P)) and camera.width > 0
    for view in range(len(scene)):
        for images in (scene.images, scene.masks):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    image = None if images is None else images[view]
            except SceneFormatError:
                continue
            assert image is None or image.shape[:2] == (scene.cameras[view].height, scene.cameras[view].width)
    if scene.silhouette_views is not None:
        assert all(0 <= view < len(scene) for view in scene.silhouette_views)
    return scene


def copy_folder(valid_folders, tmp_path_factory, which):
    source, file_name = valid_folders[which]
    folder = tmp_path_factory.mktemp("mutated")
    shutil.copytree(source, folder, dirs_exist_ok=True)
    return source, folder, file_name


def mutate_bytes(content: bytes, data) -> bytes:
    """Truncate, flip bits of a few bytes, overwrite a few bytes, or shuffle the lines."""
    kind = data.draw(st.sampled_from(["truncate", "flip", "overwrite", "shuffle-lines"]), label="mutation")
    if kind == "truncate":
        return content[: data.draw(st.integers(0, max(len(content) - 1, 0)), label="keep")]
    if kind == "shuffle-lines":
        lines = content.split(b"\n")
        return b"\n".join(data.draw(st.permutations(lines), label="lines"))
    mutated = bytearray(content)
    for _ in range(data.draw(st.integers(1, 3), label="bytes")):
        if not mutated:
            break
        i = data.draw(st.integers(0, len(mutated) - 1), label="offset")
        if kind == "flip":
            mutated[i] ^= 1 << data.draw(st.integers(0, 7), label="bit")
        else:
            mutated[i] = data.draw(st.integers(0, 255), label="value")
    return bytes(mutated)


BYTE_LEVEL = [
    "middlebury",
    "silhouettes",
    "colmap",
    "colmap-cameras",
    "nerf",
    "oxford-xml",
    "oxford-mat",
    "oxford-mat-compressed",
    "calibration",
    "jpeg",
    "png",
]


@pytest.mark.parametrize("which", BYTE_LEVEL)
@settings(FUZZ, max_examples=150)
@given(data=st.data())
def test_truncated_flipped_and_shuffled_files(valid_folders, tmp_path_factory, which, data):
    source, folder, file_name = copy_folder(valid_folders, tmp_path_factory, which)
    content = (source / file_name).read_bytes()
    mutated = mutate_bytes(content, data)
    (folder / file_name).write_bytes(mutated)
    named = named_views(which, mutated)
    allow_truncated = data.draw(st.booleans(), label="allow_truncated")
    scene = load_or_format_error(folder, named, allow_truncated=allow_truncated)
    if which in ("jpeg", "png") and len(mutated) < len(content) and content.startswith(mutated) and not allow_truncated:
        assert scene is None, "a truncated image was accepted"  # found at load (and again at decode)


def reorder_entries(which: str, text: str, order: list[int]) -> str:
    """The camera file with its per-view entries in ``order`` (a permutation of the views)."""
    if which == "middlebury":
        lines = text.splitlines()
        return "\n".join([lines[0], *(lines[1 + i] for i in order)]) + "\n"
    if which in ("colmap", "colmap-cameras"):
        lines = text.splitlines()
        comments = [line for line in lines if line.startswith("#")]
        body = [line for line in lines if not line.startswith("#")]
        step = 2 if which == "colmap" else 1  # images.txt: the pose line and its POINTS2D line move together
        entries = [body[i : i + step] for i in range(0, len(body), step)]
        return "\n".join(comments + sum((entries[i] for i in order), [])) + "\n"
    if which in ("nerf", "calibration"):
        content = json.loads(text)
        key = "frames" if which == "nerf" else "views"
        content[key] = [content[key][i] for i in order]
        return json.dumps(content, indent=1)
    if which == "oxford-xml":
        entries = re.findall(r"<viff\d+_matrix.*?</viff\d+_matrix>", text, flags=re.S)
        head, tail = text.split(entries[0])[0], text.split(entries[-1])[1]
        return head + "\n".join(entries[i] for i in order) + tail
    raise AssertionError(which)


@pytest.mark.parametrize("which", ["middlebury", "colmap", "colmap-cameras", "nerf", "oxford-xml", "calibration"])
@settings(FUZZ, max_examples=12)
@given(order=st.permutations(range(3)))
def test_reordered_entries_load_the_same_cameras(valid_folders, tmp_path_factory, which, order):
    source, folder, file_name = copy_folder(valid_folders, tmp_path_factory, which)
    (folder / file_name).write_text(reorder_entries(which, (source / file_name).read_text(), order))
    scene = load_or_format_error(folder, len(NAMES))
    assert scene is not None and len(scene) == len(NAMES)
    for name, camera in zip(scene.names, scene.cameras, strict=True):
        expected = CAMERAS[
            int(re.search(r"(\d+)\.png$", name).group(1)) if name.startswith("viff") else NAMES.index(name)
        ]
        P, Q = camera.P / np.linalg.norm(camera.P), expected.P / np.linalg.norm(expected.P)
        np.testing.assert_allclose(P * np.sign(np.vdot(P, Q)), Q, atol=1e-9)


@settings(FUZZ, max_examples=6)
@given(order=st.permutations(range(3)))
def test_reordered_mat_cells_move_the_cameras(valid_folders, tmp_path_factory, order):
    import scipy.io

    source, folder, file_name = copy_folder(valid_folders, tmp_path_factory, "oxford-mat")
    cells = scipy.io.loadmat(str(source / file_name))["P"]
    scipy.io.savemat(str(folder / file_name), {"P": cells[:, list(order)]})
    scene = load_or_format_error(folder, len(NAMES))
    assert scene is not None and len(scene) == len(NAMES)
    for camera, i in zip(scene.cameras, order, strict=True):  # matrix i pairs with viff.i whatever it holds
        P, Q = camera.P / np.linalg.norm(camera.P), CAMERAS[i].P / np.linalg.norm(CAMERAS[i].P)
        np.testing.assert_allclose(P * np.sign(np.vdot(P, Q)), Q, atol=1e-9)


@pytest.mark.parametrize("which", ["middlebury", "colmap", "colmap-cameras", "nerf"])
@FUZZ
@given(data=st.data())
def test_mutated_files(valid_folders, tmp_path_factory, which, data):
    source, file_name = valid_folders[which]
    folder = tmp_path_factory.mktemp("mutated")
    shutil.copytree(source, folder, dirs_exist_ok=True)
    text = (source / file_name).read_text()
    for _ in range(data.draw(st.integers(1, 3))):
        text = mutate(text, data)
    (folder / file_name).write_text(text)
    load_or_format_error(folder, named_views(which, text.encode()))


@pytest.mark.parametrize("file_name", ["x_par.txt", "cameras.txt", "transforms.json", "viff.xml"])
@FUZZ
@given(content=st.one_of(st.text(max_size=300), st.binary(max_size=300)))
def test_random_files(tmp_path_factory, file_name, content):
    folder = tmp_path_factory.mktemp("random")
    if isinstance(content, bytes):
        (folder / file_name).write_bytes(content)
    else:
        (folder / file_name).write_text(content)
    if file_name == "cameras.txt":
        (folder / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    load_or_format_error(folder)


JSON_FIELDS = {  # (which folder, where in the file: a top-level key, or the second entry of a list, key)
    "nerf": [("frames", "fl_x"), ("frames", "w"), ("frames", "transform_matrix"), ("frames", "file_path")],
    "calibration": [(None, "K"), (None, "image_size"), (None, "dist"), ("views", "image"), ("views", "R")],
}


@pytest.mark.parametrize("which", sorted(JSON_FIELDS))
@FUZZ
@given(
    value=st.one_of(
        st.none(),
        st.booleans(),
        st.text(max_size=5),
        st.floats(),
        st.lists(st.floats(), max_size=5),
        st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
    )
)
def test_json_fields_of_any_type(valid_folders, tmp_path_factory, which, value):
    source, folder, file_name = copy_folder(valid_folders, tmp_path_factory, which)
    data = json.loads((source / file_name).read_text())
    for entries, key in JSON_FIELDS[which]:
        mutated = json.loads(json.dumps(data))
        (mutated if entries is None else mutated[entries][1])[key] = value
        (folder / file_name).write_text(json.dumps(mutated))
        load_or_format_error(folder)


VIFF_ENTRY = (
    '<viff000_matrix type_id="opencv-matrix"><rows>3</rows><cols>4</cols><dt>d</dt><data>{}</data></viff000_matrix>'
)


@FUZZ
@given(
    numbers=st.lists(st.sampled_from(["1", "0", "-2.5", "nan", "x", "1e400", "<", ""]), max_size=14),
    closed=st.booleans(),
)
def test_mutated_viff_xml(tmp_path_factory, numbers, closed):
    folder = tmp_path_factory.mktemp("viff")
    write_blank_images(folder, ["viff.000.png"], make_cameras(1))
    text = '<?xml version="1.0"?>\n<opencv_storage>\n' + VIFF_ENTRY.format(" ".join(numbers)) + "\n"
    (folder / "viff.xml").write_text(text + ("</opencv_storage>\n" if closed else ""))
    load_or_format_error(folder)


HOSTILE_JSON = st.one_of(  # raw JSON text for one value: Python's parser takes each, the readers must refuse it
    st.integers(300, 6000).map(lambda digits: "9" * digits),  # beyond float64 (OverflowError); > 4300: ValueError
    st.integers(300, 6000).map(lambda digits: "-" + "9" * digits),
    st.integers(1, 30_000).map(lambda depth: "[" * depth + "]" * depth),  # deep: RecursionError
    st.integers(1, 30_000).map(lambda depth: "[" * depth),
    st.integers(1, 30_000).map(lambda depth: '{"a": ' * depth + "0" + "}" * depth),
    st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "[1e999, 0, 0]", "[[1e400]]", '"\ufeff1"']),
)


@pytest.mark.parametrize("which", sorted(JSON_FIELDS))
@settings(FUZZ, max_examples=40)
@given(raw=HOSTILE_JSON, field=st.integers(0, 4), bom=st.booleans())
def test_hostile_json_values(valid_folders, tmp_path_factory, which, raw, field, bom):
    source, folder, file_name = copy_folder(valid_folders, tmp_path_factory, which)
    data = json.loads((source / file_name).read_text())
    entries, key = JSON_FIELDS[which][field % len(JSON_FIELDS[which])]
    (data if entries is None else data[entries][1])[key] = "@HOSTILE@"
    text = json.dumps(data, indent=1).replace('"@HOSTILE@"', raw)
    (folder / file_name).write_text(("\ufeff" if bom else "") + text)
    assert load_or_format_error(folder) is None  # no field takes any of these values


def fullwidth(token: str) -> str:
    """The token in full-width digits (U+FF10..), which Python's float() and int() read as ASCII digits."""
    return token.translate({ord(c): 0xFF10 + int(c) for c in "0123456789"})


NUMBER_FORMS = st.sampled_from(
    [
        lambda t: t[:1] + "_" + t[1:] if t[1:2].isdigit() else "1_" + t,  # 1_000: Python's digit grouping
        fullwidth,
        lambda t: t.translate({ord(c): 0x0660 + int(c) for c in "0123456789"}),  # Arabic-Indic digits
        lambda t: "0x1F",
        lambda t: t + "e",
        lambda t: "+-" + t,
        lambda t: t.replace(".", ",") if "." in t else t + ",5",
    ]
)


@pytest.mark.parametrize("which", ["middlebury", "colmap", "colmap-cameras"])
@settings(FUZZ, max_examples=40)
@given(data=st.data(), form=NUMBER_FORMS, bom=st.booleans())
def test_python_only_number_syntax_and_bom(valid_folders, tmp_path_factory, which, data, form, bom):
    source, folder, file_name = copy_folder(valid_folders, tmp_path_factory, which)
    lines = (source / file_name).read_text().splitlines()
    numbers = [
        (row, column)
        for row, line in enumerate(lines)
        if not line.lstrip().startswith("#")
        for column, token in enumerate(line.split())
        if re.fullmatch(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?", token)
    ]
    row, column = data.draw(st.sampled_from(numbers), label="token")
    tokens = lines[row].split()
    mutated = form(tokens[column])
    assert mutated != tokens[column]
    tokens[column] = mutated
    lines[row] = " ".join(tokens)
    (folder / file_name).write_text(("\ufeff" if bom else "") + "\n".join(lines) + "\n")
    with pytest.raises(SceneFormatError) as error:
        ibmgpu.load_scene(folder)
    assert error.value.path.name == file_name and error.value.line == row + 1, str(error.value)
    (folder / file_name).write_text("\ufeff" + (source / file_name).read_text())  # a BOM alone changes nothing
    assert len(load_or_format_error(folder, len(NAMES))) == len(NAMES)
