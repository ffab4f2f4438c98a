"""Facts of the real datasets in ../shared/data (its README): cameras, boxes, the two Oxford camera files."""

import numpy as np
import pytest

import ibmgpu

from .tolerances import tolerance

BOXES = {  # tight bounding boxes published in each dataset's README.txt
    "dinoSparseRing": ((-0.061897, -0.018874, -0.057845), (0.010897, 0.068227, 0.015495)),
    "templeSparseRing": ((-0.073568, 0.021728, -0.012445), (0.028855, 0.181892, 0.062736)),
}


def box_corners(lo, hi) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


@pytest.mark.parametrize("name", sorted(BOXES))
def test_middlebury_rings(shared_data, name):
    folder = shared_data / name
    scene = ibmgpu.load_scene(folder)
    assert len(scene) == 16 and scene.format == "middlebury"
    lines = (folder / f"{name.replace('SparseRing', 'SR')}_par.txt").read_text().split("\n")[1:17]
    for camera, line in zip(scene.cameras, lines, strict=True):
        values = np.array(line.split()[1:], dtype=np.float64)
        K, R, t = values[:9].reshape(3, 3), values[9:18].reshape(3, 3), values[18:]
        expected = K @ np.hstack([R, t[:, None]])
        np.testing.assert_allclose(camera.P, expected, **tolerance("projection_matrix", "float64"))
        np.testing.assert_allclose(camera.R @ camera.R.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(camera.R) == pytest.approx(1.0, abs=1e-5)
        assert camera.image_size == (640, 480)
    lo, hi = BOXES[name]
    centre = (np.array(lo) + np.array(hi)) / 2
    for camera in scene.cameras:
        # the box lies in front of every camera, its centre projects inside the image, and most of the box's
        # projection does too (the object leaves the field of view in some images, README.txt)
        pixels, depth = camera.project(box_corners(lo, hi))
        assert np.all(depth > 0)
        (u, v), _ = camera.project(centre)
        assert 0 <= u < 640 and 0 <= v < 480
        low, high = np.maximum(pixels.min(0), [-0.5, -0.5]), np.minimum(pixels.max(0), [639.5, 479.5])
        box_area = np.prod(pixels.max(0) - pixels.min(0))
        assert np.prod(high - low) > 0.6 * box_area


def test_oxford_xml_and_mat_agree_up_to_scale(shared_data):
    folder = shared_data / "oxford_dinosaur"
    from_mat = ibmgpu.load_scene(folder)
    from_xml = ibmgpu.load_scene(folder, camera_file="viff.xml")
    assert from_mat.format == "oxford-mat" and from_xml.format == "oxford-xml"
    assert len(from_mat) == len(from_xml) == 36
    assert from_mat.names == from_xml.names and from_mat.names[0] == "viff.000.png"
    import scipy.io

    raw = scipy.io.loadmat(str(folder / "dino_Ps.mat"))["P"].ravel()
    for a, b, P in zip(from_mat.cameras, from_xml.cameras, raw, strict=True):
        assert a.image_size == (720, 576)
        assert a.K[0, 0] > 0 and a.K[1, 1] > 0 and np.linalg.det(a.R) == pytest.approx(1.0, abs=1e-12)
        # RQ reproduces the file's matrix up to scale (and sign)
        scale = np.linalg.norm(P) / np.linalg.norm(a.P) * np.sign(np.vdot(P, a.P))
        np.testing.assert_allclose(scale * a.P, P, rtol=0, atol=1e-9 * np.abs(P).max())
        # viff.xml prints 5 significant digits: the same camera to that precision
        np.testing.assert_allclose(b.P / np.abs(b.P).max(), a.P / np.abs(a.P).max(), atol=2e-4)
        np.testing.assert_allclose(b.center, a.center, atol=2e-3 * np.linalg.norm(a.center))


def test_oxford_published_bounds_project_inside_images(shared_data):
    """The README's bounds of the Oxford dinosaur hold the object seen in the photographs: its centre projects
    into every image, and the chroma-keyed silhouette lies inside the projection of the bounds' box (every third
    view, >= 97 % of its pixels: the bounds are approximate; measured >= 98.8 %, median 99.9 %)."""
    from ibmgpu.silhouettes import chroma_key

    scene = ibmgpu.load_scene(shared_data / "oxford_dinosaur")
    lo, hi = np.array([-0.042, -0.079, -0.72]), np.array([0.038, 0.022, -0.538])
    inside = []
    for view, camera in enumerate(scene.cameras):
        (u, v), depth = camera.project((lo + hi) / 2)
        assert depth > 0 and 0 <= u < 720 and 0 <= v < 576
        if view % 3 == 0:
            pixels, depths = camera.project(box_corners(lo, hi))
            assert np.all(depths > 0)
            rows, columns = np.nonzero(chroma_key(scene.images[view]))
            low, high = pixels.min(axis=0), pixels.max(axis=0)
            inside.append(np.mean((columns >= low[0]) & (columns <= high[0]) & (rows >= low[1]) & (rows <= high[1])))
    print(f"silhouette pixels inside the projected bounds: lowest {min(inside):.4f}, median {np.median(inside):.4f}")
    assert min(inside) >= 0.97
