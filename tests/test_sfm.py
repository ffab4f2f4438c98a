"""Structure from motion end to end: synthetic tracks with known cameras (exact recovery up to a similarity without
noise, graceful with noise and 30 % outlier matches), bad input, and the real rings against their calibration."""

from __future__ import annotations

import numpy as np
import pytest

import ibmgpu
from ibmgpu.errors import InputError
from ibmgpu.pipelines import Execution
from ibmgpu.structure_from_motion.alignment import align_cameras
from ibmgpu.structure_from_motion.pipeline import reconstruct_from_matches
from ibmgpu.synthetic import ring_cameras

WIDTH, HEIGHT, FOCAL = 640, 480, 800.0


def synthetic_matches(rng, *, n_views=12, n_points=800, noise=0.0, outliers=0.0, distractors=200, reach=3, focal=FOCAL):
    """Ring cameras (``focal`` px) around random points in the unit ball; each image's keypoints are the projections
    of the points it sees (+ Gaussian ``noise`` px) and ``distractors`` random ones, shuffled; pairs up to ``reach``
    apart on the ring get the true correspondences plus ``outliers`` (share of the result) random ones."""
    cameras = ring_cameras(n_views, radius=4.0, width=WIDTH, height=HEIGHT, focal=focal, elevation_deg=20.0)
    points = rng.normal(size=(n_points, 3))
    points *= (rng.uniform(size=(n_points, 1)) ** (1 / 3)) / np.linalg.norm(points, axis=1, keepdims=True)
    keypoints, index = [], []
    for camera in cameras:
        pixels, depth = camera.project(points)
        seen = (depth > 0) & (pixels[:, 0] > 0) & (pixels[:, 0] < WIDTH - 1) & (pixels[:, 1] > 0)
        seen &= pixels[:, 1] < HEIGHT - 1
        measured = pixels[seen] + rng.normal(scale=noise, size=(seen.sum(), 2)) if noise else pixels[seen]
        extra = rng.uniform((0, 0), (WIDTH - 1, HEIGHT - 1), size=(distractors, 2))
        all_points = np.vstack([measured, extra])
        order = rng.permutation(len(all_points))
        keypoints.append(all_points[order])
        where = np.full(n_points, -1)
        where[np.flatnonzero(seen)] = np.argsort(order)[: seen.sum()]
        index.append(where)
    matches = {}
    for i in range(n_views):
        for step in range(1, reach + 1):
            j = (i + step) % n_views
            a, b = min(i, j), max(i, j)
            both = (index[a] >= 0) & (index[b] >= 0)
            true = np.stack([index[a][both], index[b][both]], axis=1)
            wrong = int(round(len(true) * outliers / (1 - outliers)))
            fake = np.stack([rng.integers(0, len(keypoints[a]), wrong), rng.integers(0, len(keypoints[b]), wrong)], 1)
            matches[a, b] = rng.permutation(np.vstack([true, fake]))
    return cameras, points, keypoints, matches


def test_noise_free_tracks_give_the_cameras_exactly_up_to_a_similarity(rng):
    cameras, _, keypoints, matches = synthetic_matches(rng)
    result = reconstruct_from_matches(keypoints, matches, [(WIDTH, HEIGHT)] * len(cameras), focal=FOCAL)
    assert len(result.registered) == len(cameras)
    alignment = align_cameras(result.cameras, cameras)
    assert alignment.max_rotation_error_deg < 1e-5
    assert alignment.max_center_error < 1e-6
    assert np.nanmax(result.reprojection_error) < 1e-4


def test_the_focal_length_is_found_from_the_prior(rng):
    """Without ``focal`` the prior is 1.2 x 640 = 768 px for a true 800: bundle adjustment finds it."""
    cameras, _, keypoints, matches = synthetic_matches(rng)
    result = reconstruct_from_matches(keypoints, matches, [(WIDTH, HEIGHT)] * len(cameras))
    assert "prior" in result.focal_source
    alignment = align_cameras(result.cameras, cameras)
    assert alignment.median_focal_error < 1e-4
    assert alignment.max_center_error < 1e-4


