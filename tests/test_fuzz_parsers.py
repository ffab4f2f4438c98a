"""Hypothesis drives the readers with random and mutated files: each either loads or raises SceneFormatError."""

import json
import shutil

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
from .scenes import write_blank_images

FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def valid_folders(tmp_path_factory):
    cameras = make_cameras(3)
    names = ["a.png", "b.png", "c.png"]
    root = tmp_path_factory.mktemp("valid")
    middlebury, colmap, nerf = root / "middlebury", root / "colmap", root / "nerf"
    write_blank_images(middlebury, names, cameras)
    write_middlebury(middlebury / "s_par.txt", cameras, names)
    write_blank_images(colmap / "images", names, cameras)
    write_colmap(colmap, cameras, names)
    write_blank_images(nerf, names, cameras)
    write_nerf(nerf / "transforms.json", cameras, names)
    return {
        "middlebury": (middlebury, "s_par.txt"),
        "colmap": (colmap, "images.txt"),
        "colmap-cameras": (colmap, "cameras.txt"),
        "nerf": (nerf, "transforms.json"),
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


def load_or_format_error(folder):
    try:
        scene = ibmgpu.load_scene(folder)
    except SceneFormatError as error:
        assert str(error)
        return
    for camera in scene.cameras:  # whatever loads is a valid camera
        assert np.all(np.isfinite(camera.P)) and camera.width > 0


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
    load_or_format_error(folder)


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
def test_nerf_fields_of_any_type(valid_folders, tmp_path_factory, value):
    source, _ = valid_folders["nerf"]
    folder = tmp_path_factory.mktemp("nerf")
    shutil.copytree(source, folder, dirs_exist_ok=True)
    data = json.loads((source / "transforms.json").read_text())
    for key in ("fl_x", "w", "transform_matrix", "file_path"):
        mutated = json.loads(json.dumps(data))
        mutated["frames"][1][key] = value
        (folder / "transforms.json").write_text(json.dumps(mutated))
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
