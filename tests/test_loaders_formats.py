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


# Hostile input: JSON numbers and nesting, Oxford matrices, unreadable folders, several camera files.


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda c: c["K"][0].__setitem__(0, 10**400), r"camera: 'K' holds a number beyond float64's range"),
        (lambda c: c["dist"].__setitem__(0, 10**400), r"camera: 'dist' holds a number beyond float64's range"),
        (lambda c: c["image_size"].__setitem__(0, 10**400), r"camera: 'image_size' holds a number beyond"),
        (lambda c: c["views"][1]["t"].__setitem__(2, -(10**400)), r"camera view 1: 't' holds a number beyond"),
        (lambda c: c["views"][0]["R"][1].__setitem__(1, 10**400), r"camera view 0: 'R' holds a number beyond"),
    ],
    ids=["K", "dist", "image_size", "t", "R"],
)
def test_calibration_json_huge_integers_are_format_errors(tmp_path, edit, match):
    write_cameras_json(tmp_path, small_cameras(3), ["a.png", "b.png", "c.png"])
    content = json.loads((tmp_path / "cameras.json").read_text())
    edit(content)  # json reads 10**400 as a Python int, which NumPy refused with OverflowError
    (tmp_path / "cameras.json").write_text(json.dumps(content))
    with pytest.raises(SceneFormatError, match=rf"cameras\.json: {match}"):
        ibmgpu.load_scene(tmp_path)


@pytest.mark.parametrize("camera_file", [None, "cameras.json"])
def test_deeply_nested_cameras_json_is_a_format_error(tmp_path, camera_file):
    write_cameras_json(tmp_path, small_cameras(3), ["a.png", "b.png", "c.png"])
    (tmp_path / "cameras.json").write_text('{"format": "ibmgpu-cameras", "K": ' + "[" * 100_000)
    with pytest.raises(SceneFormatError, match=r"cameras\.json: JSON nested too deeply to read"):
        ibmgpu.load_scene(tmp_path, camera_file=camera_file)


@pytest.mark.parametrize("camera_file", ["viff.xml", "cams_Ps.mat"])
def test_oxford_singular_matrix_is_named(tmp_path, camera_file):
    import scipy.io

    cameras = small_cameras(3)
    write_oxford(tmp_path, cameras)
    P = cameras[2].P.copy()
    P[:, 2] = P[:, 0] + P[:, 1]  # rank-2 left block
    text = (tmp_path / "viff.xml").read_text()
    old = " ".join(repr(float(v)) for v in cameras[2].P.ravel())
    (tmp_path / "viff.xml").write_text(text.replace(old, " ".join(repr(float(v)) for v in P.ravel())))
    cells = scipy.io.loadmat(str(tmp_path / "cams_Ps.mat"))["P"]
    cells[0, 2] = P
    scipy.io.savemat(str(tmp_path / "cams_Ps.mat"), {"P": cells})
    label = "viff002_matrix" if camera_file == "viff.xml" else r"P\{3\}"
    with pytest.raises(
        SceneFormatError,
        match=rf"{camera_file}: matrix 2 \({label}, image viff\.002\.png\) has a singular left 3x3 block",
    ):
        ibmgpu.load_scene(tmp_path, camera_file=camera_file)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ("nan 1 2 3 4 5 6 7 8 9 10 11", "holds NaN or infinity"),
        ("1 2 -inf 3 4 5 6 7 8 9 10 11", "holds NaN or infinity"),
        (".nan 1 2 3 4 5 6 7 8 9 10 11", r"matrix 0 \(viff000_matrix, image viff\.000\.png\) contains NaN"),
        ("1 2 3 4 5 6 7 8 9 10 11", "holds 11 values in <data>, but a 3x4 matrix has 12"),
    ],
)
def test_viff_xml_non_finite_or_short_matrix_says_so(tmp_path, data, match):
    write_blank_images(tmp_path, ["viff.000.png"], small_cameras(1))
    (tmp_path / "viff.xml").write_text(
        '<?xml version="1.0"?>\n<opencv_storage>\n<viff000_matrix type_id="opencv-matrix"><rows>3</rows>'
        f"<cols>4</cols><dt>d</dt><data>{data}</data></viff000_matrix>\n</opencv_storage>\n"
    )
    with pytest.raises(SceneFormatError, match=rf"viff\.xml: .*{match}"):
        ibmgpu.load_scene(tmp_path)


