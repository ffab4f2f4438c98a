"""Scene readers and writers: round trips, hand-built convention checks, masks, bad input."""

import json

import cv2
import numpy as np
import pytest

import ibmgpu
from ibmgpu import SceneFormatError
from ibmgpu.io.colmap import quaternion_to_rotation, rotation_to_quaternion, write_colmap
from ibmgpu.io.middlebury import write_middlebury
from ibmgpu.io.nerf import write_nerf

from .scenes import small_cameras as make_cameras
from .scenes import write_blank_images
from .tolerances import tolerance

P_TOL = tolerance("projection_matrix", "float64")


def assert_same_cameras(loaded, cameras):
    assert len(loaded) == len(cameras)
    for a, b in zip(loaded, cameras, strict=True):
        np.testing.assert_allclose(a.P, b.P, **P_TOL)
        assert a.image_size == b.image_size


def written_scene(folder, writer, file_name: str, cameras, names):
    """Blank images for ``names`` in ``folder``, the cameras written by ``writer`` to ``file_name``, loaded back."""
    write_blank_images(folder, names, cameras)
    writer(folder / file_name, cameras, names)
    return ibmgpu.load_scene(folder)


def test_middlebury_round_trip_is_exact(tmp_path):
    cameras = make_cameras()
    names = [f"im{i}.png" for i in range(len(cameras))]
    scene = written_scene(tmp_path, write_middlebury, "x_par.txt", cameras, names)
    assert scene.format == "middlebury" and scene.names == names and scene.masks is None
    for a, b in zip(scene.cameras, cameras, strict=True):
        assert np.array_equal(a.P, b.P)
    assert scene.images[2].shape == (30, 40, 3) and scene.images[2].dtype == np.uint8


def test_colmap_round_trip(tmp_path):
    cameras = make_cameras()
    names = [f"frame_{i:02d}.png" for i in range(len(cameras))]
    write_blank_images(tmp_path / "images", names, cameras)
    write_colmap(tmp_path / "sparse" / "0", cameras, names)
    scene = ibmgpu.load_scene(tmp_path)
    assert scene.format == "colmap" and scene.names == names
    assert_same_cameras(scene.cameras, cameras)


