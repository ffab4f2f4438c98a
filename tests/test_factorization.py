"""Tomasi-Kanade factorization: exact on noise-free affine tracks, graceful with noise, bad input refused."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ibmgpu.errors import InputError
from ibmgpu.structure_from_motion.alignment import rotation_angle_deg, similarity_transform
from ibmgpu.structure_from_motion.bundle import INTRINSIC_NAMES, BundleProblem, Fixed, bundle_adjust
from ibmgpu.structure_from_motion.factorization import (
    Factorization,
    affine_cameras_from,
    factorization,
    reproject,
)

REFLECTION = np.diag([1.0, 1.0, -1.0])
EXACT = 1e-9  # float64 SVD and Cholesky of well-conditioned tracks (|pixels| < ~200): seen ~1e-14


def affine_tracks(rng, n_frames, n_points, *, model, rotations=None):
    """Noise-free tracks ``x = s_f R_f[:2] X + t_f``; returns tracks (F, P, 2), points (P, 3), rotations, scales."""
    points = rng.normal(scale=20.0, size=(n_points, 3))
    if rotations is None:
        rotations = Rotation.random(n_frames, random_state=int(rng.integers(1 << 30))).as_matrix()
    scales = np.ones(n_frames) if model == "orthographic" else rng.uniform(0.5, 2.0, n_frames)
    translations = rng.uniform(-200.0, 200.0, (n_frames, 2))
    tracks = np.einsum("f,fij,pj->fpi", scales, rotations[:, :2], points) + translations[:, None, :]
    return tracks, points, rotations, scales


def matching_twin(result: Factorization, truth: np.ndarray) -> Factorization:
    """Whichever of the result and its Necker twin has the shape nearer ``truth``."""
    twin = result.reflected()
    return min(result, twin, key=lambda r: np.abs(r.shape - truth).max())


@pytest.mark.parametrize("model", ["orthographic", "weak_perspective"])
@pytest.mark.parametrize("seed", range(5))
def test_noise_free_tracks_are_recovered_exactly(model, seed):
    rng = np.random.default_rng(seed)
    tracks, points, rotations, scales = affine_tracks(rng, 7, 25, model=model)
    result = factorization(tracks, model=model)

    # frame 0 is the identity camera with scale 1: the true shape seen from frame 0, centred
    truth = scales[0] * (points - points.mean(axis=0)) @ rotations[0].T
    twin = matching_twin(result, truth)
    np.testing.assert_allclose(twin.shape, truth, atol=EXACT * 100)  # |shape| ~ 40 pixels
    np.testing.assert_allclose(twin.rotations, rotations @ rotations[0].T, atol=EXACT)
    np.testing.assert_allclose(twin.scales, scales / scales[0], atol=EXACT)
    np.testing.assert_allclose(twin.translations, tracks.mean(axis=1), atol=EXACT)
    np.testing.assert_allclose(result.rotations[0], np.eye(3), atol=EXACT)
    np.testing.assert_allclose(np.linalg.det(result.rotations), 1.0, atol=EXACT)
    assert result.residual_rms < EXACT and result.reprojection_rms < EXACT
    assert result.singular_values[3] < EXACT * result.singular_values[0]  # the rank-3 gap
    np.testing.assert_allclose(result.reproject(), tracks, atol=EXACT * 100)
    np.testing.assert_allclose(result.reflected().reproject(), tracks, atol=EXACT * 100)  # the twin sees the same
    assert result.warnings == ()
    np.testing.assert_array_equal(result.frames, np.arange(7))
    np.testing.assert_array_equal(result.points, np.arange(25))


def test_shape_matches_the_truth_by_an_independent_rotation_fit():
    """The peer: scipy's Kabsch (Rotation.align_vectors) rotates the true shape onto ours with no residual."""
    rng = np.random.default_rng(11)
    tracks, points, _, _ = affine_tracks(rng, 6, 40, model="orthographic")
    result = factorization(tracks)
    centred = points - points.mean(axis=0)
    residuals = []
    for candidate in (result, result.reflected()):
        # the residual measured here: scipy's rssd is sqrt of a difference of sums, ~sqrt(eps) |shape| at best
        rotation, _ = Rotation.align_vectors(candidate.shape, centred)
        residuals.append(np.linalg.norm(rotation.apply(centred) - candidate.shape))
    assert min(residuals) < 1e-9 * np.sqrt(np.sum(centred**2))
    assert max(residuals) > 1.0  # the other twin is a genuine mirror image, not the same shape