def test_a_scene_folder_that_cannot_be_listed_says_so(tmp_path, monkeypatch):
    import os

    cameras = small_cameras(3)
    write_blank_images(tmp_path, ["a.png", "b.png", "c.png"], cameras)
    write_middlebury(tmp_path / "s_par.txt", cameras, ["a.png", "b.png", "c.png"])
    scandir = os.scandir

    def refuse(path="."):  # what a folder without read permission does (root reads any folder: simulated)
        if os.fspath(path) == os.fspath(tmp_path):
            raise PermissionError(13, "Permission denied", os.fspath(path))
        return scandir(path)

    monkeypatch.setattr(os, "scandir", refuse)
    with pytest.raises(SceneFormatError, match=r"cannot read the scene folder \(Permission denied\)"):
        ibmgpu.load_scene(tmp_path)


def test_several_camera_formats_are_noted_with_how_to_pick(tmp_path):
    cameras, names = small_cameras(3), ["a.png", "b.png", "c.png"]
    write_blank_images(tmp_path, names, cameras)
    write_middlebury(tmp_path / "s_par.txt", cameras, names)
    shifted = [ibmgpu.Camera(c.K, c.R, c.t + 0.1, width=c.width, height=c.height) for c in cameras]
    write_nerf(tmp_path / "transforms.json", shifted, names)
    scene = ibmgpu.load_scene(tmp_path)
    assert scene.format == "middlebury"
    assert scene.notes == [
        "several camera files: used s_par.txt (middlebury), not transforms.json (nerf); to use another, pass "
        "camera_file='transforms.json' to load_scene (or that file's path as the scene)"
    ]
    for picked in (
        ibmgpu.load_scene(tmp_path, camera_file="transforms.json"),
        ibmgpu.load_scene(tmp_path / "transforms.json"),
    ):
        assert picked.format == "nerf" and not picked.notes
        same_cameras_by_name(picked, shifted, names)
    write_blank_images(tmp_path / "images", names, cameras)
    write_colmap(tmp_path / "sparse" / "0", shifted, names)
    notes = ibmgpu.load_scene(tmp_path).notes
    assert notes[0].startswith("several camera files: used s_par.txt (middlebury), not sparse/0/images.txt (colmap), ")
    assert "camera_file='sparse/0/images.txt' or camera_file='transforms.json'" in notes[0]
    for picked in (
        ibmgpu.load_scene(tmp_path, camera_file="sparse/0/images.txt"),
        ibmgpu.load_scene(tmp_path / "sparse" / "0" / "cameras.txt"),
    ):
        assert picked.format == "colmap" and picked.root == tmp_path
        same_cameras_by_name(picked, shifted, names)


def test_a_broken_camera_file_names_the_others_to_use(tmp_path):
    cameras = small_cameras(3)
    names = write_oxford(tmp_path, cameras, mat=False)
    (tmp_path / "stray.mat").write_bytes(b"not a MAT-file")  # preferred over viff.xml, but unreadable
    with pytest.raises(
        SceneFormatError,
        match=r"stray\.mat: not a MATLAB v5/v7 MAT-file.*; other camera files are here \(viff\.xml\): to use another, "
        r"pass camera_file='viff\.xml' to load_scene \(or that file's path as the scene\)$",
    ):
        ibmgpu.load_scene(tmp_path)
    same_cameras_by_name(ibmgpu.load_scene(tmp_path / "viff.xml"), cameras, names)


