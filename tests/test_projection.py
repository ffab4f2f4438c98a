"""Batched projection: every backend against the float64 reference, on random and real cameras."""

import numpy as np
import pytest

import ibmgpu
from ibmgpu.cli import bundled_scene_path
from ibmgpu.synthetic import ring_cameras

from .tolerances import tolerance


def random_cameras_and_points(rng, views=7, points=3000):
    cameras = ring_cameras(
        views,
        radius=rng.uniform(2, 5),
        elevation_deg=rng.uniform(-40, 60),
        width=640,
        height=480,
        focal=rng.uniform(300, 1500),
        start_deg=rng.uniform(0, 360),
    )
    X = rng.uniform(-1, 1, (points, 3))
    return cameras, X


def assert_matches_reference(cameras, X, backend, device, dtype="float32"):
    ref_pixels, ref_depth = ibmgpu.project_points(cameras, X, backend="numpy")
    pixels, depth = ibmgpu.project_points(cameras, X, backend=backend, device=device)
    assert pixels.shape == ref_pixels.shape and depth.shape == ref_depth.shape
    assert pixels.dtype == np.float32 and depth.dtype == np.float32
    error = np.abs(pixels - ref_pixels).max()
    np.testing.assert_allclose(
        pixels,
        ref_pixels,
        **tolerance("pixels", dtype),
        err_msg=f"{backend} on {device}: worst pixel error {error:.3g}",
    )
    np.testing.assert_allclose(depth, ref_depth, **tolerance("depth", dtype))


def test_reference_matches_camera_project(rng):
    cameras, X = random_cameras_and_points(rng, views=3, points=100)
    pixels, depth = ibmgpu.project_points(cameras, X, backend="numpy")
    for view, camera in enumerate(cameras):
        expected_pixels, expected_depth = camera.project(X)
        np.testing.assert_allclose(pixels[view], expected_pixels, **tolerance("pixels", "float64"))
        np.testing.assert_allclose(depth[view], expected_depth, **tolerance("depth", "float64"))


@pytest.mark.parametrize("seed", range(5))
def test_parity_random_scenes(backend_device, seed):
    backend, device = backend_device
    cameras, X = random_cameras_and_points(np.random.default_rng(seed))
    assert_matches_reference(cameras, X, backend, device)


def test_parity_real_cameras(backend_device):
    backend, device = backend_device
    scene = ibmgpu.load_scene(bundled_scene_path())  # the bundled copy of dinoSparseRing
    X = np.random.default_rng(1).uniform([-0.07, -0.02, -0.06], [0.02, 0.07, 0.02], (5000, 3))
    assert_matches_reference(scene.cameras, X, backend, device)


def test_parity_edge_cases(backend_device):
    backend, device = backend_device
    camera = ibmgpu.Camera(np.diag([50.0, 50.0, 1.0]), np.eye(3), np.zeros(3), width=32, height=24)
    # a point in front, and one exactly on the camera's principal plane (depth 0: pixels NaN in every backend)
    X = np.array([[0.1, 0.2, 2.0], [1.0, 0.5, 0.0]])
    ref_pixels, ref_depth = ibmgpu.project_points([camera], X, backend="numpy")
    pixels, depth = ibmgpu.project_points([camera], X, backend=backend, device=device)
    assert np.isnan(ref_pixels[0, 1]).all() and np.isnan(pixels[0, 1]).all()
    np.testing.assert_allclose(pixels[0, 0], ref_pixels[0, 0], **tolerance("pixels", "float32"))
    assert depth[0, 1] == 0
    empty_pixels, empty_depth = ibmgpu.project_points([camera], np.zeros((0, 3)), backend=backend, device=device)
    assert empty_pixels.shape == (1, 0, 2) and empty_depth.shape == (1, 0)


def test_bad_input_is_refused():
    cameras = ring_cameras(2, width=8, height=6)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        ibmgpu.project_points(cameras, np.zeros((4, 2)), backend="numpy")
    with pytest.raises(ValueError, match="finite"):
        ibmgpu.project_points(cameras, np.full((1, 3), np.nan), backend="numpy")
    with pytest.raises(ValueError, match=r"\(V, 3, 4\)"):
        ibmgpu.project_points(np.zeros((2, 4, 4)), np.zeros((1, 3)), backend="numpy")


def test_memory_budget_refuses_large_outputs():
    cameras = ring_cameras(2, width=8, height=6)
    ibmgpu.set_memory_budget(1000)
    try:
        with pytest.raises(ibmgpu.MemoryBudgetError, match=r"needs about 46\.88 KiB, over the memory budget of 1000 B"):
            ibmgpu.project_points(cameras, np.zeros((1000, 3)), backend="numpy")
    finally:
        ibmgpu.set_memory_budget(None)