def test_affine_cameras_and_reproject_agree_with_the_model():
    rng = np.random.default_rng(3)
    tracks, _, _, _ = affine_tracks(rng, 5, 12, model="weak_perspective")
    result = factorization(tracks, model="weak_perspective")
    cameras = result.affine_cameras
    assert cameras.shape == (5, 2, 4)
    np.testing.assert_allclose(cameras, affine_cameras_from(result.rotations, result.scales, result.translations))
    homogeneous = np.hstack([result.shape, np.ones((12, 1))])
    np.testing.assert_allclose(reproject(cameras, result.shape), np.einsum("fij,pj->fpi", cameras, homogeneous))
    np.testing.assert_allclose(result.reproject(result.shape[:3]), tracks[:, :3], atol=1e-7)
    with pytest.raises(InputError, match="must agree"):
        affine_cameras_from(result.rotations, result.scales[:2], result.translations)


def test_rotation_about_one_axis_is_enough():
    """A turntable (rotations about the vertical axis only, 3 or more distinct directions) fixes the shape."""
    rng = np.random.default_rng(5)
    rotations = Rotation.from_euler("y", np.linspace(0.0, 1.2, 6)[:, None]).as_matrix()
    tracks, points, _, _ = affine_tracks(rng, 6, 20, model="orthographic", rotations=rotations)
    truth = points - points.mean(axis=0)
    np.testing.assert_allclose(matching_twin(factorization(tracks), truth).shape, truth, atol=1e-7)


@pytest.mark.parametrize("model", ["orthographic", "weak_perspective"])
def test_noise_gives_a_residual_at_the_noise_level(model):
    rng = np.random.default_rng(7)
    n_frames, n_points, noise = 20, 60, 0.5
    tracks, points, rotations, scales = affine_tracks(rng, n_frames, n_points, model=model)
    result = factorization(tracks + rng.normal(scale=noise, size=tracks.shape), model=model)
    # isotropic noise of sigma per coordinate: the rank-3 fit leaves 2F (P - 1) - 3 (2F + P - 4) degrees of freedom
    # of the F P squared 2-D distances, so the expected RMS is sigma sqrt(that / (F P))
    leftover = 2 * n_frames * (n_points - 1) - 3 * (2 * n_frames + n_points - 4)
    expected = noise * np.sqrt(leftover / (n_frames * n_points))
    assert 0.9 * expected < result.residual_rms < 1.1 * expected
    assert result.residual_rms <= result.reprojection_rms < 1.1 * result.residual_rms
    truth = scales[0] * (points - points.mean(axis=0)) @ rotations[0].T
    twin = matching_twin(result, truth)
    # the shape (spread ~20 px) is averaged over 20 frames: within a few noise levels; each rotation is fitted to 60
    # points (~0.5 / (20 sqrt(60)) rad ~ 0.2 degree per axis) relative to frame 0's, itself noisy: seen up to 1.05
    assert np.sqrt(np.mean(np.sum((twin.shape - truth) ** 2, axis=1))) < 3 * noise
    angles = Rotation.from_matrix(np.swapaxes(twin.rotations, 1, 2) @ rotations @ rotations[0].T).magnitude()
    assert np.degrees(angles).max() < 2.0
    assert result.warnings == ()


