"""Similarity alignment (Umeyama) and camera error figures against a known transform."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ibmgpu import Camera
from ibmgpu.errors import InputError
from ibmgpu.grid import Volume, VoxelGrid
from ibmgpu.structure_from_motion.alignment import (
    CameraAlignment,
    Similarity,
    align_cameras,
    resample_volume,
    rotation_angle_deg,
    similarity_transform,
)
from ibmgpu.synthetic import ring_cameras

EXACT = 1e-9  # float64 SVD of well-spread points of size ~1-10: seen ~1e-14


def random_similarity(rng) -> Similarity:
    rotation = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    return Similarity(float(rng.uniform(0.2, 5.0)), rotation, rng.normal(scale=10.0, size=3))


@pytest.mark.parametrize("seed", range(10))
def test_a_known_similarity_is_recovered_exactly(seed):
    rng = np.random.default_rng(seed)
    truth = random_similarity(rng)
    source = rng.normal(size=(int(rng.integers(3, 50)), 3))
    target = truth.scale * source @ truth.rotation.T + truth.translation
    s, R, t = similarity_transform(source, target)
    assert s == pytest.approx(truth.scale, rel=EXACT)
    np.testing.assert_allclose(R, truth.rotation, atol=EXACT)
    np.testing.assert_allclose(t, truth.translation, atol=EXACT * 10)
    np.testing.assert_allclose(similarity_transform(source, target).apply(source), target, atol=EXACT * 10)


def test_rigid_fit_keeps_unit_scale():
    rng = np.random.default_rng(1)
    truth = random_similarity(rng)
    source = rng.normal(size=(20, 3))
    target = source @ truth.rotation.T + truth.translation
    s, R, t = similarity_transform(source, target, with_scale=False)
    assert s == 1.0
    np.testing.assert_allclose(R, truth.rotation, atol=EXACT)
    np.testing.assert_allclose(t, truth.translation, atol=EXACT * 10)
    scaled = similarity_transform(source, 3.0 * target, with_scale=False)
    assert scaled.scale == 1.0
    np.testing.assert_allclose(scaled.rotation, truth.rotation, atol=EXACT)  # the rotation does not depend on s


def test_noisy_fit_agrees_with_scipy_kabsch_and_the_closed_form_scale():
    """The peers: scipy's Rotation.align_vectors (Kabsch on the centred sets) for R, and the least-squares scale
    ``sum(y . R x) / sum(|x|^2)`` computed here for s."""
    rng = np.random.default_rng(2)
    truth = random_similarity(rng)
    source = rng.normal(size=(40, 3))
    target = truth.scale * source @ truth.rotation.T + truth.translation + rng.normal(scale=0.05, size=(40, 3))
    s, R, t = similarity_transform(source, target)
    x, y = source - source.mean(axis=0), target - target.mean(axis=0)
    peer, _ = Rotation.align_vectors(y, x)
    np.testing.assert_allclose(R, peer.as_matrix(), atol=1e-10)
    assert s == pytest.approx(np.sum(y * (x @ R.T)) / np.sum(x**2), rel=1e-12)
    np.testing.assert_allclose(t, target.mean(axis=0) - s * R @ source.mean(axis=0), atol=1e-12)


def test_a_mirror_image_gives_a_rotation_not_a_reflection():
    rng = np.random.default_rng(3)
    source = rng.normal(size=(10, 3))
    _, R, _ = similarity_transform(source, source * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_coplanar_points_are_enough():
    rng = np.random.default_rng(4)
    truth = random_similarity(rng)
    source = np.hstack([rng.normal(size=(6, 2)), np.zeros((6, 1))])
    target = truth.scale * source @ truth.rotation.T + truth.translation
    s, R, _ = similarity_transform(source, target)
    assert s == pytest.approx(truth.scale, rel=EXACT)
    np.testing.assert_allclose(R, truth.rotation, atol=EXACT)


@pytest.mark.parametrize(
    ("source", "target", "message"),
    [
        (np.eye(3)[:2], np.eye(3)[:2], "at least 3 corresponding points"),
        (np.outer(np.arange(5.0), [1.0, 2.0, 3.0]), np.random.default_rng(0).normal(size=(5, 3)), "source.*collinear"),
        (np.random.default_rng(0).normal(size=(5, 3)), np.ones((5, 3)), "target points are all the same point"),
        (np.zeros((4, 3)), np.zeros((5, 3)), "same shape"),
        (np.zeros((4, 2)), np.zeros((4, 2)), r"shape \(N, 3\)"),
        (np.full((4, 3), np.nan), np.zeros((4, 3)), "source contains NaN"),
    ],
)
def test_degenerate_or_malformed_point_sets_are_refused(source, target, message):
    with pytest.raises(InputError, match=message):
        similarity_transform(source, target)


def test_similarity_inverse_and_camera_mapping_keep_pixels():
    rng = np.random.default_rng(5)
    similarity = random_similarity(rng)
    points = rng.normal(size=(8, 3))
    np.testing.assert_allclose(similarity.inverse().apply(similarity.apply(points)), points, atol=1e-12)
    camera = ring_cameras(1, radius=4.0)[0]
    moved = similarity.apply_camera(camera)
    np.testing.assert_allclose(moved.project(similarity.apply(points))[0], camera.project(points)[0], atol=1e-9)
    np.testing.assert_allclose(moved.center, similarity.apply(camera.center[None])[0], atol=1e-12)
    assert moved.image_size == camera.image_size


def test_rotation_angle_is_accurate_near_zero_and_half_turn():
    angles = np.array([1e-9, 0.3, 90.0, 179.999999])
    rotations = Rotation.from_rotvec(np.radians(angles)[:, None] * np.array([[0.0, 0.6, 0.8]])).as_matrix()
    np.testing.assert_allclose(rotation_angle_deg(rotations), angles, rtol=1e-7)


def estimate_in_another_frame(reference: list[Camera], similarity: Similarity) -> list[Camera]:
    """The reference cameras as an SfM run in the frame ``similarity.inverse()`` would give them."""
    back = similarity.inverse()
    return [back.apply_camera(camera) for camera in reference]


def test_cameras_in_a_similar_frame_align_with_no_error():
    rng = np.random.default_rng(6)
    reference = ring_cameras(12, radius=3.0, elevation_deg=25.0)
    truth = random_similarity(rng)
    estimated: list[Camera | None] = list(estimate_in_another_frame(reference, truth))
    estimated[4] = None  # a view SfM did not register
    alignment = align_cameras(estimated, reference)
    assert isinstance(alignment, CameraAlignment)
    assert alignment.similarity.scale == pytest.approx(truth.scale, rel=EXACT)
    np.testing.assert_allclose(alignment.similarity.rotation, truth.rotation, atol=EXACT)
    assert alignment.ring_radius == pytest.approx(3.0 * np.cos(np.radians(25.0)), rel=1e-12)
    assert alignment.used.tolist() == [view != 4 for view in range(12)]
    assert alignment.aligned[4] is None and np.isnan(alignment.rotation_error_deg[4])
    assert alignment.max_rotation_error_deg < 1e-6  # degrees: arctan2 of ~1e-15 sines
    assert alignment.max_center_error < EXACT and alignment.max_focal_error < EXACT
    summary = alignment.summary()
    assert summary["cameras"] == 11 and summary["of"] == 12 and summary["max_center_error"] < EXACT
    for view in alignment.used.nonzero()[0]:
        np.testing.assert_allclose(alignment.aligned[view].P, reference[view].P, atol=1e-9)
    points = rng.normal(size=(5, 3))
    np.testing.assert_allclose(alignment.to_reference(truth.inverse().apply(points)), points, atol=1e-9)


def test_a_known_rotation_and_focal_error_are_measured():
    reference = ring_cameras(8)
    truth = Similarity(2.0, Rotation.from_euler("xyz", [10.0, -20.0, 30.0], degrees=True).as_matrix(), np.ones(3))
    estimated = estimate_in_another_frame(reference, truth)
    turned = estimated[3]  # turned 3 degrees about its own centre (its centre, so the fit, unchanged)
    turn = Rotation.from_rotvec(np.radians(3.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    R = turn @ turned.R
    estimated[3] = Camera(turned.K, R, -R @ turned.center, width=turned.width, height=turned.height)
    longer = estimated[5]
    estimated[5] = Camera(longer.K * np.array([1.1, 1.1, 1.0])[:, None], longer.R, longer.t)
    alignment = align_cameras(estimated, reference)
    assert alignment.rotation_error_deg[3] == pytest.approx(3.0, rel=1e-9)
    assert np.delete(alignment.rotation_error_deg, 3).max() < 1e-6
    assert alignment.focal_error[5] == pytest.approx(0.1, rel=1e-9)
    assert alignment.max_center_error < EXACT
    assert alignment.median_rotation_error_deg < 1e-6 and alignment.max_rotation_error_deg == pytest.approx(3.0)


def test_a_moved_centre_is_measured_in_ring_radii():
    """Against the definition computed here: |s R c + t - c_ref| / median |c_ref - mean(c_ref)|."""
    rng = np.random.default_rng(7)
    reference = ring_cameras(10, radius=5.0)
    estimated = [
        Camera(camera.K, camera.R, camera.t + rng.normal(scale=0.05, size=3)) for camera in reference
    ]  # noisy centres
    alignment = align_cameras(estimated, reference)
    s, R, t = alignment.similarity
    centres = np.array([camera.center for camera in reference])
    radius = np.median(np.linalg.norm(centres - centres.mean(axis=0), axis=1))
    expected = [np.linalg.norm(s * R @ e.center + t - c) / radius for e, c in zip(estimated, centres, strict=True)]
    np.testing.assert_allclose(alignment.center_error, expected, rtol=1e-10)
    assert 0 < alignment.median_center_error < 0.05


def test_too_few_or_collinear_cameras_are_refused():
    reference = ring_cameras(6)
    with pytest.raises(InputError, match="at least 3 estimated cameras.*got 2"):
        align_cameras([reference[0], reference[1], None, None, None, None], reference)
    with pytest.raises(InputError, match="6 estimated cameras but 5 reference"):
        align_cameras(reference, reference[:5])
    with pytest.raises(InputError, match="estimated camera 2 is a str"):
        align_cameras([*reference[:2], "camera", *reference[3:]], reference)
    on_a_line = [
        Camera(camera.K, camera.R, -camera.R @ np.array([float(view), 0.0, 0.0]))
        for view, camera in enumerate(reference)
    ]
    with pytest.raises(
        InputError, match="cannot align the cameras: the estimated cameras' centre points are collinear"
    ):
        align_cameras(on_a_line, reference)


def test_a_volume_is_resampled_into_the_reference_frame():
    occupancy = np.zeros((4, 4, 4), dtype=bool)
    occupancy[1, 2, 3] = True
    colors = np.zeros((4, 4, 4, 3), dtype=np.uint8)
    colors[1, 2, 3] = (10, 20, 30)
    volume = Volume(VoxelGrid(np.zeros(3), 1.0, (4, 4, 4)), occupancy, colors=colors)
    quarter_turn = Rotation.from_euler("z", 90.0, degrees=True).as_matrix()  # (x, y, z) -> (-y, x, z)
    similarity = Similarity(2.0, quarter_turn, np.array([10.0, 0.0, 0.0]))
    # voxel (1, 2, 3) has centre (1.5, 2.5, 3.5) -> 2 (-2.5, 1.5, 3.5) + (10, 0, 0) = (5, 3, 7)
    grid = VoxelGrid(np.full(3, -2.0), 2.0, (6, 6, 6))  # voxel (3, 2, 4) has centre (5, 3, 7)
    resampled = resample_volume(volume, similarity, grid)
    assert resampled.occupancy.sum() == 1 and resampled.occupancy[3, 2, 4]
    assert resampled.colors[3, 2, 4].tolist() == [10, 20, 30]
    assert resampled.score is None
    identity = resample_volume(volume, Similarity(1.0, np.eye(3), np.zeros(3)), volume.grid)
    np.testing.assert_array_equal(identity.occupancy, occupancy)
