"""The structure-from-motion scene folder: written from a synthetic reconstruction with known truth, read back by
``load_scene`` and by an independent parse of the COLMAP text files, the PLY and ``sfm.json``; atomic writing."""

import errno
import json
import os

import cv2
import numpy as np
import pytest
import trimesh

import ibmgpu
from ibmgpu import Camera, InputError
from ibmgpu.calibration import distort
from ibmgpu.outputs import WriteError, atomic_folder, check_output_folder
from ibmgpu.structure_from_motion import scene_folder
from ibmgpu.structure_from_motion.reconstruction import Observations, Reconstruction
from ibmgpu.structure_from_motion.scene_folder import write_scene
from ibmgpu.synthetic import make_scene

from .tolerances import tolerance

P_TOL = tolerance("projection_matrix", "float64")
PIXEL_TOL = tolerance("pixels", "float64")
POINT_TOL = tolerance("points", "float64")
UNREGISTERED = 4  # the image of the five that gets no camera
EXTRA_KEYPOINTS = 6  # keypoints per image in no track
RATIO = np.float32(0.8)


def pixels_through_lens(camera: Camera, lens, X: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of world points X (N, 3) through the RADIAL lens ``(k1, k2)`` (applied before K)."""
    x = X @ camera.R.T + camera.t
    xy = distort(x[:, :2] / x[:, 2:3], np.asarray(lens, np.float64))
    return xy @ camera.K[:2, :2].T + camera.K[:2, 2]


def build(tmp_path, *, lens=(0.0, 0.0), seed: int = 0, images: np.ndarray | None = None):
    """A reconstruction of a rendered sphere with known truth, and the input image files.

    Five views; view 4 unregistered; view 3's camera has another focal length (a second set of intrinsics).
    Keypoints are the projections (through ``lens``) of 40 points on the sphere plus noise of known size, shuffled
    among extra keypoints in no track. Returns (reconstruction, image paths, truth dict).
    """
    rng = np.random.default_rng(seed)
    synthetic = make_scene("sphere", n_views=5)
    images = synthetic.images if images is None else images
    folder = tmp_path / "input"
    folder.mkdir()
    names = [f"view{index:03d}.png" for index in range(len(images))]
    paths = [folder / name for name in names]
    for path, image in zip(paths, images, strict=True):
        path.write_bytes(cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))[1].tobytes())
    cameras = list(synthetic.cameras)
    K = cameras[3].K.copy()
    K[0, 0] *= 1.1
    K[1, 1] *= 1.1
    cameras[3] = Camera(K, cameras[3].R, cameras[3].t, width=cameras[3].width, height=cameras[3].height)
    directions = rng.normal(size=(40, 3))
    points = 0.5 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    colors = rng.integers(0, 256, size=(40, 3), dtype=np.uint8)
    keypoints, owners, noise_norms = [], [], []
    obs_point, obs_image, obs_feature = [], [], []
    for view, camera in enumerate(cameras):
        if view == UNREGISTERED:
            keypoints.append(rng.uniform(0, 70, size=(9, 2)))
            owners.append(np.full(9, -1))
            noise_norms.append(np.zeros(0))
            continue
        projected = pixels_through_lens(camera, lens, points)
        inside = np.flatnonzero(
            (projected[:, 0] > 0) & (projected[:, 0] < camera.width - 1) & (projected[:, 1] > 0)
            & (projected[:, 1] < camera.height - 1)
        )  # fmt: skip
        norms = rng.uniform(0.0, 0.5, len(inside))
        angles = rng.uniform(0, 2 * np.pi, len(inside))
        measured = projected[inside] + norms[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        extra = rng.uniform(0, [camera.width - 1, camera.height - 1], size=(EXTRA_KEYPOINTS, 2))
        order = rng.permutation(len(inside) + EXTRA_KEYPOINTS)  # keypoint k is entry order[k] of the stack
        stacked = np.vstack([measured, extra])
        stacked_owner = np.concatenate([inside, np.full(EXTRA_KEYPOINTS, -1)])
        keypoints.append(stacked[order])
        owners.append(stacked_owner[order])
        position = np.argsort(order)  # where entry j went
        obs_point += inside.tolist()
        obs_image += [view] * len(inside)
        obs_feature += position[: len(inside)].tolist()
        noise_norms.append(norms)
    obs_point, obs_image, obs_feature = (np.array(a, np.int64) for a in (obs_point, obs_image, obs_feature))
    pixel = np.array([keypoints[i][f] for i, f in zip(obs_image, obs_feature, strict=True)])
    all_norms = np.concatenate(noise_norms)  # in observation order (views in order, inside order)
    point_error = np.bincount(obs_point, all_norms, 40) / np.maximum(np.bincount(obs_point, minlength=40), 1)
    image_error = np.array([norms.mean() if len(norms) else np.nan for norms in noise_norms])
    distortion = np.tile(np.asarray(lens, np.float64), (5, 1))
    distortion[UNREGISTERED] = 0.0
    reconstruction = Reconstruction(
        names=names,
        image_sizes=[(camera.width, camera.height) for camera in cameras],
        cameras=[None if view == UNREGISTERED else camera for view, camera in enumerate(cameras)],
        distortion=distortion,
        keypoints=keypoints,
        points=points,
        colors=colors,
        observations=Observations(obs_point, obs_image, obs_feature, pixel),
        reprojection_error=image_error,
        unregistered={names[UNREGISTERED]: "too few matches (3 verified, 15 needed)"},
        focal_source="prior 1.2 * max(width, height), refined by bundle adjustment",
        choices={"ratio": RATIO, "pairs": np.int64(10), "bbox": np.array([-0.5, 0.5]), "unused": float("nan")},
    )
    truth = {
        "cameras": cameras,
        "images": images,
        "owners": owners,
        "point_error": point_error,
        "image_error": image_error,
        "observations": len(obs_point),
    }
    return reconstruction, paths, truth


def registered_names(reconstruction):
    return [name for index, name in enumerate(reconstruction.names) if index != UNREGISTERED]


def data_lines(path):
    """The lines after the leading ``#`` comments (empty lines kept: an empty POINTS2D line is data)."""
    lines = path.read_text().splitlines()
    while lines and lines[0].startswith("#"):
        lines.pop(0)
    return lines


def header(path, prefix: str) -> str:
    return next(line for line in path.read_text().splitlines() if line.startswith(prefix))


def no_hidden_siblings(folder) -> bool:
    return not [entry for entry in os.listdir(folder.parent) if entry.startswith(".")]


# ---- the folder, read back -------------------------------------------------------------------------------------


def test_load_scene_reads_the_written_folder(tmp_path):
    reconstruction, paths, truth = build(tmp_path)
    out = write_scene(reconstruction, tmp_path / "scene", paths)
    assert out == tmp_path / "scene"
    scene = ibmgpu.load_scene(out)
    assert scene.format == "colmap"
    assert scene.names == registered_names(reconstruction)
    expected = [camera for view, camera in enumerate(truth["cameras"]) if view != UNREGISTERED]
    for loaded, camera in zip(scene.cameras, expected, strict=True):
        np.testing.assert_allclose(loaded.K, camera.K, **P_TOL)
        np.testing.assert_allclose(loaded.R, camera.R, **P_TOL)
        np.testing.assert_allclose(loaded.t, camera.t, **P_TOL)
        assert loaded.image_size == camera.image_size
    for index, view in enumerate(v for v in range(5) if v != UNREGISTERED):
        np.testing.assert_array_equal(scene.images[index], truth["images"][view])
        assert (out / "images" / scene.names[index]).read_bytes() == paths[view].read_bytes()
    assert not (out / "images" / reconstruction.names[UNREGISTERED]).exists()
    assert sorted(os.listdir(out)) == ["images", "sfm.json", "sparse"]
    assert no_hidden_siblings(out)


def test_points_and_tracks_parse_back_to_the_truth(tmp_path):
    reconstruction, paths, truth = build(tmp_path)
    model = write_scene(reconstruction, tmp_path / "scene", paths) / "sparse"
    registered = [view for view in range(5) if view != UNREGISTERED]
    # cameras.txt: two sets of intrinsics (view 3's focal differs), shared by the others
    cameras = [line.split() for line in data_lines(model / "cameras.txt")]
    assert [row[:4] for row in cameras] == [["1", "RADIAL", "96", "72"], ["2", "RADIAL", "96", "72"]]
    for row, view in zip(cameras, (0, 3), strict=True):
        K = truth["cameras"][view].K
        expected = [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5, 0.0, 0.0]
        np.testing.assert_allclose(np.array(row[4:], float), expected, **PIXEL_TOL)
    # images.txt: pose line, then every keypoint as X Y POINT3D_ID in COLMAP's pixel convention
    lines = data_lines(model / "images.txt")
    assert len(lines) == 2 * len(registered)
    for index, view in enumerate(registered):
        pose, points2d = lines[2 * index].split(), lines[2 * index + 1].split()
        assert pose[0] == str(index + 1) and pose[9] == reconstruction.names[view]
        assert pose[8] == ("2" if view == 3 else "1")
        triples = np.array(points2d, float).reshape(-1, 3)
        np.testing.assert_allclose(triples[:, :2] - 0.5, reconstruction.keypoints[view], **PIXEL_TOL)
        owners = truth["owners"][view]
        np.testing.assert_array_equal(triples[:, 2], np.where(owners >= 0, owners + 1, -1))
    observations = truth["observations"]
    mean_per_image = float(header(model / "images.txt", "# Number of images").split(":")[-1])
    assert header(model / "images.txt", "# Number of images").startswith(f"# Number of images: {len(registered)},")
    assert mean_per_image == pytest.approx(observations / len(registered), rel=1e-5)
    # points3D.txt: POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)
    rows = [line.split() for line in data_lines(model / "points3D.txt")]
    assert [int(row[0]) for row in rows] == list(range(1, 41))
    xyz = np.array([row[1:4] for row in rows], float)
    np.testing.assert_allclose(xyz, reconstruction.points, **POINT_TOL)
    np.testing.assert_array_equal(np.array([row[4:7] for row in rows], int), reconstruction.colors)
    lengths = []
    for point, row in enumerate(rows):
        track = {(int(a), int(b)) for a, b in np.array(row[8:], int).reshape(-1, 2)}
        expected = {
            (index + 1, int(feature))
            for index, view in enumerate(registered)
            for feature in np.flatnonzero(truth["owners"][view] == point)
        }
        assert track == expected
        lengths.append(len(track))
        error = float(row[7])
        assert error == (pytest.approx(truth["point_error"][point], abs=1e-9) if track else -1.0)
    assert sum(lengths) == observations
    track_header = header(model / "points3D.txt", "# Number of points")
    assert track_header.startswith("# Number of points: 40, mean track length: ")
    assert float(track_header.split(":")[-1]) == pytest.approx(observations / 40, rel=1e-5)


def test_ply_holds_the_coloured_points(tmp_path):
    reconstruction, paths, _ = build(tmp_path)
    out = write_scene(reconstruction, tmp_path / "scene", paths)
    cloud = trimesh.load(out / "sparse" / "points.ply")
    np.testing.assert_allclose(np.asarray(cloud.vertices), reconstruction.points, atol=1e-6)  # float32 in PLY
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], reconstruction.colors)