def test_a_pass_from_a_focal_prior_far_off_stops_once_its_focal_settles(rng):
    """A 1600 px lens against the 768 px prior: the first pass stops part way (its focal refined and settled), the
    next, from that focal, is the one complete pass, and it finds the cameras up to the 0.5 px noise."""
    cameras, _, keypoints, matches = synthetic_matches(rng, n_views=16, noise=0.5, focal=1600.0)
    lines: list[str] = []
    result = reconstruct_from_matches(
        keypoints, matches, [(WIDTH, HEIGHT)] * len(cameras), execution=Execution(log=lines.append)
    )
    passes = [line for line in lines if line.startswith("pass ")]
    assert len(passes) == 2 and "stopped at" in passes[0] and "16 images registered" in passes[1], passes
    alignment = align_cameras(result.cameras, cameras)
    assert alignment.median_focal_error < 0.005
    assert alignment.max_center_error < 0.005
    assert alignment.max_rotation_error_deg < 0.1


def test_a_self_calibrated_focal_starts_the_one_pass_that_is_needed(rng):
    """``focal="self"`` on views up to 90 degrees apart (a 1600 px lens, 0.5 px noise): the triplets' self-calibrated
    focal is within 1 % of the truth, so one pass registers every view, where the 768 px prior needs two (the peer,
    computed here); the final cameras as good."""
    cameras, _, keypoints, matches = synthetic_matches(rng, noise=0.5, focal=1600.0)
    sizes = [(WIDTH, HEIGHT)] * len(cameras)
    lines: list[str] = []
    result = reconstruct_from_matches(keypoints, matches, sizes, focal="self", execution=Execution(log=lines.append))
    assert result.focal_source.startswith("self-calibration of image triplets")
    assert abs(result.choices["focal_prior_px"][0] / 1600.0 - 1) < 0.01
    assert sum(line.startswith("pass ") for line in lines) == 1
    prior_lines: list[str] = []
    from_prior = reconstruct_from_matches(keypoints, matches, sizes, execution=Execution(log=prior_lines.append))
    assert sum(line.startswith("pass ") for line in prior_lines) == 2
    for found in (result, from_prior):
        assert len(found.registered) == len(cameras)
        assert align_cameras(found.cameras, cameras).median_focal_error < 0.005
    exif_lines: list[str] = []  # an EXIF focal wins over self-calibration
    with_exif = reconstruct_from_matches(
        keypoints, matches, sizes, focal="self", exif_focals=[1590.0] * len(cameras),
        execution=Execution(log=exif_lines.append),
    )  # fmt: skip
    assert with_exif.focal_source.startswith("exif")
    assert any("EXIF focal kept" in line for line in exif_lines)


def test_self_calibration_of_narrow_triplets_keeps_the_prior_and_says_why(rng):
    """36 views 10 degrees apart, pairs up to 20 degrees: the triplets' focals disagree (measured: quartiles
    404-1151 px for a true 1600), so the prior stays and bundle adjustment finds the focal as without ``self``."""
    cameras, _, keypoints, matches = synthetic_matches(rng, n_views=36, n_points=400, noise=1.0, focal=1600.0, reach=2)
    lines: list[str] = []
    result = reconstruct_from_matches(
        keypoints, matches, [(WIDTH, HEIGHT)] * len(cameras), focal="self", execution=Execution(log=lines.append)
    )
    said = [line for line in lines if "self-calibration" in line]
    assert len(said) == 1 and "the triplets disagree" in said[0] and "is kept" in said[0], said
    assert result.focal_source.startswith("prior")
    assert align_cameras(result.cameras, cameras).median_focal_error < 0.01


def test_noise_and_thirty_percent_outlier_matches_degrade_gracefully(rng):
    cameras, _, keypoints, matches = synthetic_matches(rng, noise=0.5, outliers=0.3)
    result = reconstruct_from_matches(keypoints, matches, [(WIDTH, HEIGHT)] * len(cameras))
    assert len(result.registered) == len(cameras)
    alignment = align_cameras(result.cameras, cameras)
    assert alignment.max_rotation_error_deg < 0.2
    assert alignment.median_center_error < 0.005
    assert alignment.median_focal_error < 0.01
    # the outliers are gone: the reprojection error is that of 0.5 px noise (mean |e| of a 2-D Gaussian: 0.63 px)
    assert np.nanmean(result.reprojection_error) < 0.8


