"""Camera: RQ decomposition, projection conventions, validation."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ibmgpu import Camera
from ibmgpu.camera import look_at, orient_projections, rq_decompose


def random_camera(rng, width=640, height=480) -> Camera:
    K = np.array(
        [
            [rng.uniform(300, 3000), rng.uniform(-5, 5), rng.uniform(200, 400)],
            [0.0, rng.uniform(300, 3000), rng.uniform(150, 300)],
            [0.0, 0.0, 1.0],
        ]
    )
    R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    return Camera(K, R, rng.normal(size=3), width=width, height=height)


def test_from_P_recovers_K_R_t_for_any_scale_and_sign(rng):
    for _ in range(50):
        camera = random_camera(rng)
        scale = rng.uniform(0.01, 100) * rng.choice([-1.0, 1.0])
        recovered = Camera.from_P(scale * camera.P)
        assert recovered.K[0, 0] > 0 and recovered.K[1, 1] > 0
        assert np.linalg.det(recovered.R) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(recovered.K, camera.K, rtol=1e-10, atol=1e-8)
        np.testing.assert_allclose(recovered.R, camera.R, atol=1e-10)
        np.testing.assert_allclose(recovered.t, camera.t, atol=1e-9)
        # the sign is kept: a negated matrix is a mirror-image camera whose P is the input over a positive scale
        assert recovered.cheirality == np.sign(scale)
        np.testing.assert_allclose(recovered.P, np.sign(scale) * camera.P, rtol=1e-10, atol=1e-8)


def test_mirror_camera_sees_the_scene_in_front(rng):
    camera = random_camera(rng)
    mirrored = Camera.from_P(-camera.P, width=640, height=480)
    X = camera.center - 3 * camera.viewing_direction + rng.normal(size=(10, 3)) * 0.1  # behind the real camera
    pixels, depth = mirrored.project(X)
    assert np.all(depth > 0)
    np.testing.assert_allclose(mirrored.backproject(pixels, depth), X, atol=1e-9)
    np.testing.assert_allclose(mirrored.viewing_direction, -camera.viewing_direction)


def test_orient_projections_restores_signs(rng):
    from ibmgpu.synthetic import ring_cameras

    cameras = ring_cameras(8, width=64, height=48)
    signs = rng.choice([-1.0, 1.0], size=8)
    oriented = orient_projections([s * c.P for s, c in zip(signs, cameras, strict=True)], [(64, 48)] * 8)
    for P, camera in zip(oriented, cameras, strict=True):
        np.testing.assert_array_equal(P, camera.P)
    # a mirror-image world (reflected through z = 0) is oriented to put the scene in front, as cheirality -1
    reflect = np.diag([1.0, 1.0, -1.0, 1.0])
    mirrored = orient_projections([-c.P @ reflect for c in cameras], [(64, 48)] * 8)
    for P in mirrored:
        camera = Camera.from_P(P)
        assert camera.cheirality == -1 and camera.project(np.zeros(3))[1] > 0


def test_rq_decompose_reproduces_M(rng):
    M = rng.normal(size=(3, 3))
    K, R, scale = rq_decompose(M)
    np.testing.assert_allclose(scale * K @ R, M, atol=1e-12)
    assert np.allclose(np.tril(K, -1), 0) and np.all(np.diag(K) > 0) and K[2, 2] == 1.0


def test_projection_convention_pixel_centres_at_integers():
    # camera at the origin looking along +z, principal point at pixel (2, 1): the optical axis hits pixel centre (2, 1)
    K = np.array([[10.0, 0, 2], [0, 10.0, 1], [0, 0, 1]])
    camera = Camera(K, np.eye(3), np.zeros(3), width=5, height=3)
    pixels, depth = camera.project(np.array([[0.0, 0.0, 4.0], [0.4, 0.8, 4.0]]))
    np.testing.assert_allclose(pixels, [[2.0, 1.0], [3.0, 3.0]])
    np.testing.assert_allclose(depth, [4.0, 4.0])
    # image y points down: +y in the camera frame is +v
    assert camera.project(np.array([0.0, 1.0, 10.0]))[0][1] > 1.0


def test_centre_direction_backproject(rng):
    camera = random_camera(rng)
    X = rng.normal(size=(20, 3)) + camera.center + 5 * camera.viewing_direction
    pixels, depth = camera.project(X)
    np.testing.assert_allclose(camera.backproject(pixels, depth), X, atol=1e-9)
    np.testing.assert_allclose(camera.P @ np.append(camera.center, 1.0), 0, atol=1e-9)
    ahead = camera.center + camera.viewing_direction
    assert camera.project(ahead)[1] == pytest.approx(1.0)


def test_frustum_planes_contain_exactly_the_visible_points(rng):
    camera = random_camera(rng, width=64, height=48)
    planes = camera.frustum_planes(near=0.1)
    X = camera.center + rng.normal(size=(2000, 3)) * 3
    pixels, depth = camera.project(X)
    visible = (depth >= 0.1) & np.all(pixels >= -0.5, axis=1) & (pixels[:, 0] <= 63.5) & (pixels[:, 1] <= 47.5)
    inside = np.all(X @ planes[:, :3].T + planes[:, 3] >= 0, axis=1)
    assert np.array_equal(inside, visible)
    corners = camera.frustum_corners(1.0, 2.0)
    np.testing.assert_allclose(camera.project(corners)[1], [1, 1, 1, 1, 2, 2, 2, 2])


def test_look_at_faces_target():
    R, t = look_at((3.0, 0, 1), (0, 0, 0))
    camera = Camera(np.diag([100.0, 100, 1]), R, t)
    pixels, depth = camera.project(np.zeros(3))
    np.testing.assert_allclose(pixels, 0, atol=1e-12)
    assert depth == pytest.approx(np.sqrt(10))
    assert camera.project(np.array([0.0, 0, 1]))[0][1] < 0  # world up is image up (v decreases)


@pytest.mark.parametrize(
    ("K", "R", "t", "message"),
    [
        (np.diag([1.0, 1, 1]), np.eye(3), [0, 0, np.nan], "NaN"),
        (np.array([[1.0, 0, 0], [1, 1, 0], [0, 0, 1]]), np.eye(3), [0, 0, 0], "upper triangular"),
        (np.diag([-1.0, 1, 1]), np.eye(3), [0, 0, 0], "positive focal"),
        (np.eye(3), np.diag([1.0, 1, 2]), [0, 0, 0], "not a rotation"),
        (np.eye(3), np.diag([1.0, 1, -1]), [0, 0, 0], "not a rotation"),
        (np.eye(4), np.eye(3), [0, 0, 0], "shape"),
    ],
)
def test_invalid_cameras_are_refused(K, R, t, message):
    with pytest.raises(ValueError, match=message):
        Camera(K, R, t)


def test_from_P_refuses_rank_deficient_and_nonfinite():
    P = np.zeros((3, 4))
    P[0, 0] = P[1, 1] = 1.0
    with pytest.raises(ValueError, match="rank-3"):
        Camera.from_P(P)
    with pytest.raises(ValueError, match="NaN"):
        Camera.from_P(np.full((3, 4), np.inf))
    with pytest.raises(ValueError, match="positive integer"):
        Camera(np.eye(3), np.eye(3), np.zeros(3), width=0, height=10)


@pytest.mark.parametrize(
    ("K", "message"),
    [
        (
            [[1000.0, 0, 320], [0, 1000, 240], [0, 0, 1e-30]],
            r"K\[2, 2\] = 1e-30 is negligible .* focal length would be 1e\+33",
        ),
        ([[1000.0, 0, 320], [0, 1000, 240], [0, 0, -1]], r"K\[2, 2\] must be positive \(normally 1\), got -1\.0"),
        ([[-1000.0, 0, 320], [0, -1000, 240], [0, 0, -1]], r"K\[2, 2\] must be positive"),
        ([[1000.0, 0, 320], [0, 1000, 240], [0, 0, 0]], r"K\[2, 2\] must be positive"),
        ([[1000.0, 0, 320], [0, 1000, 240], [1e-3, 0, 1]], "upper triangular with last row"),
        ([[1000.0, 0, 320], [0, 1e-6, 240], [0, 0, 1]], r"fx = 1000\.0, fy = 1e-06 differ by more than 100 times"),
        ([[1e-300, 0, 0], [0, 1, 0], [0, 0, 1]], "differ by more than 100 times"),
        ([[1000.0, 0, 320], [0, 0, 240], [0, 0, 1]], r"positive focal lengths, got fx = 1000\.0, fy = 0\.0"),
    ],
    ids=["tiny-K22", "negative-K22", "negated-K", "zero-K22", "last-row", "aspect", "aspect-overflow", "zero-fy"],
)
def test_implausible_intrinsics_are_refused_naming_the_value(K, message):
    from ibmgpu import InputError

    with pytest.raises(InputError, match=message):
        Camera(np.array(K), np.eye(3), np.zeros(3))


def test_K_is_normalised_by_a_positive_K22():
    K = np.array([[1000.0, 0, 320], [0, 1000, 240], [0, 0, 1]])
    camera = Camera(2.5 * K, np.eye(3), np.zeros(3))
    np.testing.assert_array_equal(camera.K, K)
    assert Camera(K * 1e-20, np.eye(3), np.zeros(3)).K[0, 0] == pytest.approx(1000.0)  # scale alone is not refused
    with pytest.raises(ValueError, match="negligible"):
        Camera.from_P(np.hstack([np.diag([1000.0, 1000.0, 1e-8]), np.ones((3, 1))]))


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 640.5, 0, -1, True, "640", [640], np.array([640, 480])])
@pytest.mark.parametrize("name", ["width", "height"])
def test_image_size_must_be_a_positive_whole_number(name, value):
    from ibmgpu import InputError

    sizes = {"width": 640, "height": 480, name: value}
    with pytest.raises(InputError, match=rf"{name} must be a positive integer \(pixels\) or None, got"):
        Camera(np.eye(3), np.eye(3), np.zeros(3), **sizes)  # NaN raised a raw ValueError, inf an OverflowError


def test_image_size_is_stored_as_int():
    camera = Camera(np.eye(3), np.eye(3), np.zeros(3), width=np.int32(640), height=480.0)
    assert type(camera.width) is int and type(camera.height) is int and camera.image_size == (640, 480)


@pytest.mark.parametrize(
    "K", ["abc", {"K": 1}, [[1, 0, 0], [0, 1]], [[1, 0, 0], [0, 1, 0], [0, 0, 10**400]], np.eye(3).astype(str)]
)
def test_non_numeric_matrices_are_input_errors(K):
    from ibmgpu import InputError

    with pytest.raises(InputError, match=r"K must be a 3x3 array of real numbers"):
        Camera(K, np.eye(3), np.zeros(3))


@pytest.mark.parametrize("cheirality", [0, 2, True, np.nan, "1", [1, 1]])
def test_cheirality_must_be_plus_or_minus_one(cheirality):
    from ibmgpu import InputError

    with pytest.raises(InputError, match="cheirality must be"):
        Camera(np.eye(3), np.eye(3), np.zeros(3), cheirality=cheirality)
