"""Image files behind the loaders: non-UTF-8 paths, truncated files, sizes checked again at decode."""

import os
import shutil
import subprocess
import sys
import warnings

import cv2
import numpy as np
import pytest

import ibmgpu
from ibmgpu import SceneFormatError
from ibmgpu.io.colmap import write_colmap
from ibmgpu.io.images import image_size, read_mask, read_rgb
from ibmgpu.io.middlebury import write_middlebury
from ibmgpu.io.nerf import write_nerf

from .scenes import small_cameras, unavailable, write_blank_images, write_cameras_json, write_oxford

NAMES = ["a.png", "b.png", "c.png"]

# Loads each scene folder given on the command line and decodes every image and mask: run in a child process, so
# that a crash inside OpenCV fails the test instead of killing pytest.
LOAD_ALL = """
import sys
import ibmgpu
for folder in sys.argv[1:]:
    scene = ibmgpu.load_scene(folder)
    images = [scene.images[v] for v in range(len(scene))]
    masks = [] if scene.masks is None else [scene.masks[v] for v in range(len(scene))]
    print(scene.format, len(scene), images[0].shape, len(masks))
"""


def textured(height: int, width: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def middlebury_folder(folder, suffix=".png", masks=False):
    cameras = small_cameras(3)
    names = [f"{n}{suffix}" for n in "abc"]
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        cv2.imwrite(str(folder / name), textured(30, 40))
    write_middlebury(folder / "s_par.txt", cameras, names)
    if masks:
        (folder / "masks").mkdir()
        for name in names:
            cv2.imwrite(str((folder / "masks" / name).with_suffix(".png")), np.full((30, 40), 255, np.uint8))
    return folder, names


def test_scenes_in_a_folder_whose_name_is_not_utf8_load_and_decode(tmp_path):
    cameras = small_cameras(3)
    sources = tmp_path / "sources"
    middlebury_folder(sources / "middlebury", masks=True)
    write_blank_images(sources / "colmap" / "images", NAMES, cameras)
    write_colmap(sources / "colmap", cameras, NAMES)
    write_blank_images(sources / "nerf", NAMES, cameras)
    write_nerf(sources / "nerf" / "transforms.json", cameras, NAMES)
    write_oxford(sources / "oxford-xml", cameras, mat=False)
    write_oxford(sources / "oxford-mat", cameras, xml=False)
    write_cameras_json(sources / "calibration", cameras, NAMES)
    parent = os.fsdecode(os.fsencode(str(tmp_path)) + b"/sc\xe9ne")  # Latin-1 "scène": not valid UTF-8
    try:
        shutil.copytree(sources, parent)
    except OSError as error:  # e.g. macOS file systems accept UTF-8 names only
        unavailable(f"this file system refuses a non-UTF-8 name: {error}")
    folders = sorted(os.path.join(parent, name) for name in os.listdir(parent))
    result = subprocess.run([sys.executable, "-c", LOAD_ALL, *folders], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"exit {result.returncode}: {result.stderr[-2000:]}"
    lines = result.stdout.splitlines()
    assert sorted(line.split()[0] for line in lines) == [
        "colmap",
        "ibmgpu-cameras",
        "middlebury",
        "nerf",
        "oxford-mat",
        "oxford-xml",
    ]
    assert all(" 3 (30, 40, 3)" in line for line in lines)
    assert any(line.startswith("middlebury") and line.endswith(" 3") for line in lines)  # its 3 masks decoded


def truncate(path, keep: int) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:keep] if keep >= 0 else data[:keep])


def test_truncated_jpeg_is_refused_at_load_and_at_decode(tmp_path):
    folder, names = middlebury_folder(tmp_path, ".jpg")
    path = folder / names[1]
    truncate(path, -200)
    with pytest.raises(
        SceneFormatError, match=r"b\.jpg: truncated JPEG.*FF D9.*--allow-truncated.*allow_truncated=True"
    ):
        ibmgpu.load_scene(folder)
    with pytest.raises(SceneFormatError, match=r"b\.jpg: truncated JPEG"):
        read_rgb(path)  # libjpeg alone would decode it with a warning on stderr


def test_truncated_file_found_at_decode_when_it_changed_after_loading(tmp_path):
    folder, names = middlebury_folder(tmp_path, ".jpg")
    scene = ibmgpu.load_scene(folder)
    truncate(folder / names[2], -100)
    with pytest.raises(SceneFormatError, match=r"c\.jpg: truncated JPEG"):
        scene.images[2]


def test_allow_truncated_decodes_with_one_warning_and_a_note(tmp_path):
    folder, names = middlebury_folder(tmp_path, ".jpg")
    truncate(folder / names[0], -150)
    with pytest.warns(UserWarning, match=r"a\.jpg: truncated JPEG") as caught:
        scene = ibmgpu.load_scene(folder, allow_truncated=True)
        for _ in range(3):
            assert scene.images[0].shape == (30, 40, 3)
        assert scene.subset([0]).images[0].shape == (30, 40, 3)
    assert len([w for w in caught if "truncated" in str(w.message)]) == 1
    assert any("1 truncated image file(s) used as they are (allow_truncated=True): a.jpg" in n for n in scene.notes)