def test_an_image_without_overlap_is_named_and_the_rest_reconstructed(rng):
    cameras, _, keypoints, matches = synthetic_matches(rng)
    stranger = len(cameras) - 1
    matches = {pair: found for pair, found in matches.items() if stranger not in pair}
    result = reconstruct_from_matches(keypoints, matches, [(WIDTH, HEIGHT)] * len(cameras), focal=FOCAL)
    assert result.cameras[stranger] is None
    assert "no verified matches" in result.unregistered[result.names[stranger]]
    assert len(result.registered) == len(cameras) - 1


def test_an_image_without_features_is_named(rng):
    cameras, _, keypoints, matches = synthetic_matches(rng)
    keypoints[0] = keypoints[0][:10]
    matches = {pair: found[(found[:, 0] < 10) if pair[0] == 0 else slice(None)] for pair, found in matches.items()}
    result = reconstruct_from_matches(keypoints, matches, [(WIDTH, HEIGHT)] * len(cameras), focal=FOCAL)
    assert "only 10 features" in result.unregistered[result.names[0]]
    assert len(result.registered) == len(cameras) - 1


def test_a_copied_image_is_left_out_and_the_rest_reconstructed_as_without_it(shared_data):
    """A photo in the folder twice (temple views 4-11 and a copy of the fourth of them): the copy is named (the same
    pixels as its original) and takes no part; the other images give the cameras the folder without the copy gives
    (computed here; the copy still counts in the choice of SIFT's contrast threshold, so within 0.1 degree)."""
    from ibmgpu.io.images import read_rgb

    images = [read_rgb(path) for path in sorted((shared_data / "templeSparseRing").glob("*.png"))[4:12]]
    lines = []
    alone = ibmgpu.sfm(images, focal=1520.0)
    doubled = ibmgpu.sfm([*images, images[3].copy()], focal=1520.0, execution=Execution(log=lines.append))
    assert doubled.unregistered["image0008.png"] == "the same pixels as image0003.png (a copy: no parallax)"
    assert any("image0008.png is left out" in line for line in lines) and doubled.cameras[8] is None
    assert [c is None for c in doubled.cameras[:8]] == [c is None for c in alone.cameras]
    both = [v for v in range(8) if alone.cameras[v] is not None]
    assert len(both) >= 4
    agreement = align_cameras([doubled.cameras[v] for v in both], [alone.cameras[v] for v in both]).summary()
    print(agreement)
    assert agreement["max_rotation_error_deg"] < 0.1 and agreement["max_center_error"] < 0.005


def test_images_without_features_are_named_in_the_error():
    """Flat images (no corner for SIFT): the error says how many images can take part and names each with its
    feature count, not "no overlap"."""
    flat = [np.full((120, 160, 3), level, np.uint8) for level in (30, 90, 160)]
    with pytest.raises(InputError, match=r"0 of 3 images can take part .* image0000.png \(0\), image0001.png \(0\)"):
        ibmgpu.sfm(flat)


def test_no_overlap_at_all_is_an_error(rng):
    _, _, keypoints, _ = synthetic_matches(rng, n_views=3)
    with pytest.raises(InputError, match="no two images overlap"):
        reconstruct_from_matches(keypoints, {}, [(WIDTH, HEIGHT)] * 3)


def test_fewer_than_two_images_is_an_error():
    with pytest.raises(InputError, match="at least 2 images"):
        ibmgpu.sfm([np.zeros((48, 64, 3), np.uint8)])
    with pytest.raises(InputError, match="at least 2 images"):
        reconstruct_from_matches([np.zeros((5, 2))], {}, [(64, 48)])


# ---- real data: templeSparseRing through the sfm verb, then a hull on the scene it writes ---------------------------


@pytest.fixture(scope="module")
def temple_sfm(tmp_path_factory, shared_data):
    """``ibmgpu sfm --densify`` on the 16 temple photos (their folder holds other files too: a folder of links to
    them)."""
    from ibmgpu.cli import main

    photos = tmp_path_factory.mktemp("temple_photos")
    for image in sorted((shared_data / "templeSparseRing").glob("*.png")):
        (photos / image.name).symlink_to(image)
    out = tmp_path_factory.mktemp("temple_sfm") / "scene"
    assert main(["sfm", str(photos), "--out", str(out), "--densify", "--quiet"]) == 0
    return out, ibmgpu.load_scene(shared_data / "templeSparseRing")