def test_colmap_conventions_by_hand(tmp_path):
    # COLMAP: top-left pixel centre (0.5, 0.5); a camera at the world origin with R = I looks along +z
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.zeros((20, 30, 3), np.uint8))
    (tmp_path / "cameras.txt").write_text("# c\n1 SIMPLE_PINHOLE 30 20 100 15 10\n")
    # 90 degrees about z: QW = cos 45, QZ = sin 45; TZ = 2
    q = f"{float(np.cos(np.pi / 4))!r} 0 0 {float(np.sin(np.pi / 4))!r}"
    (tmp_path / "images.txt").write_text(f"# i\n7 {q} 0 0 2 1 a.png\n1 2 -1\n")
    camera = ibmgpu.load_scene(tmp_path).cameras[0]
    np.testing.assert_allclose(camera.K, [[100, 0, 14.5], [0, 100, 9.5], [0, 0, 1]])
    np.testing.assert_allclose(camera.R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    # the world origin is 2 in front of the camera, on its principal point: the centre of pixel (14.5, 9.5)
    pixels, depth = camera.project(np.zeros(3))
    np.testing.assert_allclose(pixels, [14.5, 9.5])
    assert depth == pytest.approx(2.0)


def test_quaternions_round_trip(rng):
    from scipy.spatial.transform import Rotation

    for R in Rotation.random(200, random_state=3).as_matrix():
        np.testing.assert_allclose(quaternion_to_rotation(rotation_to_quaternion(R)), R, atol=1e-14)


def test_colmap_distortion_is_undone_on_load(tmp_path):
    (tmp_path / "images").mkdir()
    image = np.zeros((60, 80, 3), np.uint8)
    image[::8] = 255
    cv2.imwrite(str(tmp_path / "images" / "a.png"), image)
    (tmp_path / "cameras.txt").write_text("1 OPENCV 80 60 50 50 40 30 0.2 0.05 0 0\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    scene = ibmgpu.load_scene(tmp_path)
    undistorted = scene.images[0]
    assert undistorted.shape == image.shape and not np.array_equal(undistorted, image)
    # the principal point does not move under radial distortion
    assert np.array_equal(undistorted[30, 40], image[30, 40])


def test_nerf_round_trip_and_conventions(tmp_path):
    cameras = make_cameras()
    names = [f"train/r_{i}.png" for i in range(len(cameras))]
    scene = written_scene(tmp_path, write_nerf, "transforms.json", cameras, names)
    assert scene.format == "nerf"
    assert_same_cameras(scene.cameras, cameras)
    # by hand: an OpenGL camera at (0, 0, 5) with identity rotation looks down -z, y up
    data = {
        "camera_angle_x": 2 * np.arctan(0.5),  # fx = w / 2 / tan(angle / 2) = w
        "frames": [
            {"file_path": "./train/r_0", "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 5], [0, 0, 0, 1]]}
        ],
    }
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    camera = ibmgpu.load_scene(tmp_path).cameras[0]
    assert camera.K[0, 0] == pytest.approx(40.0)
    np.testing.assert_allclose(camera.center, [0, 0, 5])
    np.testing.assert_allclose(camera.viewing_direction, [0, 0, -1])
    pixels, depth = camera.project(np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    np.testing.assert_allclose(pixels[0], [19.5, 14.5])  # image centre w/2 - 0.5
    assert depth[0] == pytest.approx(5.0)
    assert pixels[1, 1] < pixels[0, 1]  # world +y (OpenGL up) goes up in the image


def test_nerf_per_frame_intrinsics_override_shared(tmp_path):
    cameras = make_cameras(2)
    write_blank_images(tmp_path, ["a.png", "b.png"], cameras)
    eye = np.eye(4).tolist()
    data = {
        "fl_x": 30.0,
        "frames": [
            {"file_path": "a.png", "transform_matrix": eye},
            {"file_path": "b.png", "transform_matrix": eye, "fl_x": 60.0, "fl_y": 61.0},
        ],
    }
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    first, second = ibmgpu.load_scene(tmp_path).cameras
    assert (first.K[0, 0], first.K[1, 1]) == (30.0, 30.0)
    assert (second.K[0, 0], second.K[1, 1]) == (60.0, 61.0)


def test_masks_folder_is_loaded_and_checked(tmp_path):
    cameras = make_cameras(3)
    names = ["a.png", "b.png", "c.png"]
    write_blank_images(tmp_path, names, cameras)
    write_middlebury(tmp_path / "s_par.txt", cameras, names)
    (tmp_path / "masks").mkdir()
    for name in names:
        mask = np.zeros((30, 40), np.uint8)
        mask[5:9, 6:20] = 255
        cv2.imwrite(str(tmp_path / "masks" / name), mask)
    scene = ibmgpu.load_scene(tmp_path)
    assert scene.masks[1].dtype == bool and scene.masks[1].sum() == 4 * 14
    assert scene.subset([2, 0]).names == ["c.png", "a.png"]
    cv2.imwrite(str(tmp_path / "masks" / "b.png"), np.zeros((31, 40), np.uint8))
    with pytest.raises(SceneFormatError, match=r"b\.png.*40x31"):
        ibmgpu.load_scene(tmp_path)
    (tmp_path / "masks" / "b.png").unlink()
    with pytest.raises(SceneFormatError, match="no mask for image"):
        ibmgpu.load_scene(tmp_path)


@pytest.fixture
def par_folder(tmp_path):
    cameras = make_cameras(3)
    names = ["a.png", "b.png", "c.png"]
    write_blank_images(tmp_path, names, cameras)
    write_middlebury(tmp_path / "s_par.txt", cameras, names)
    return tmp_path


def _edit_par(folder, edit):
    path = folder / "s_par.txt"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")
    return path


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda lines: lines[:-1], r"s_par\.txt:3: .*announces 3 cameras but holds 2.*truncated"),
        (lambda lines: ["5", *lines[1:]], r"s_par\.txt:4: .*announces 5.*truncated"),
        (lambda lines: ["2", *lines[1:]], r"s_par\.txt:4: .*announces 2.*miscounted"),
        (lambda lines: [*lines[:2], lines[2].rsplit(" ", 1)[0], *lines[3:]], r"s_par\.txt:3: expected 22 fields"),
        (lambda lines: [*lines[:2], lines[2].replace(lines[2].split()[5], "nan", 1), *lines[3:]], r":3: .*NaN"),
        (lambda lines: [*lines[:2], lines[2].replace(lines[2].split()[5], "x1", 1), *lines[3:]], r":3: .*not a number"),
        (
            lambda lines: [*lines[:2], " ".join(lines[2].split()[:10] + ["2"] + lines[2].split()[11:]), *lines[3:]],
            r"s_par\.txt:3: R is not a rotation",
        ),
        (lambda lines: [*lines[:3], lines[3].replace("c.png", "missing.png")], r"missing\.png: image file not found"),
        (lambda lines: ["three", *lines[1:]], r"s_par\.txt:1: line 1 must hold the number"),
        (lambda lines: [], r"s_par\.txt:1: empty camera file"),
    ],
    ids=[
        "truncated",
        "count-too-high",
        "count-too-low",
        "short-line",
        "nan",
        "not-a-number",
        "non-rotation",
        "missing-image",
        "bad-count",
        "empty",
    ],
)
def test_bad_par_files_name_file_and_line(par_folder, edit, match):
    _edit_par(par_folder, edit)
    with pytest.raises(SceneFormatError, match=match):
        ibmgpu.load_scene(par_folder)


def test_missing_image_error_names_the_par_line(par_folder):
    (par_folder / "b.png").unlink()
    with pytest.raises(SceneFormatError, match=r"s_par\.txt:3: .*b\.png: image file not found"):
        ibmgpu.load_scene(par_folder)


def test_unknown_layout_and_missing_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(SceneFormatError, match="unknown scene layout"):
        ibmgpu.load_scene(tmp_path)
    with pytest.raises(SceneFormatError, match="scene folder not found"):
        ibmgpu.load_scene(tmp_path / "nope")


def test_bad_colmap_and_nerf_files(tmp_path):
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.zeros((20, 30, 3), np.uint8))
    (tmp_path / "cameras.txt").write_text("1 FISHEYE 30 20 100 15 10\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    with pytest.raises(SceneFormatError, match=r"cameras\.txt:1: camera model 'FISHEYE' is not supported"):
        ibmgpu.load_scene(tmp_path)
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 30 20 100 100 15 10\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 2 a.png\n\n")
    with pytest.raises(SceneFormatError, match=r"images\.txt:1: camera id 2 is not in cameras\.txt"):
        ibmgpu.load_scene(tmp_path)
    (tmp_path / "images.txt").write_text("1 0 0 0 0 0 0 0 1 a.png\n\n")
    with pytest.raises(SceneFormatError, match=r"images\.txt:1: .*quaternion"):
        ibmgpu.load_scene(tmp_path)
    nerf = tmp_path / "n"
    nerf.mkdir()
    (nerf / "transforms.json").write_text("{not json")
    with pytest.raises(SceneFormatError, match=r"transforms\.json:1: not valid JSON"):
        ibmgpu.load_scene(nerf)
    (nerf / "transforms.json").write_text(json.dumps({"frames": [{"file_path": "x.png", "transform_matrix": 1}]}))
    with pytest.raises(SceneFormatError, match=r"frame 0: .*x\.png: image file not found"):
        ibmgpu.load_scene(nerf)


def test_writers_refuse_what_the_formats_cannot_hold(tmp_path):
    camera = make_cameras(1)[0]
    mirrored = ibmgpu.Camera(camera.K, camera.R, camera.t, width=40, height=30, cheirality=-1)
    skewed = ibmgpu.Camera(
        camera.K + np.array([[0, 2.0, 0], [0, 0, 0], [0, 0, 0]]), camera.R, camera.t, width=40, height=30
    )
    for writer, path in (
        (write_middlebury, tmp_path / "a_par.txt"),
        (write_colmap, tmp_path / "c"),
        (write_nerf, tmp_path / "t.json"),
    ):
        with pytest.raises(ValueError, match="mirror-image calibration"):
            writer(path, [mirrored], ["a.png"])
        with pytest.raises(ValueError, match="1 cameras but 2 names"):
            writer(path, [camera], ["a.png", "b.png"])
    for writer, path in ((write_colmap, tmp_path / "c"), (write_nerf, tmp_path / "t.json")):
        with pytest.raises(ValueError, match="has skew"):
            writer(path, [skewed], ["a.png"])
    assert list(tmp_path.iterdir()) == []


# Hostile input: each of these loaded silently wrong or raised something other than SceneFormatError.


@pytest.fixture
def colmap_folder(tmp_path):
    cameras = make_cameras(3)
    names = ["a.png", "b.png", "c.png"]
    write_blank_images(tmp_path / "images", names, cameras)
    write_colmap(tmp_path, cameras, names)
    return tmp_path


def _set_quaternion(folder, quaternion):
    path = folder / "images.txt"
    lines = path.read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    tokens = lines[first].split()
    tokens[1:5] = quaternion
    lines[first] = " ".join(tokens)
    path.write_text("\n".join(lines) + "\n")
    return first + 1


@pytest.mark.parametrize("scale", ["1e200", "1e-200", "1e300"])
def test_colmap_quaternions_of_any_scale_are_normalised(colmap_folder, scale):
    # the norm of (1e200, ...) overflows to inf: the rotation became the identity, silently
    _set_quaternion(colmap_folder, [f"{sign}{scale}" for sign in ("", "", "", "-")])
    expected = quaternion_to_rotation(np.array([1.0, 1.0, 1.0, -1.0]))
    np.testing.assert_allclose(ibmgpu.load_scene(colmap_folder).cameras[0].R, expected, atol=1e-15)
    assert not np.allclose(expected, np.eye(3))


@pytest.mark.parametrize("quaternion", [["0", "0", "0", "0"], ["0", "1e-320", "0", "0"]])
def test_colmap_zero_or_subnormal_quaternion_is_refused(colmap_folder, quaternion):
    line = _set_quaternion(colmap_folder, quaternion)
    with pytest.raises(SceneFormatError, match=rf"images\.txt:{line}: the quaternion .* is zero"):
        ibmgpu.load_scene(colmap_folder)


def test_quaternion_to_rotation_refuses_non_finite():
    with pytest.raises(ibmgpu.InputError, match="4 finite numbers"):
        quaternion_to_rotation(np.array([np.inf, 0.0, 0.0, 0.0]))


NUMBER_SYNTAX = {  # id: (file, edit of its text, the error expected)
    "par-underscore": ("s_par.txt", lambda t: t[: t.rstrip().rindex(" ")] + " 1_000\n", r"s_par\.txt:4: .*'1_000'"),
    "par-fullwidth": ("s_par.txt", lambda t: t.replace(t.split()[2], "５７.３", 1), r"s_par\.txt:2: .*'５７\.３'"),
    "par-count-fullwidth": ("s_par.txt", lambda t: "３" + t[1:], r"s_par\.txt:1: line 1 must hold the number"),
    "cameras-underscore": ("cameras.txt", lambda t: t.replace(" 40 30", " 4_0 30"), r"cameras\.txt:4: .*4_0 30'"),
    "cameras-fullwidth": ("cameras.txt", lambda t: t.replace(" 40 30", " ４0 30"), r"cameras\.txt:4: .*integers"),
    "images-fullwidth": ("images.txt", lambda t: t.replace("\n1 ", "\n１ ", 1), r"images\.txt:5: IMAGE_ID and"),
    "images-underscore": ("images.txt", lambda t: t.replace(" 1 a.png", " 1_0 a.png"), r"images\.txt:5: IMAGE_ID"),
}


def scene_with_camera_file(folder, file_name: str):
    """A 3-view scene in ``folder`` whose cameras are in ``file_name`` (a Middlebury ``*_par.txt``, NeRF
    ``transforms.json`` or a COLMAP model file): (that file's path, the cameras)."""
    cameras, names = make_cameras(3), ["a.png", "b.png", "c.png"]
    if file_name.endswith("_par.txt"):
        write_blank_images(folder, names, cameras)
        write_middlebury(folder / file_name, cameras, names)
    elif file_name == "transforms.json":
        write_blank_images(folder, names, cameras)
        write_nerf(folder / file_name, cameras, names)
    else:
        write_blank_images(folder / "images", names, cameras)
        write_colmap(folder, cameras, names)
    return folder / file_name, cameras


@pytest.mark.parametrize("case", sorted(NUMBER_SYNTAX))
def test_python_only_number_syntax_is_refused(tmp_path, case):
    # float() and int() read "1_000" as 1000 and full-width digits as digits: no camera file means either
    file_name, edit, match = NUMBER_SYNTAX[case]
    path = scene_with_camera_file(tmp_path, file_name)[0]
    text = path.read_text()
    path.write_text(edit(text))
    assert path.read_text() != text
    with pytest.raises(SceneFormatError, match=match):
        ibmgpu.load_scene(tmp_path)


@pytest.mark.parametrize("file_name", ["s_par.txt", "cameras.txt", "images.txt", "transforms.json"])
def test_a_leading_byte_order_mark_is_ignored(tmp_path, file_name):
    path, cameras = scene_with_camera_file(tmp_path, file_name)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())  # what Windows editors write as "UTF-8"
    assert_same_cameras(ibmgpu.load_scene(tmp_path).cameras, cameras)