def test_truncated_png_is_refused_and_used_only_when_it_can_be(tmp_path):
    folder, names = middlebury_folder(tmp_path, ".png", masks=True)
    truncate(folder / names[0], -12)  # only the IEND chunk lost: every row is there
    with pytest.raises(SceneFormatError, match=r"a\.png: truncated PNG.*IEND"):
        ibmgpu.load_scene(folder)
    with pytest.warns(UserWarning, match="truncated PNG"):
        scene = ibmgpu.load_scene(folder, allow_truncated=True)
        assert np.array_equal(scene.images[0], textured(30, 40)[:, :, ::-1])
    size = len((folder / names[2]).read_bytes())
    truncate(folder / names[2], int(0.6 * size))  # cut in the pixel data: the rows before the cut are kept
    with pytest.warns(UserWarning, match=r"c\.png: truncated PNG"):  # a.png warned once already
        scene = ibmgpu.load_scene(folder, allow_truncated=True)
        decoded, truth = scene.images[2], textured(30, 40)[:, :, ::-1]
        whole_rows = np.all(decoded == truth, axis=(1, 2))
        assert decoded.shape == (30, 40, 3) and whole_rows[:5].all() and not whole_rows.all()
    truncate(folder / names[1], 40)  # cut inside the header: nothing to decode
    with pytest.warns(UserWarning, match=r"b\.png: truncated PNG"):
        scene = ibmgpu.load_scene(folder, allow_truncated=True)
        with pytest.raises(SceneFormatError, match=r"b\.png: not a readable image \(truncated PNG"):
            scene.images[1]
    folder, names = middlebury_folder(tmp_path / "masked", ".png", masks=True)
    truncate(folder / "masks" / names[1], -12)
    with pytest.raises(SceneFormatError, match=r"masks/b\.png: truncated PNG"):
        ibmgpu.load_scene(folder)


def test_complete_files_with_padding_or_trailing_data_are_accepted(tmp_path):
    folder, names = middlebury_folder(tmp_path, ".jpg")
    for name, extra in zip(names, [b"\0" * 70000, b"motion photo video after EOI" * 50, b""], strict=True):
        with open(folder / name, "ab") as f:
            f.write(extra)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scene = ibmgpu.load_scene(folder)
        assert all(scene.images[v].shape == (30, 40, 3) for v in range(3))
    assert not scene.notes


def test_image_changed_to_another_size_after_loading_is_refused_at_decode(tmp_path):
    folder, names = middlebury_folder(tmp_path, ".png", masks=True)
    scene = ibmgpu.load_scene(folder)
    cv2.imwrite(str(folder / names[1]), textured(31, 40))
    with pytest.raises(SceneFormatError, match=r"b\.png: decodes to 40x31 but was 40x30 when the scene was loaded"):
        scene.images[1]
    cv2.imwrite(str(folder / "masks" / names[2]), np.zeros((30, 41), np.uint8))
    with pytest.raises(SceneFormatError, match=r"masks/c\.png: decodes to 41x30 but was 40x30"):
        scene.masks[2]
    assert scene.images[0].shape == (30, 40, 3)


def test_decoded_size_must_match_the_header(tmp_path):
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), textured(30, 40))
    data = bytearray(path.read_bytes())
    data[16:24] = (41).to_bytes(4, "big") + (30).to_bytes(4, "big")  # IHDR says 41 wide (its CRC no longer fits)
    path.write_bytes(bytes(data))
    assert image_size(path) == (41, 30)
    with pytest.raises(SceneFormatError, match=r"a\.png: not a readable image"):
        read_rgb(path)
    with pytest.raises(SceneFormatError, match=r"a\.png: not a readable mask image"):
        read_mask(path)


def test_missing_and_empty_image_files(tmp_path):
    with pytest.raises(SceneFormatError, match=r"nope\.png: image file not found"):
        read_rgb(tmp_path / "nope.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(SceneFormatError, match=r"empty\.png: not a readable image"):
        image_size(tmp_path / "empty.png")


def test_masks_with_an_alpha_channel(tmp_path):
    """A cut-out (alpha varies) marks the object by alpha; an opaque RGBA mask by its colour channels."""
    cutout = np.full((4, 5, 4), 255, np.uint8)
    cutout[:, :, 3] = 0
    cutout[1:3, 1:4, 3] = 255
    opaque = np.zeros((4, 5, 4), np.uint8)
    opaque[:, :, 3] = 255
    opaque[0, 0, :3] = 255
    for name, image, expected in (("cutout.png", cutout, cutout[:, :, 3] > 0), ("opaque.png", opaque, None)):
        cv2.imwrite(str(tmp_path / name), image)
        mask = read_mask(tmp_path / name)
        if expected is None:
            expected = np.zeros((4, 5), bool)
            expected[0, 0] = True
        np.testing.assert_array_equal(mask, expected)


def test_a_broken_link_among_the_photos_is_refused_by_name(tmp_path):
    """A folder of photos holding a symbolic link whose target is gone: refused, naming the link and its target
    (it used to be left out unsaid, so ``ibmgpu sfm`` reported "3 of 3 registered" for four photos)."""
    from ibmgpu.io.images import folder_images

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "b.png").symlink_to(tmp_path / "gone.png")
    (tmp_path / "notes.txt").symlink_to(tmp_path / "gone.txt")  # not an image: not its business
    with pytest.raises(SceneFormatError, match=r"b\.png: a symbolic link to .*gone\.png, which does not exist"):
        folder_images(tmp_path)
    (tmp_path / "b.png").unlink()
    assert folder_images(tmp_path) == [tmp_path / "a.png"]
