"""Tomasi-Kanade factorization: exact on noise-free affine tracks, graceful with noise, bad input refused."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ibmgpu.errors import InputError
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