def test_summary_records_choices_and_errors(tmp_path):
    reconstruction, paths, truth = build(tmp_path)
    out = write_scene(reconstruction, tmp_path / "scene", paths)
    summary = json.loads((out / "sfm.json").read_text())
    assert summary["unregistered"] == {"view004.png": "too few matches (3 verified, 15 needed)"}
    assert summary["registered"] == registered_names(reconstruction)
    assert summary["focal_source"] == reconstruction.focal_source
    assert summary["points"] == 40 and summary["observations"] == truth["observations"]
    assert summary["choices"] == {"ratio": float(RATIO), "pairs": 10, "bbox": [-0.5, 0.5], "unused": None}
    errors = summary["reprojection_error_px"]
    assert errors["view004.png"] is None
    for view, name in enumerate(reconstruction.names):
        if view != UNREGISTERED:
            assert errors[name] == pytest.approx(truth["image_error"][view], abs=1e-12)


def blobs(points: np.ndarray, width: int = 96, height: int = 72, sigma: float = 1.2) -> np.ndarray:
    """(H, W, 3) uint8 image of Gaussian spots centred at ``points`` (N, 2) pixels."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    value = sum(np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * sigma**2)) for x, y in points)
    return np.repeat(np.clip(np.round(250 * value), 0, 255).astype(np.uint8)[:, :, None], 3, axis=2)


def test_radial_distortion_round_trip_and_undistortion(tmp_path):
    lens = (-0.3, 0.05)
    camera = make_scene("sphere", n_views=5).cameras[0]
    K = camera.K
    ideal = np.array([[14.0, 12.0], [80.0, 14.0], [16.0, 60.0], [82.0, 58.0]])  # pinhole pixels near the corners
    normalised = (ideal - K[:2, 2]) / K[0, 0]
    distorted = distort(normalised, np.array(lens)) * K[0, 0] + K[:2, 2]
    assert np.all(np.linalg.norm(distorted - ideal, axis=1) > 1.5)  # the lens moves every spot visibly
    images = np.stack([blobs(distorted)] * 5)
    reconstruction, paths, truth = build(tmp_path, lens=lens, images=images)
    out = write_scene(reconstruction, tmp_path / "scene", paths)
    cameras = [line.split() for line in data_lines(out / "sparse" / "cameras.txt")]
    for row, view in zip(cameras, (0, 3), strict=True):
        K_view = truth["cameras"][view].K
        expected = [K_view[0, 0], K_view[0, 2] + 0.5, K_view[1, 2] + 0.5, *lens]
        assert row[1] == "RADIAL"
        np.testing.assert_allclose(np.array(row[4:], float), expected, **PIXEL_TOL)
    points_rows = [line.split() for line in data_lines(out / "sparse" / "points3D.txt")]
    errors = np.array([float(row[7]) for row in points_rows])
    seen = errors >= 0
    np.testing.assert_allclose(errors[seen], truth["point_error"][seen], atol=1e-9)  # projected through the lens
    scene = ibmgpu.load_scene(out)
    np.testing.assert_allclose(scene.cameras[0].K, K, **P_TOL)  # a pinhole camera with the same K
    undistorted = scene.images[0][:, :, 0].astype(np.float64)
    for x, y in ideal:  # each spot's centroid moved back to its pinhole pixel
        u0, v0 = int(round(x)), int(round(y))
        window = undistorted[v0 - 4 : v0 + 5, u0 - 4 : u0 + 5]
        v, u = np.mgrid[v0 - 4 : v0 + 5, u0 - 4 : u0 + 5]
        centroid = np.array([(window * u).sum(), (window * v).sum()]) / window.sum()
        assert np.linalg.norm(centroid - [x, y]) < 0.25


def test_distorted_camera_with_two_focal_lengths_is_written_opencv(tmp_path):
    reconstruction, paths, truth = build(tmp_path, lens=(-0.05, 0.0))
    camera = reconstruction.cameras[1]
    K = camera.K.copy()
    K[1, 1] *= 1.02
    reconstruction.cameras[1] = Camera(K, camera.R, camera.t, width=camera.width, height=camera.height)
    out = write_scene(reconstruction, tmp_path / "scene", paths)
    rows = [line.split() for line in data_lines(out / "sparse" / "cameras.txt")]
    opencv = [row for row in rows if row[1] == "OPENCV"]
    assert len(rows) == 3 and len(opencv) == 1
    expected = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, -0.05, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(np.array(opencv[0][4:], float), expected, **PIXEL_TOL)
    np.testing.assert_allclose(ibmgpu.load_scene(out).cameras[1].K, K, **P_TOL)


def test_link_mode_writes_symbolic_links(tmp_path):
    reconstruction, paths, truth = build(tmp_path)
    out = write_scene(reconstruction, tmp_path / "scene", paths, link=True)
    for view, name in enumerate(reconstruction.names):
        if view == UNREGISTERED:
            continue
        link = out / "images" / name
        assert link.is_symlink() and link.resolve() == paths[view].resolve()
    scene = ibmgpu.load_scene(out)
    np.testing.assert_array_equal(scene.images[0], truth["images"][0])


# ---- atomic writing --------------------------------------------------------------------------------------------


def test_existing_folder_is_refused_without_overwrite(tmp_path):
    reconstruction, paths, _ = build(tmp_path)
    out = tmp_path / "scene"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(InputError, match=r"scene: the folder exists; pass --overwrite"):
        write_scene(reconstruction, out, paths)
    assert os.listdir(out) == ["keep.txt"] and no_hidden_siblings(out)


def test_overwrite_replaces_the_folder_as_a_whole(tmp_path):
    reconstruction, paths, truth = build(tmp_path)
    out = tmp_path / "scene"
    (out / "sparse").mkdir(parents=True)
    (out / "stale.txt").write_text("old run")
    (out / "sparse" / "cameras.txt").write_text("old")
    write_scene(reconstruction, out, paths, overwrite=True)
    assert sorted(os.listdir(out)) == ["images", "sfm.json", "sparse"]
    assert len(ibmgpu.load_scene(out)) == 4
    assert no_hidden_siblings(out)


def test_a_failure_midway_leaves_no_folder(tmp_path, monkeypatch):
    reconstruction, paths, _ = build(tmp_path)

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(scene_folder, "save_points", full_disk)
    with pytest.raises(WriteError, match="No space left") as raised:
        write_scene(reconstruction, tmp_path / "scene", paths)
    assert raised.value.filename == str(tmp_path / "scene")
    assert not (tmp_path / "scene").exists() and no_hidden_siblings(tmp_path / "scene")


def test_an_interrupt_keeps_the_old_folder(tmp_path, monkeypatch):
    reconstruction, paths, _ = build(tmp_path)
    out = tmp_path / "scene"
    out.mkdir()
    (out / "keep.txt").write_text("previous result")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(scene_folder, "write_text", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_scene(reconstruction, out, paths, overwrite=True)
    assert os.listdir(out) == ["keep.txt"] and (out / "keep.txt").read_text() == "previous result"
    assert no_hidden_siblings(out)


def test_a_failed_rename_puts_the_old_folder_back(tmp_path, monkeypatch):
    out = tmp_path / "result"
    out.mkdir()
    (out / "keep.txt").write_text("previous result")
    real_rename = os.rename

    def rename(source, target):
        if str(source).endswith(".tmp"):  # the new folder's rename into place
            raise OSError(errno.EIO, "Input/output error")
        real_rename(source, target)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(WriteError, match="Input/output error"), atomic_folder(out, overwrite=True) as folder:
        (folder / "new.txt").write_text("new result")
    assert os.listdir(out) == ["keep.txt"] and no_hidden_siblings(out)


def test_output_folder_checks(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        check_output_folder(tmp_path / "missing" / "scene")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is a file"):
        check_output_folder(tmp_path / "file", overwrite=True)
    assert check_output_folder(tmp_path / "new") == tmp_path / "new"
    with atomic_folder(tmp_path / "new") as folder:
        assert folder.parent == tmp_path and folder.name.startswith(f".new.{os.getpid()}.")
        (folder / "a.txt").write_text("a")
    assert (tmp_path / "new" / "a.txt").read_text() == "a"
    assert oct(os.stat(tmp_path / "new").st_mode & 0o777) == oct(0o777 & ~_umask())


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_unwritable_parent_is_refused_before_work(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "access", lambda path, mode: False)  # as for a read-only folder (root ignores modes)
    with pytest.raises(InputError, match=r"folder .* is not writable"):
        check_output_folder(tmp_path / "scene")


# ---- bad reconstructions are refused before anything is written ------------------------------------------------


def test_observation_in_an_unregistered_image_is_refused(tmp_path):
    reconstruction, paths, _ = build(tmp_path)
    observations = reconstruction.observations
    observations.image[0] = UNREGISTERED
    observations.feature[0] = 0
    observations.pixel[0] = reconstruction.keypoints[UNREGISTERED][0]
    with pytest.raises(InputError, match="view004.png, which has no camera"):
        write_scene(reconstruction, tmp_path / "scene", paths)
    assert not (tmp_path / "scene").exists() and no_hidden_siblings(tmp_path / "scene")


def test_observation_off_its_keypoint_is_refused(tmp_path):
    reconstruction, paths, _ = build(tmp_path)
    reconstruction.observations.pixel[3] += 0.5
    with pytest.raises(InputError, match="from its keypoint"):
        write_scene(reconstruction, tmp_path / "scene", paths)


def test_image_of_another_size_is_refused(tmp_path):
    reconstruction, paths, _ = build(tmp_path)
    paths[1].write_bytes(cv2.imencode(".png", np.zeros((10, 10, 3), np.uint8))[1].tobytes())
    with pytest.raises(InputError, match=r"view001.png .* is 10x10 but its camera is 96x72"):
        write_scene(reconstruction, tmp_path / "scene", paths)


def test_inputs_inside_the_output_folder_are_refused(tmp_path):
    reconstruction, paths, _ = build(tmp_path)
    with pytest.raises(InputError, match="inside the output folder"):
        write_scene(reconstruction, tmp_path / "input", paths, overwrite=True)
    assert all(path.is_file() for path in paths)


def test_masks_go_into_the_scene_where_the_loader_finds_them(tmp_path):
    """Masks given as JPEG-named files of another format come back as the scene's masks (the renders' own
    silhouettes are the truth)."""
    synthetic = make_scene("sphere", n_views=5)
    reconstruction, paths, _ = build(tmp_path, images=synthetic.images)
    mask_folder = tmp_path / "user_masks"
    mask_folder.mkdir()
    mask_paths = []
    for path, mask in zip(paths, synthetic.masks, strict=True):
        target = mask_folder / (path.stem + ".bmp")
        target.write_bytes(cv2.imencode(".bmp", mask.astype(np.uint8) * 200)[1].tobytes())
        mask_paths.append(target)
    out = write_scene(reconstruction, tmp_path / "scene", paths, mask_paths=mask_paths)
    scene = ibmgpu.load_scene(out)
    assert scene.masks is not None
    for index, view in enumerate(v for v in range(5) if v != UNREGISTERED):
        np.testing.assert_array_equal(scene.masks[index], synthetic.masks[view])