def test_sfm_registers_every_temple_view_next_to_the_calibration(temple_sfm):
    """The given calibration is the truth; pycolmap 4.2.1 with defaults registers 13 of 16 here (issue 14)."""
    out, given = temple_sfm
    scene = ibmgpu.load_scene(out)
    assert sorted(scene.names) == sorted(given.names)
    by_name = dict(zip(scene.names, scene.cameras, strict=True))
    alignment = align_cameras([by_name[name] for name in given.names], given.cameras)
    summary = alignment.summary()
    print("temple sfm against the calibration:", summary)
    assert alignment.median_center_error < 0.01  # share of the ring radius
    assert alignment.median_rotation_error_deg < 1.5
    assert alignment.median_focal_error < 0.06
    assert (out / "sparse" / "points.ply").is_file() and (out / "sfm.json").is_file()


def test_densified_temple_points_lie_on_the_calibrated_hull(temple_sfm):
    """Truth: the hull of the given calibration (128^3). The quasi-dense points, mapped by the camera alignment,
    lie within 2 voxels of it as the sparse ones do (measured 0.959 and 0.970; 135k points from 3.8k); no pair is
    one the calibration shows cannot work: views 0 and 10 share a pose (no parallax), 2 and 13 are rolled by 178
    degrees (square windows do not correlate)."""
    import json

    import trimesh
    from scipy.ndimage import binary_dilation

    from ibmgpu.pipelines import scene_hull
    from ibmgpu.silhouettes import SilhouetteOptions

    out, given = temple_sfm
    choices = json.loads((out / "sfm.json").read_text())["choices"]["densify"]
    scene = ibmgpu.load_scene(out)
    by_name = dict(zip(scene.names, scene.cameras, strict=True))
    alignment = align_cameras([by_name[name] for name in given.names], given.cameras)
    for first, second in choices["pairs"]:
        a, b = (given.cameras[given.names.index(name)] for name in (first, second))
        turn = np.degrees(np.arccos(np.clip((np.trace(b.R @ a.R.T) - 1) / 2, -1, 1)))
        assert np.linalg.norm(a.center - b.center) > 0.05 * alignment.ring_radius and turn < 35, (first, second)
    points = alignment.to_reference(np.asarray(trimesh.load(out / "sparse" / "points.ply").vertices))
    assert len(points) > 20 * (len(points) - choices["kept"])
    hull = scene_hull(given, resolution=128, silhouettes=SilhouetteOptions()).volume
    index = hull.grid.world_to_index(points)
    inside = np.all((index >= 0) & (index < hull.grid.shape), axis=1)
    near = np.zeros(len(index), bool)
    near[inside] = binary_dilation(hull.occupancy, iterations=2)[tuple(index[inside].T)]
    print(
        f"temple: {len(points)} points ({choices['kept']} quasi-dense), within 2 voxels of the hull {near.mean():.3f}"
    )
    assert near.mean() > 0.92


def test_hull_on_the_sfm_scene_agrees_with_the_calibrated_hull(temple_sfm):
    """The issue's check: the hull from the SfM cameras, mapped back by the alignment, against the hull from the
    given cameras (IoU >= 0.9 at 96^3). The SfM cameras are moved into the calibration's frame by the alignment and
    carve the calibrated hull's grid (no resampling of one grid onto a rotated one)."""
    from ibmgpu.pipelines import scene_hull
    from ibmgpu.silhouettes import SilhouetteOptions

    out, given = temple_sfm
    scene = ibmgpu.load_scene(out)
    order = [scene.names.index(name) for name in given.names]
    ours = scene_hull(scene, resolution=96, silhouettes=SilhouetteOptions())
    truth = scene_hull(given, resolution=96, silhouettes=SilhouetteOptions(), views=list(range(len(given))))
    alignment = align_cameras([scene.cameras[i] for i in order], given.cameras)
    mapped = ibmgpu.visual_hull(alignment.aligned, [ours.masks[i] for i in order], truth.volume.grid)
    a, b = mapped.occupancy, truth.volume.occupancy
    iou = (a & b).sum() / (a | b).sum()
    print(f"hull IoU {iou:.3f} ({a.sum()} / {b.sum()} voxels)")
    assert iou >= 0.9