@pytest.fixture
def nerf_folder(tmp_path):
    cameras = make_cameras(3)
    write_blank_images(tmp_path, ["a.png", "b.png", "c.png"], cameras)
    write_nerf(tmp_path / "transforms.json", cameras, ["a.png", "b.png", "c.png"])
    return tmp_path


def _edit_nerf(folder, edit) -> None:
    content = json.loads((folder / "transforms.json").read_text())
    edit(content)
    (folder / "transforms.json").write_text(json.dumps(content, indent=1))


def _angles_only(content, angle_x, angle_y=None):
    for frame in content["frames"]:
        frame.pop("fl_x", None), frame.pop("fl_y", None)
        frame["camera_angle_x"] = angle_x
        if angle_y is not None:
            frame["camera_angle_y"] = angle_y


@pytest.mark.parametrize(
    ("angle", "match"),
    [
        (0, r"0 < camera_angle_x <= 3\.1241 \(179 degrees.*got 0\.0$"),  # raised ZeroDivisionError
        (-0.5, r"0 < camera_angle_x <= 3\.1241 .*got -0\.5$"),
        (3.14159265, r"0 < camera_angle_x <= 3\.1241 .*got 3\.14159265$"),  # fx ~ 1e-7 pixels was accepted
        (np.pi, r"0 < camera_angle_x <= 3\.1241 .*got 3\.14159"),
        (60, r"got 60\.0 \(it is in radians, not degrees\)$"),
        # subnormal: "too small" here; 0 once a JIT backend has set flush-to-zero in this process (then 0 < angle fails)
        (1e-320, r"(camera_angle_x = 1e-320 is too small to give a focal length: write fl_x|got 0\.0$)"),
    ],
)
def test_nerf_camera_angle_must_be_a_pinhole_field_of_view(nerf_folder, angle, match):
    _edit_nerf(nerf_folder, lambda content: _angles_only(content, angle))
    with pytest.raises(SceneFormatError, match=r"transforms\.json:\d+: frame 0: camera_angle_x") as error:
        ibmgpu.load_scene(nerf_folder)
    assert error.match(match)
    _edit_nerf(nerf_folder, lambda content: _angles_only(content, 1.0, 0))
    with pytest.raises(SceneFormatError, match=r"frame 0: camera_angle_y must be the field of view in radians"):
        ibmgpu.load_scene(nerf_folder)