def test_missing_entries_are_refused_by_default():
    rng = np.random.default_rng(1)
    tracks, _, _, _ = affine_tracks(rng, 5, 10, model="orthographic")
    tracks[2, 4, 1] = np.nan
    with pytest.raises(InputError, match="every point must be seen in every frame.*frames \\[2\\].*complete_block"):
        factorization(tracks)


def test_missing_entries_factorize_the_complete_block():
    rng = np.random.default_rng(2)
    tracks, points, rotations, _ = affine_tracks(rng, 8, 30, model="orthographic")
    tracks[[1, 3, 5], [4, 9, 20]] = np.nan  # three points lose one frame each
    tracks[6, :, :] = np.where(rng.random((30, 1)) < 0.5, np.nan, tracks[6])  # frame 6 loses about half its points
    result = factorization(tracks, missing="complete_block")
    assert 6 not in result.frames and len(result.frames) == 7
    assert not {4, 9, 20} & set(result.points.tolist()) and len(result.points) == 27
    assert len(result.warnings) == 1 and "7 frames x 27 points (of 8 x 30)" in result.warnings[0]
    kept = points[result.points]
    truth = (kept - kept.mean(axis=0)) @ rotations[0].T
    np.testing.assert_allclose(matching_twin(result, truth).shape, truth, atol=1e-7)
    np.testing.assert_allclose(result.reproject(), tracks[np.ix_(result.frames, result.points)], atol=1e-7)


def test_missing_entries_that_leave_too_small_a_block_are_refused():
    rng = np.random.default_rng(4)
    tracks, _, _, _ = affine_tracks(rng, 4, 6, model="orthographic")
    tracks[np.arange(4), np.arange(4)] = np.nan  # every frame misses a different point
    tracks[0, 5] = tracks[1, 4] = np.nan
    with pytest.raises(InputError, match="at least 3 frames and 4 points.*largest complete block"):
        factorization(tracks, missing="complete_block")


@pytest.mark.parametrize(
    ("tracks", "message"),
    [
        (np.zeros((2, 10, 2)), "at least 3 frames and 4 points seen in all of them, got 2 frames"),
        (np.zeros((5, 3, 2)), "at least 3 frames and 4 points seen in all of them, got 5 frames and 3 points"),
        (np.zeros((5, 10, 3)), r"shape \(F, P, 2\)"),
        (np.zeros((10, 2)), r"shape \(F, P, 2\)"),
        (np.full((5, 10, 2), "1"), "pixel coordinates \\(numbers\\)"),
        ([[[1.0, 2.0]], [[1.0]]], "not an array"),
    ],
)
def test_bad_tracks_are_refused(tracks, message):
    with pytest.raises(InputError, match=message):
        factorization(tracks)


def test_infinite_tracks_are_refused():
    tracks = affine_tracks(np.random.default_rng(0), 4, 8, model="orthographic")[0]
    tracks[1, 2, 0] = np.inf
    with pytest.raises(InputError, match="infinity \\(frame 1, point 2\\)"):
        factorization(tracks)


def test_coplanar_points_or_no_motion_are_refused():
    rng = np.random.default_rng(6)
    tracks, points, rotations, _ = affine_tracks(rng, 5, 12, model="orthographic")
    planar = points * np.array([1.0, 1.0, 0.0])
    planar_tracks = np.einsum("fij,pj->fpi", rotations[:, :2], planar)
    with pytest.raises(InputError, match="rank < 3.*coplanar"):
        factorization(planar_tracks)
    with pytest.raises(InputError, match="rank < 3"):
        factorization(np.repeat(tracks[:1], 5, axis=0))  # one view repeated: no motion


def test_fewer_than_three_viewing_directions_are_refused():
    """Three frames of which two are the same view: the depth scale is undetermined (two-view ambiguity)."""
    rng = np.random.default_rng(8)
    rotations = Rotation.random(2, random_state=8).as_matrix()[[0, 1, 1]]
    tracks, _, _, _ = affine_tracks(rng, 3, 10, model="orthographic", rotations=rotations)
    with pytest.raises(InputError, match="fewer than three distinct viewing directions"):
        factorization(tracks)