def test_the_sfm_verb_refuses_bad_input_before_any_work(tmp_path, capsys):
    from ibmgpu.cli import main

    photos = tmp_path / "photos"
    photos.mkdir()
    for index in range(2):
        (photos / f"p{index}.png").write_bytes(b"")  # never read: each refusal comes first
    out = tmp_path / "scene"
    masks = out / "masks"
    masks.mkdir(parents=True)
    assert main(["sfm", str(photos), "--masks", str(masks), "--out", str(out), "--overwrite"]) == 2
    assert "holds the masks" in capsys.readouterr().err
    assert masks.is_dir()  # the user's masks are still there
    assert main(["sfm", str(photos), "--out", str(tmp_path / "new"), "--max-error", "-1"]) == 2
    assert "max_error" in capsys.readouterr().err
    assert main(["sfm", str(photos), "--out", str(tmp_path / "new"), "--focal", "1e30"]) == 2
    assert "--focal" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: neither a number nor "self"
        main(["sfm", str(photos), "--out", str(tmp_path / "new"), "--focal", "selfish"])
    assert "--focal" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()


def truth_models(rng):
    """A mapper over noise-free synthetic tracks, and ``model_of(views, similarity=None)``: a model of those views
    built from the truth (optionally in a frame moved by ``similarity``); the cameras."""
    from ibmgpu.geometry import fundamental_from_projections
    from ibmgpu.structure_from_motion.incremental import Incremental, IncrementalOptions, axis_angle
    from ibmgpu.structure_from_motion.tracks import VerifiedPair, build_tracks

    cameras, points, keypoints, matches = synthetic_matches(rng, distractors=0)
    pairs = [
        VerifiedPair(i, j, found, fundamental_from_projections(cameras[i].P, cameras[j].P))
        for (i, j), found in matches.items()
    ]
    tracks = build_tracks(pairs, [len(k) for k in keypoints])
    intrinsics = np.array([[FOCAL, (WIDTH - 1) / 2, (HEIGHT - 1) / 2, 0.0, 0.0]])
    mapper = Incremental(
        list(keypoints), tracks, pairs, intrinsics, np.zeros(len(cameras), np.int64), IncrementalOptions(),
        adjust=lambda *_, **__: None, log=lambda _: None,
    )  # fmt: skip
    truth = np.zeros((tracks.count, 3))  # each track's true point: the one its keypoints are projections of
    for view, camera in enumerate(cameras):
        pixels, _ = camera.project(points)
        rows = np.flatnonzero(tracks.image == view)
        nearest = np.argmin(np.linalg.norm(pixels[None] - mapper.pixels[rows][:, None], axis=2), axis=1)
        truth[tracks.track[rows]] = points[nearest]

    def model_of(views, similarity=None):
        model = mapper.new_model()
        for view in views:
            R, t = cameras[view].R, cameras[view].t
            if similarity is not None:  # the camera in the moved frame: X' = s Q X + c
                Q, c = similarity.rotation, similarity.translation
                R, t = R @ Q.T, similarity.scale * t - R @ Q.T @ c
            model.poses[view] = np.concatenate([axis_angle(R), t])
        model.registered[list(views)] = True
        model.order = list(views)
        model.triangulated = np.bincount(tracks.track[model.registered[tracks.image]], minlength=tracks.count) >= 2
        model.points = truth.copy() if similarity is None else similarity.apply(truth)
        return model

    return cameras, mapper, model_of


def cameras_of(mapper, model, n_views):
    from ibmgpu.structure_from_motion.pipeline import _result

    sizes, tracks = [(WIDTH, HEIGHT)] * n_views, mapper.tracks
    colors = [np.zeros((len(k), 3), np.uint8) for k in mapper.keypoints]
    names = [f"{v}" for v in range(n_views)]
    return _result(names, sizes, mapper.keypoints, colors, tracks, mapper.pixels, model, {}, "", {}).cameras


