"""Camera files read strictly: COLMAP's two lines per image, duplicates, sizes, Oxford pairing, silhouette lists."""

import json

import cv2
import numpy as np
import pytest

import ibmgpu
from ibmgpu import SceneFormatError
from ibmgpu.io.colmap import write_colmap
from ibmgpu.io.middlebury import write_middlebury
from ibmgpu.io.nerf import write_nerf
from ibmgpu.io.oxford import natural_key

from .scenes import small_cameras, write_blank_images, write_cameras_json, write_oxford

NAMES = [f"im{i}.png" for i in range(6)]


@pytest.fixture
def colmap_folder(tmp_path):
    cameras = small_cameras(6)
    write_blank_images(tmp_path / "images", NAMES, cameras)
    write_colmap(tmp_path, cameras, NAMES)
    return tmp_path


def pose_lines(folder) -> list[str]:
    return [line for line in (folder / "images.txt").read_text().splitlines() if line and not line.startswith("#")]


def test_colmap_images_txt_without_points2d_lines_is_refused(colmap_folder):
    (colmap_folder / "images.txt").write_text("\n".join(pose_lines(colmap_folder)) + "\n")
    # read as COLMAP does, lines 2, 4 and 6 would be the POINTS2D lines of 1, 3 and 5: three of six views
    with pytest.raises(SceneFormatError, match=r"images\.txt:2: this is the pose line of image im1\.png.*empty line"):
        ibmgpu.load_scene(colmap_folder)


def test_colmap_points2d_lines_are_checked(colmap_folder):
    lines = pose_lines(colmap_folder)
    entries = [[pose, "1.5 2.5 -1 3 4 17"] for pose in lines]
    (colmap_folder / "images.txt").write_text("\n".join(sum(entries, [])))  # no newline after the last line
    assert len(ibmgpu.load_scene(colmap_folder)) == 6
    entries[2][1] = "1.5 2.5"
    (colmap_folder / "images.txt").write_text("\n".join(sum(entries, [])) + "\n")
    with pytest.raises(SceneFormatError, match=r"images\.txt:6: expected the POINTS2D line of the image on line 5"):
        ibmgpu.load_scene(colmap_folder)
    entries[2][1] = "1.5 2.5 0.5"  # a POINT3D_ID must be whole
    (colmap_folder / "images.txt").write_text("\n".join(sum(entries, [])) + "\n")
    with pytest.raises(SceneFormatError, match=r"images\.txt:6: expected the POINTS2D line"):
        ibmgpu.load_scene(colmap_folder)
    (colmap_folder / "images.txt").write_text("\n".join(sum(entries[:2], [])) + "\n" + lines[5])
    assert len(ibmgpu.load_scene(colmap_folder)) == 3  # the last pose line may end the file


def test_colmap_count_headers_must_match(colmap_folder):
    text = (colmap_folder / "images.txt").read_text()
    assert "# Number of images: 6" in text
    lines = text.splitlines()
    commented = [("# " + line if line.endswith("im3.png") else line) for line in lines]
    (colmap_folder / "images.txt").write_text("\n".join(commented) + "\n")
    with pytest.raises(SceneFormatError, match=r"images\.txt:4: the header announces 6 images but the file holds 5"):
        ibmgpu.load_scene(colmap_folder)
    no_header = [line for line in commented if "Number of images" not in line]
    (colmap_folder / "images.txt").write_text("\n".join(no_header) + "\n")
    assert len(ibmgpu.load_scene(colmap_folder)) == 5  # without the header, a commented-out view is the user's choice
    cameras = (colmap_folder / "cameras.txt").read_text().splitlines()
    (colmap_folder / "cameras.txt").write_text("\n".join(cameras[:-1]) + "\n")
    with pytest.raises(SceneFormatError, match=r"cameras\.txt:3: the header announces 6 cameras but the file holds 5"):
        ibmgpu.load_scene(colmap_folder)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda pose: pose.replace("im4.png", "im1.png"), r"images\.txt:\d+: image name im1\.png appears twice"),
        (lambda pose: "2" + pose[1:] if pose.startswith("5 ") else pose, r"images\.txt:\d+: IMAGE_ID 2 appears twice"),
    ],
    ids=["name", "id"],
)
def test_colmap_duplicates_are_refused(colmap_folder, edit, match):
    lines = (colmap_folder / "images.txt").read_text().splitlines()
    (colmap_folder / "images.txt").write_text("\n".join(edit(line) for line in lines) + "\n")
    with pytest.raises(SceneFormatError, match=match + r" \(first at line \d+, again at line \d+\)"):
        ibmgpu.load_scene(colmap_folder)


def test_colmap_duplicate_camera_ids_name_both_lines(colmap_folder):
    lines = (colmap_folder / "cameras.txt").read_text().splitlines()
    lines[-1] = "1" + lines[-1][1:]
    (colmap_folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneFormatError, match=r"cameras\.txt:9: camera id 1 appears twice \(first at line 4"):
        ibmgpu.load_scene(colmap_folder)