def test_numbers_of_thousands_of_digits_are_format_errors(colmap_folder, tmp_path_factory):
    # int() refuses more than 4300 digits with a raw ValueError
    text = (colmap_folder / "images.txt").read_text()
    many = "9" * 5000
    header = r":4: the header announces 9+\.\.\. \(5000 digits\) images but the file holds 6 \(truncated"
    image_id = r":5: IMAGE_ID and CAMERA_ID must be integers \(plain digits\), got '9+\.\.\.'"
    for edited, match in (
        (text.replace("# Number of images: 6", f"# Number of images: {many}"), header),
        (text.replace("\n1 ", f"\n{many} ", 1), image_id),
    ):
        (colmap_folder / "images.txt").write_text(edited)
        with pytest.raises(SceneFormatError, match=rf"images\.txt{match}"):
            ibmgpu.load_scene(colmap_folder)
    oxford = tmp_path_factory.mktemp("oxford")
    write_oxford(oxford, small_cameras(3), mat=False)
    text = (oxford / "viff.xml").read_text()
    (oxford / "viff.xml").write_text(text.replace("viff001_matrix", f"viff{many}_matrix"))
    with pytest.raises(SceneFormatError, match=r"viff\.xml:4: viff999999999\.\.\._matrix: a matrix number of 5000"):
        ibmgpu.load_scene(oxford)


def _opencv_cameras_txt(folder, k1, k2=0.0):
    """cameras.txt with each PINHOLE camera rewritten as OPENCV with the given k1, k2; the lines of the cameras."""
    lines = (folder / "cameras.txt").read_text().splitlines()
    numbers = []
    for number, line in enumerate(lines, 1):
        if line and not line.startswith("#"):
            tokens = line.split()
            assert tokens[1] == "PINHOLE"
            lines[number - 1] = " ".join([tokens[0], "OPENCV", *tokens[2:], repr(k1), repr(k2), "0", "0"])
            numbers.append(number)
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    return numbers


@pytest.mark.parametrize(
    ("k1", "k2", "match"),
    [
        (1e6, 0.0, r"outside the photographed one"),
        (-50.0, 0.0, r"stops increasing at normalised radius"),
        (0.0, -1e4, r"stops increasing"),
    ],
)
def test_colmap_distortion_that_is_no_lens_is_refused(colmap_folder, k1, k2, match):
    numbers = _opencv_cameras_txt(colmap_folder, k1, k2)
    with pytest.raises(
        SceneFormatError, match=rf"cameras\.txt:{numbers[0]}: camera \d+ \(OPENCV\): distortion .*{match}"
    ):
        ibmgpu.load_scene(colmap_folder)


def test_colmap_plausible_distortion_is_read(colmap_folder):
    _opencv_cameras_txt(colmap_folder, -0.1, 0.01)  # barrel distortion: the factor falls, the radius still grows
    scene = ibmgpu.load_scene(colmap_folder)
    assert scene.images[0].shape[2] == 3


def test_nerf_and_cameras_json_distortion_is_checked(tmp_path):
    cameras = small_cameras(2)
    names = ["a.png", "b.png"]
    write_blank_images(tmp_path, names, cameras)
    write_nerf(tmp_path / "transforms.json", cameras, names)
    data = json.loads((tmp_path / "transforms.json").read_text())
    data["frames"][1]["k1"] = -50
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    with pytest.raises(SceneFormatError, match=r"transforms\.json:1: frame 1: distortion k1=-50 .*not a lens"):
        ibmgpu.load_scene(tmp_path)
    other = tmp_path / "json"
    write_cameras_json(other, cameras, names)
    content = json.loads((other / "cameras.json").read_text())
    content["dist"] = [1e6, 0, 0, 0, 0]
    (other / "cameras.json").write_text(json.dumps(content, indent=1))
    with pytest.raises(SceneFormatError, match=r"cameras\.json: camera: distortion k1=1e\+06 .*outside"):
        ibmgpu.load_scene(other)


def test_twelve_bit_data_in_sixteen_bit_images_is_scaled_by_twelve_bits(tmp_path):
    from ibmgpu.io.images import read_rgb

    ramp = (np.arange(40 * 30).reshape(30, 40) * 4095 // (40 * 30 - 1)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "twelve.png"), ramp)
    image = read_rgb(tmp_path / "twelve.png")
    assert image.max() == 255 and image.dtype == np.uint8  # not 15 (the top 8 of 16 bits)
    np.testing.assert_array_equal(image[..., 0], ramp >> 4)
    full = ramp * 16 + 15
    cv2.imwrite(str(tmp_path / "sixteen.png"), full)
    np.testing.assert_array_equal(read_rgb(tmp_path / "sixteen.png")[..., 0], full >> 8)