@pytest.mark.parametrize("shared_points", [True, False])
def test_two_partial_models_merge_into_the_true_cameras(rng, shared_points):
    """Two models of overlapping halves of a ring, the second in a frame moved by a random similarity, merge into
    the true cameras (the merge alone: both models are built from the truth): by their shared points, or, when they
    share none, by an image both registered."""
    from ibmgpu.structure_from_motion.alignment import Similarity

    cameras, mapper, model_of = truth_models(rng)
    first = model_of(range(0, 8))
    second = model_of(range(5, 12), Similarity(2.5, random_rotation(rng), rng.normal(size=3)))
    if not shared_points:  # the models keep disjoint halves of the points
        half = rng.random(mapper.tracks.count) < 0.5
        first.triangulated &= half
        second.triangulated &= ~half
    merged = mapper.merge(first, second)
    assert merged is not None and merged.registered.all()
    alignment = align_cameras(cameras_of(mapper, merged, len(cameras)), cameras)
    # shared points give the similarity exactly; one shared camera gives its scale from the median depths of
    # different points of the same ball (its two halves), so the second half's cameras move by that ratio's error
    # and the similarity fitted to all centres tilts a little
    assert alignment.max_center_error < (1e-9 if shared_points else 0.02)
    assert alignment.max_rotation_error_deg < (1e-7 if shared_points else 0.2)


def test_an_image_with_too_few_points_for_pnp_registers_from_its_pair(rng):
    """Image 6 sees only 6 triangulated points (PnP needs 12): its verified pair with image 5 gives the pose."""
    cameras, mapper, model_of = truth_models(rng)
    model = model_of(range(0, 6))
    tracks = mapper.tracks
    seen_by_6 = np.unique(tracks.track[(tracks.image == 6) & model.triangulated[tracks.track]])
    model.triangulated[seen_by_6[6:]] = False
    assert not mapper.register_by_pnp(model, 6)
    assert mapper.register(model, 6)
    alignment = align_cameras(cameras_of(mapper, model, len(cameras))[:7], cameras[:7])
    assert alignment.max_center_error < 1e-6 and alignment.max_rotation_error_deg < 1e-5