def test_middlebury_duplicate_names_are_refused(tmp_path):
    cameras = small_cameras(3)
    write_blank_images(tmp_path, ["a.png", "b.png"], cameras[:2])
    write_middlebury(tmp_path / "s_par.txt", cameras, ["a.png", "b.png", "./a.png"])
    with pytest.raises(SceneFormatError, match=r"s_par\.txt:4: image name \./a\.png appears twice \(first at line 2"):
        ibmgpu.load_scene(tmp_path)


def test_nerf_duplicate_frames_are_refused_with_their_lines(tmp_path):
    cameras = small_cameras(3)
    names = ["a.png", "b.png", "c.png"]
    write_blank_images(tmp_path, names, cameras)
    write_nerf(tmp_path / "transforms.json", cameras, names)
    data = json.loads((tmp_path / "transforms.json").read_text())
    data["frames"][2]["file_path"] = "./a"  # the Blender sets leave out the extension
    (tmp_path / "transforms.json").write_text(json.dumps(data, indent=2))
    lines = [
        n for n, line in enumerate((tmp_path / "transforms.json").read_text().splitlines(), 1) if "file_path" in line
    ]
    with pytest.raises(
        SceneFormatError,
        match=rf"transforms\.json:{lines[2]}: image a\.png appears twice \(first at frame 0 \(line {lines[0]}\), "
        rf"again at frame 2",
    ):
        ibmgpu.load_scene(tmp_path)


def test_calibration_json_duplicates_and_sizes(tmp_path):
    cameras = small_cameras(3)
    write_cameras_json(tmp_path, cameras, ["a.png", "b.png", "c.png"])
    assert len(ibmgpu.load_scene(tmp_path)) == 3
    content = json.loads((tmp_path / "cameras.json").read_text())
    content["views"][2]["image"] = "b.png"
    (tmp_path / "cameras.json").write_text(json.dumps(content, indent=1))
    with pytest.raises(
        SceneFormatError, match=r"cameras\.json:\d+: image b\.png appears twice \(first at camera view 1"
    ):
        ibmgpu.load_scene(tmp_path)
    content["views"][2]["image"] = "c.png"
    (tmp_path / "cameras.json").write_text(json.dumps(content, indent=1))
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((31, 40, 3), np.uint8))
    with pytest.raises(
        SceneFormatError, match=r"cameras\.json:\d+: camera view 2: image .*c\.png is 40x31 but its camera is 40x30"
    ):
        ibmgpu.load_scene(tmp_path)


def test_nerf_image_size_must_be_whole_pixels_and_match(tmp_path):
    cameras = small_cameras(2)
    write_blank_images(tmp_path, ["a.png", "b.png"], cameras)
    write_nerf(tmp_path / "transforms.json", cameras, ["a.png", "b.png"])
    data = json.loads((tmp_path / "transforms.json").read_text())
    data["frames"][1]["w"] = 40.5
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    with pytest.raises(SceneFormatError, match=r"transforms\.json:1: frame 1: w must be a whole number of pixels"):
        ibmgpu.load_scene(tmp_path)
    data["frames"][1]["w"] = 41
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    with pytest.raises(SceneFormatError, match=r"frame 1: image .*b\.png is 40x30 but its camera is 41x30"):
        ibmgpu.load_scene(tmp_path)


def same_cameras_by_name(scene, cameras, names):
    by_name = dict(zip(names, cameras, strict=True))
    for name, camera in zip(scene.names, scene.cameras, strict=True):
        P, Q = camera.P / np.linalg.norm(camera.P), by_name[name].P / np.linalg.norm(by_name[name].P)
        np.testing.assert_allclose(P * np.sign(np.vdot(P, Q)), Q, atol=1e-9)


@pytest.mark.parametrize("camera_file", ["viff.xml", "cams_Ps.mat"])
def test_oxford_stray_image_is_ignored_beside_matching_viff_images(tmp_path, camera_file):
    cameras = small_cameras(4)
    names = write_oxford(tmp_path, cameras)
    write_blank_images(tmp_path, ["a_stray.png"], cameras[:1])  # sorts first: would shift a sorted pairing
    scene = ibmgpu.load_scene(tmp_path, camera_file=camera_file)
    assert scene.names == names
    same_cameras_by_name(scene, cameras, names)
    assert scene.notes == [
        f"paired 4 images viff.NNN.* with the 4 matrices of {camera_file} by number",
        "ignored 1 image(s) not named viff.NNN.*: a_stray.png",
    ]