def test_nerf_camera_angle_gives_the_focal_length(nerf_folder):
    _edit_nerf(nerf_folder, lambda content: _angles_only(content, 2 * np.arctan(20 / 50), 2 * np.arctan(15 / 60)))
    K = ibmgpu.load_scene(nerf_folder).cameras[0].K
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [50.0, 60.0])  # 0.5 w / tan(angle / 2), w = 40, h = 30


@pytest.mark.parametrize("key", ["fl_x", "w", "cx", "k1", "transform_matrix"])
def test_nerf_huge_json_integers_are_format_errors(nerf_folder, key):
    def edit(content):
        frame = content["frames"][1]
        if key == "transform_matrix":
            frame[key][0][3] = 10**400
        else:
            frame[key] = 10**400

    _edit_nerf(nerf_folder, edit)  # json reads it as a Python int; float() of it raised OverflowError
    with pytest.raises(SceneFormatError, match=rf"frame 1: {key} must be a finite number, got 1000+\.\.\.$"):
        ibmgpu.load_scene(nerf_folder)


def test_json_integers_beyond_pythons_digit_limit_are_format_errors(nerf_folder):
    text = (nerf_folder / "transforms.json").read_text()
    (nerf_folder / "transforms.json").write_text(text.replace('"fl_x": ', '"fl_x": ' + "9" * 5000 + ', "x": ', 1))
    with pytest.raises(SceneFormatError, match=r"transforms\.json: not usable JSON \(Exceeds the limit"):
        ibmgpu.load_scene(nerf_folder)


@pytest.mark.parametrize("text", ["[" * 100_000, '{"frames": ' + "[" * 100_000, "{" + '"a": {' * 50_000])
def test_deeply_nested_transforms_json_is_a_format_error(nerf_folder, text):
    (nerf_folder / "transforms.json").write_text(text)
    with pytest.raises(SceneFormatError, match=r"transforms\.json: JSON nested too deeply"):
        ibmgpu.load_scene(nerf_folder)


def test_scene_subset_refuses_repeated_views(par_folder):
    scene = ibmgpu.load_scene(par_folder)
    with pytest.raises(ibmgpu.InputError, match=r"views 0 and 0 are the same view \(a\.png\): list each view once"):
        scene.subset([0, 0])
    with pytest.raises(ibmgpu.InputError, match=r"views 1 and -2 are the same view \(b\.png\)"):
        scene.subset([1, 2, -2])  # -2 is view 1 of 3
    with pytest.raises(ibmgpu.InputError, match="views must be integer view indices"):
        scene.subset([0.5])
    assert scene.subset(np.array([2, 0])).names == ["c.png", "a.png"]