def random_rotation(rng) -> np.ndarray:
    """A random rotation matrix."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_the_focal_length_comes_from_exif(tmp_path):
    """FocalLengthIn35mmFilm (36 mm across the long side) and FocalLength with the focal-plane resolution, written
    by Pillow, read back as pixels."""
    from PIL import Image

    from ibmgpu.structure_from_motion.features import exif_focal_pixels

    photo = Image.fromarray(np.zeros((300, 400, 3), np.uint8))
    film = Image.Exif()
    film.get_ifd(0x8769)[0xA405] = 28  # 28 mm equivalent
    photo.save(tmp_path / "film.jpg", exif=film)
    assert exif_focal_pixels(tmp_path / "film.jpg", 400, 300) == pytest.approx(28 / 36 * 400)
    sensor = Image.Exif()
    sensor.get_ifd(0x8769).update({0x920A: 5.0, 0xA20E: 800.0, 0xA210: 3})  # 5 mm, 800 pixels per cm
    photo.save(tmp_path / "sensor.jpg", exif=sensor)
    assert exif_focal_pixels(tmp_path / "sensor.jpg", 400, 300) == pytest.approx(5.0 * 800.0 / 10.0)
    photo.save(tmp_path / "none.jpg")
    assert exif_focal_pixels(tmp_path / "none.jpg", 400, 300) is None


@pytest.mark.parametrize(
    "name, centre_share",
    [
        ("dinoSparseRing", 0.02),  # matte, low texture: 4 weak links of 23-31 matches (pycolmap 4.2.1: 3 of 16)
        ("oxford_dinosaur", 0.01),  # its P's K has skew -78.6 and fy / fx 0.71: only the centres are a truth
    ],
)
def test_sfm_registers_every_view_of_the_other_rings(shared_data, name, centre_share):
    given = ibmgpu.load_scene(shared_data / name)
    result = ibmgpu.sfm([shared_data / name / image for image in given.names])
    assert len(result.registered) == len(given)
    alignment = align_cameras(result.cameras, given.cameras)
    print(name, alignment.summary())
    assert alignment.median_center_error < centre_share


def test_a_short_baseline_pair_seeds_with_a_relaxed_angle(rng):
    """Two views 2 degrees apart (a stereo pair): below the 3 degree median angle the seed asks first, so the
    relaxed round takes it; the pair is exact up to a similarity."""
    cameras, _, keypoints, matches = synthetic_matches(rng, n_views=180, reach=1)
    log = []
    result = reconstruct_from_matches(
        keypoints[:2], {(0, 1): matches[0, 1]}, [(WIDTH, HEIGHT)] * 2, focal=FOCAL,
        execution=ibmgpu.pipelines.Execution(log=log.append),
    )  # fmt: skip
    assert len(result.registered) == 2
    assert any("relaxed" in line for line in log)
    # two cameras: the similarity of their centres leaves the rotation about the baseline; the relative pose is exact
    R = result.cameras[1].R @ result.cameras[0].R.T
    truth = cameras[1].R @ cameras[0].R.T
    assert np.degrees(np.arccos(np.clip((np.trace(R.T @ truth) - 1) / 2, -1, 1))) < 1e-4


def small_pair(rng, inliers: int, outliers: int, noise: float = 0.1):
    """Pixels (x1, x2) of a pair of ring cameras two steps apart: ``inliers`` projections of random points in the unit
    ball (+ Gaussian ``noise`` px) and ``outliers`` random pixels, shuffled; matches are (k, k), the true ones first
    in ``truth``."""
    cameras = ring_cameras(12, radius=4.0, width=WIDTH, height=HEIGHT, focal=FOCAL, elevation_deg=20.0)[:3:2]
    points = rng.normal(size=(inliers, 3)) * 0.5
    x1, x2 = (c.project(points)[0] + rng.normal(scale=noise, size=(inliers, 2)) for c in cameras)
    wrong = [rng.uniform((0, 0), (WIDTH - 1, HEIGHT - 1), size=(outliers, 2)) for _ in range(2)]
    order = rng.permutation(inliers + outliers)
    x1, x2 = np.vstack([x1, wrong[0]])[order], np.vstack([x2, wrong[1]])[order]
    truth = np.argsort(order)[:inliers]
    return x1, x2, np.stack([np.arange(len(x1))] * 2, axis=1), truth


def test_draws_to_reject_is_the_chance_of_an_all_inlier_sample():
    """The draws after which a pair of 22 matches without a consensus of 15 is rejected: with 15 inliers, a random
    8-subset is all inliers with the share counted here by sampling, and shows them with GOOD_SAMPLE_SHARE; the miss
    probability after the draws is under 1 - confidence, and one draw fewer would not be."""
    from ibmgpu.structure_from_motion.tracks import GOOD_SAMPLE_SHARE, REJECT_CONFIDENCE, draws_to_reject

    rng = np.random.default_rng(5)
    samples = np.argsort(rng.random((400_000, 22)), axis=1)[:, :8]
    share = GOOD_SAMPLE_SHARE * np.mean(np.all(samples < 15, axis=1))  # C(15, 8) / C(22, 8) = 0.0201
    draws = draws_to_reject(22, 15)
    assert (1 - share * 1.03) ** draws < 1 - REJECT_CONFIDENCE < (1 - share * 0.97) ** (draws - 1)
    assert draws_to_reject(15, 15) == 1 and draws_to_reject(60, 15) > 10_000


def test_a_small_pair_without_geometry_is_rejected_early_and_one_with_it_kept(rng, monkeypatch):
    """Pairs of 20 matches: random ones are rejected after draws_to_reject(20, 15) RANSAC draws (not the 2000 of a
    larger pair); ones with exactly 15 true matches among them (0.1 px of noise: all of them within the 1.5 px
    threshold of the true geometry) are verified in each of 20 seeds (the rule misses one with probability 1e-3) and
    keep their true matches."""
    from ibmgpu.structure_from_motion import tracks

    drawn = []

    def counted(*args, **kwargs):
        fit = ransac(*args, **kwargs)
        drawn.append(fit.iterations)
        return fit

    ransac = tracks.ransac
    monkeypatch.setattr(tracks, "ransac", counted)
    for _ in range(20):
        x1, x2, matches, truth = small_pair(rng, inliers=15, outliers=5)
        pair = tracks.verify_pair(0, 1, x1, x2, matches, threshold=1.5, min_inliers=15, backend="numpy")
        assert pair is not None and set(truth) <= set(pair.matches[:, 0])
    drawn.clear()
    for _ in range(5):
        x1, x2, matches, _ = small_pair(rng, inliers=0, outliers=20)
        assert tracks.verify_pair(0, 1, x1, x2, matches, threshold=1.5, min_inliers=15, backend="numpy") is None
    assert drawn == [tracks.draws_to_reject(20, 15)] * 5 and drawn[0] < tracks.SEARCH_DRAWS