@pytest.mark.parametrize("camera_file", ["viff.xml", "cams_Ps.mat"])
def test_oxford_viff_images_must_match_the_matrices(tmp_path, camera_file):
    cameras = small_cameras(4)
    write_oxford(tmp_path, cameras)
    (tmp_path / "viff.002.png").rename(tmp_path / "other.png")  # 4 images and 4 matrices, but viff.002 is missing
    with pytest.raises(SceneFormatError, match=r"no image viff\.NNN\.\* for matrix 002"):
        ibmgpu.load_scene(tmp_path, camera_file=camera_file)
    (tmp_path / "other.png").rename(tmp_path / "viff.002.png")
    write_blank_images(tmp_path, ["viff.004.png"], cameras[:1])
    with pytest.raises(SceneFormatError, match=r"no matrix for viff\.004\.png \(5 viff images, 4 matrices\)"):
        ibmgpu.load_scene(tmp_path, camera_file=camera_file)
    (tmp_path / "viff.004.png").rename(tmp_path / "viff.4.jpg")  # another spelling of number 4
    write_blank_images(tmp_path, ["viff.004.png"], cameras[:1])
    with pytest.raises(SceneFormatError, match=r"two images have number 4"):
        ibmgpu.load_scene(tmp_path, camera_file=camera_file)


@pytest.mark.parametrize("camera_file", ["viff.xml", "cams_Ps.mat"])
def test_oxford_other_names_pair_in_natural_order_only_with_equal_counts(tmp_path, camera_file):
    cameras = small_cameras(11)
    names = [f"img{i}.png" for i in range(1, 12)]  # img2 < img10 in natural order, not in sorted order
    write_oxford(tmp_path, cameras, names)
    scene = ibmgpu.load_scene(tmp_path, camera_file=camera_file)
    assert scene.names == names
    same_cameras_by_name(scene, cameras, names)
    assert scene.notes == [
        f"paired 11 images with the 11 matrices of {camera_file} in natural sort order "
        "(img1.png with the first matrix, img11.png with the last)"
    ]
    write_blank_images(tmp_path, ["extra.png"], cameras[:1])
    with pytest.raises(
        SceneFormatError, match=rf"{camera_file}: {camera_file} holds 11 matrices but the folder has 12"
    ):
        ibmgpu.load_scene(tmp_path, camera_file=camera_file)


def test_natural_key_orders_numbers_by_value():
    names = ["img10.png", "img2.png", "IMG1.png", "img2b.png", "a.png"]
    assert sorted(names, key=natural_key) == ["a.png", "IMG1.png", "img2.png", "img2b.png", "img10.png"]


def test_viff_xml_repeated_matrix_is_refused(tmp_path):
    write_oxford(tmp_path, small_cameras(3), mat=False)
    text = (tmp_path / "viff.xml").read_text()
    (tmp_path / "viff.xml").write_text(text.replace("viff002_matrix", "viff1_matrix"))
    with pytest.raises(
        SceneFormatError, match=r"viff\.xml:5: viff1_matrix repeats matrix 1 \(viff001_matrix on line 4"
    ):
        ibmgpu.load_scene(tmp_path)


def test_middlebury_good_silhouette_list(shared_data):
    scene = ibmgpu.load_scene(shared_data / "dinoSparseRing")
    assert scene.silhouette_views == [v for v in range(16) if v != 5]  # dinoSR0006.png is not listed
    assert scene.notes == [
        "dinoSR_good_silhouette_images.txt lists 15 of the 16 views as giving good silhouettes "
        "(not listed: dinoSR0006.png)"
    ]
    subset = scene.subset([5, 15, 0, -2])
    assert subset.names == ["dinoSR0006.png", "dinoSR0016.png", "dinoSR0001.png", "dinoSR0015.png"]
    assert subset.silhouette_views == [1, 2, 3]
    assert subset.subset([0]).silhouette_views == []
    assert ibmgpu.load_scene(shared_data / "templeSparseRing").silhouette_views is None


@pytest.mark.parametrize(
    ("lines", "match"),
    [
        (["a.png", "d.png"], r"s_good_silhouette_images\.txt:2: d\.png is not an image of the par file"),
        (["c.png", "", "./c.png"], r"s_good_silhouette_images\.txt:3: image name \./c\.png appears twice"),
        (["a.png b.png"], r"s_good_silhouette_images\.txt:1: expected one image name per line"),
        ([""], r"s_good_silhouette_images\.txt: lists no images"),
    ],
    ids=["unknown", "twice", "two-per-line", "empty"],
)
def test_bad_silhouette_lists_name_file_and_line(tmp_path, lines, match):
    cameras = small_cameras(3)
    write_blank_images(tmp_path, ["a.png", "b.png", "c.png"], cameras)
    write_middlebury(tmp_path / "s_par.txt", cameras, ["a.png", "b.png", "c.png"])
    (tmp_path / "s_good_silhouette_images.txt").write_text("\n".join(["c.png", "a.png"]) + "\n")
    scene = ibmgpu.load_scene(tmp_path)
    assert scene.silhouette_views == [0, 2]  # in the scene's order
    (tmp_path / "s_good_silhouette_images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneFormatError, match=match):
        ibmgpu.load_scene(tmp_path)