def test_options_are_checked():
    tracks = affine_tracks(np.random.default_rng(0), 4, 8, model="orthographic")[0]
    with pytest.raises(InputError, match="model must be one of orthographic, weak_perspective"):
        factorization(tracks, model="perspective")
    with pytest.raises(InputError, match="missing must be one of refuse, complete_block"):
        factorization(tracks, missing="ignore")


# ---- perspective initialisation ---------------------------------------------------------------------------------

FOCAL, IMAGE_SIZE, NOISE = 800.0, (1000, 800), 0.3
CENTRE = (np.array(IMAGE_SIZE) - 1.0) / 2.0
ALL_INTRINSICS_FIXED = Fixed(intrinsics=INTRINSIC_NAMES)


def look_at(centre: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at ``centre`` looking at the origin, image y along world -y."""
    z = -centre / np.linalg.norm(centre)
    x = np.cross([0.0, -1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def perspective_sequence(seed, distance, *, n_frames=10, n_points=100, arc_deg=40.0, jitter_deg=3.0):
    """A 1 x 1 x 1 cube of random points seen by a pinhole camera (f = 800 px, principal point at the image centre)
    moving over an arc at ``distance`` from the cube's centre (rising 25 degrees on the way), each camera turned by
    a random ~``jitter_deg`` so the object is off-centre; all points seen in all frames, 0.3 px noise.

    Returns tracks (F, P, 2), points (P, 3), rotations (F, 3, 3), translations (F, 3)."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.5, 0.5, (n_points, 3))
    azimuths = np.radians(np.linspace(-arc_deg / 2, arc_deg / 2, n_frames))
    elevations = np.radians(np.linspace(-10.0, 15.0, n_frames))
    centres = distance * np.stack(
        [np.sin(azimuths) * np.cos(elevations), -np.sin(elevations), -np.cos(azimuths) * np.cos(elevations)], axis=1
    )
    jitter = Rotation.from_rotvec(rng.normal(scale=np.radians(jitter_deg), size=(n_frames, 3))).as_matrix()
    rotations = jitter @ np.array([look_at(c) for c in centres])
    translations = -np.einsum("fij,fj->fi", rotations, centres)
    camera_points = np.einsum("fij,pj->fpi", rotations, points) + translations[:, None]
    assert camera_points[..., 2].min() > 0
    pixels = FOCAL * camera_points[..., :2] / camera_points[..., 2:] + CENTRE
    return pixels + rng.normal(scale=NOISE, size=pixels.shape), points, rotations, translations


def rotation_errors_deg(poses: np.ndarray, points: np.ndarray, true_rotations, true_points) -> np.ndarray:
    """(F,) angle between each estimated and true rotation once the estimate is moved into the true frame by the
    similarity fitted to the points (100 points fix it far better than 10 camera centres would)."""
    similarity = similarity_transform(points, true_points)
    estimated = Rotation.from_rotvec(poses[:, :3]).as_matrix() @ similarity.rotation.T
    return rotation_angle_deg(np.swapaxes(true_rotations, 1, 2) @ estimated)


def adjust(problem: BundleProblem):
    return bundle_adjust(problem, loss="squared", fix=ALL_INTRINSICS_FIXED)


def initialise(tracks, **options):
    return factorization(tracks, model="weak_perspective").perspective_initialisation(
        tracks, FOCAL, image_size=IMAGE_SIZE, **options
    )


@pytest.mark.parametrize(
    ("distance", "initial_deg", "adjusted_max_deg", "adjusted_median_deg"),
    [
        # 10 object sizes away the object spans ~80 px: perspective is weak, and 0.3 px of noise leaves the
        # rotations' out-of-plane part loose: the optimum itself (adjusting from the *true* cameras) is 0.24-0.36
        # degree from the truth in the worst frame, 0.11-0.23 in the median one (seeds 0-5), hence 0.5 and 0.3;
        # initialisation seen 0.4-0.8 degrees
        (10.0, 3.0, 0.5, 0.3),
        # 3 object sizes away (the nearest point at 2.1): strong perspective; initialisation seen 0.9-1.6 degrees,
        # the adjustment 0.07-0.10 degree (worst frame) from the truth
        (3.0, 3.0, 0.2, 0.1),
    ],
)
@pytest.mark.parametrize("seed", range(3))
def test_perspective_initialisation_converges_to_the_truth(
    seed, distance, initial_deg, adjusted_max_deg, adjusted_median_deg
):
    tracks, true_points, true_rotations, true_translations = perspective_sequence(seed, distance)
    init = initialise(tracks)
    assert init.warnings == ()
    assert init.poses.shape == (10, 6) and init.points.shape == (100, 3)
    np.testing.assert_array_equal(init.intrinsics, [FOCAL, *CENTRE, 0.0, 0.0])

    # the initialisation itself is close: within a few degrees (the weak-perspective approximation's error)
    initial = rotation_errors_deg(init.poses, init.points, true_rotations, true_points)
    assert initial.max() < initial_deg, initial
    # and its camera centres lie along the true directions from the object, at the true relative distances
    true_centres = -np.einsum("fji,fj->fi", true_rotations, true_translations)
    similarity = similarity_transform(init.points, true_points)
    centres = similarity.apply(
        -np.einsum("fji,fj->fi", Rotation.from_rotvec(init.poses[:, :3]).as_matrix(), init.poses[:, 3:])
    )
    assert np.linalg.norm(centres - true_centres, axis=1).max() < 0.05 * distance

    result = adjust(init.problem)
    assert result.converged and result.used.all()
    adjusted = rotation_errors_deg(result.poses, result.points, true_rotations, true_points)
    assert adjusted.max() < adjusted_max_deg and np.median(adjusted) < adjusted_median_deg, adjusted
    rms = np.sqrt(np.mean(result.residual_norms**2))
    assert rms < 1.1 * NOISE * np.sqrt(2.0)  # 2-D noise RMS 0.42 px; the fit takes a little (seen 0.38-0.39)
    # the adjustment found the optimum: the one reached from the true cameras and points themselves
    truth = np.concatenate([Rotation.from_matrix(true_rotations).as_rotvec(), true_translations], axis=1)
    reference = adjust(
        BundleProblem(
            truth,
            init.problem.intrinsics,
            true_points,
            init.problem.pose_index,
            init.problem.intrinsic_index,
            init.problem.point_index,
            init.problem.pixels,
        )
    )
    assert abs(rms - np.sqrt(np.mean(reference.residual_norms**2))) < 1e-6
    optimum = rotation_errors_deg(reference.poses, reference.points, true_rotations, true_points)
    np.testing.assert_allclose(adjusted, optimum, atol=1e-3)
    # the trial adjustment kept inside the initialisation is the same run
    np.testing.assert_allclose(init.adjusted.poses, result.poses, atol=1e-9)
    assert init.adjusted_rms[int(init.reflected)] == pytest.approx(rms)
    assert init.adjusted_rms[1 - int(init.reflected)] > 1.1 * rms  # the mirror image fits worse


@pytest.mark.parametrize("seed", [3, 4])  # two sequences where it happens (seen: 7 and 3 of 1000 observations)
def test_perspective_initialisation_at_one_object_size(seed):
    """The documented limit: 1 object size away (the nearest corner 0.13 sizes from the camera), weak perspective
    puts a few observations behind their camera (a warning); the adjustment leaves them out, still converges."""
    tracks, true_points, true_rotations, _ = perspective_sequence(seed, 1.0)
    init = initialise(tracks)
    assert len(init.warnings) == 1 and "observations are behind their camera" in init.warnings[0]
    assert rotation_errors_deg(init.poses, init.points, true_rotations, true_points).max() < 8.0  # seen 3.9-4.3
    result = init.adjusted
    assert result.converged and 0.99 < result.used.mean() < 1.0
    errors = rotation_errors_deg(result.poses, result.points, true_rotations, true_points)
    assert errors.max() < 0.1, errors  # seen 0.03-0.04: perspective this strong fixes the rotations well
    assert np.sqrt(np.nanmean(result.residual_norms**2)) < 1.1 * NOISE * np.sqrt(2.0)


def test_distant_objects_leave_the_reflection_uncertain():
    """100 object sizes away (8 px of object) perspective is below the noise: both twins fit, and it says so."""
    tracks, *_ = perspective_sequence(0, 100.0)
    init = initialise(tracks)
    assert any("Necker reversal is uncertain" in warning for warning in init.warnings)
    assert max(init.adjusted_rms) < 1.1 * NOISE * np.sqrt(2.0)


def test_keep_and_reflect_take_a_twin_without_adjusting():
    tracks, *_ = perspective_sequence(1, 3.0)
    result = factorization(tracks, model="weak_perspective")
    kept = result.perspective_initialisation(tracks, FOCAL, principal_point=CENTRE, reflection="keep")
    mirrored = result.perspective_initialisation(tracks, FOCAL, principal_point=CENTRE, reflection="reflect")
    assert kept.adjusted is None and not kept.reflected and mirrored.reflected
    assert np.isnan(kept.adjusted_rms).all()
    np.testing.assert_allclose(mirrored.points, result.reflected().shape / FOCAL)
    np.testing.assert_allclose(kept.points, result.shape / FOCAL)
    # both twins put the centroid at the same place in every camera: where the tracks' centroid is
    for init in (kept, mirrored):
        centroid = init.poses[:, 3:]
        np.testing.assert_allclose(FOCAL * centroid[:, :2] / centroid[:, 2:] + CENTRE, result.translations)
        np.testing.assert_allclose(centroid[0, 2] ** 2 + np.sum(centroid[0, :2] ** 2), 1.0)  # frame 0 at distance 1


def test_perspective_initialisation_uses_the_complete_block():
    tracks, *_ = perspective_sequence(2, 3.0)
    tracks[4, 7] = np.nan
    result = factorization(tracks, model="weak_perspective", missing="complete_block")
    init = result.perspective_initialisation(tracks, FOCAL, image_size=IMAGE_SIZE)
    assert init.problem.n_observations == 10 * 99 and 7 not in init.point_indices
    np.testing.assert_array_equal(init.problem.pixels.reshape(10, 99, 2), tracks[:, init.point_indices])


def test_perspective_initialisation_checks_its_arguments():
    tracks, *_ = perspective_sequence(0, 3.0, n_frames=4, n_points=10)
    result = factorization(tracks, model="weak_perspective")
    with pytest.raises(InputError, match="principal_point=\\(cx, cy\\) or image_size"):
        result.perspective_initialisation(tracks, FOCAL)
    with pytest.raises(InputError, match="focal"):
        result.perspective_initialisation(tracks, -1.0, image_size=IMAGE_SIZE)
    with pytest.raises(InputError, match="reflection must be one of adjust, keep, reflect"):
        result.perspective_initialisation(tracks, FOCAL, image_size=IMAGE_SIZE, reflection="guess")
    with pytest.raises(InputError, match="do not hold the factorization's frames"):
        result.perspective_initialisation(tracks[:3], FOCAL, image_size=IMAGE_SIZE)
    holed = tracks.copy()
    holed[1, 2] = np.nan
    with pytest.raises(InputError, match="missing \\(NaN\\) entries in the factorization's"):
        result.perspective_initialisation(holed, FOCAL, image_size=IMAGE_SIZE)
    with pytest.raises(InputError, match="principal_point"):
        result.perspective_initialisation(tracks, FOCAL, principal_point=(1.0,))
