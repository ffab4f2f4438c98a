"""Synthetic scenes: solids, renders, masks and depth agree with the analytic truth."""

import numpy as np
import pytest

import ibmgpu
from ibmgpu.synthetic import SOLIDS, make_scene, solid_by_name


@pytest.mark.parametrize("name", SOLIDS)
def test_depth_maps_lie_on_the_surface(name):
    scene = make_scene(name, 4, width=48, height=36)
    for camera, depth, mask in zip(scene.cameras, scene.views.depths, scene.masks, strict=True):
        assert np.array_equal(np.isfinite(depth), mask) and mask.any() and not mask.all()
        v, u = np.nonzero(mask)
        points = camera.backproject(np.stack([u, v], 1).astype(float), depth[v, u])
        assert np.abs(scene.solid.sdf(points)).max() < 1e-4


@pytest.mark.parametrize("name", SOLIDS)
def test_occupancy_is_exact_at_voxel_centres(name):
    solid = solid_by_name(name)
    grid = make_scene(solid, 1, width=8, height=6).grid(16)
    occupancy = solid.occupancy(grid)
    assert occupancy.shape == grid.shape and occupancy.any() and not occupancy.all()
    np.testing.assert_array_equal(occupancy, solid.sdf(grid.centers()) <= 0)


def test_concave_solid_is_concave():
    dented = solid_by_name("dented_box")
    lo, hi = dented.bbox()
    top_centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] - 1e-3])
    assert not dented.contains(top_centre)  # inside the dent: outside the solid but inside its convex hull
    assert dented.contains(np.array([lo[0] + 1e-3, lo[1] + 1e-3, hi[2] - 1e-3]))


def test_renders_are_deterministic_and_textured():
    a, b = make_scene("sphere", 3), make_scene("sphere", 3)
    np.testing.assert_array_equal(a.images, b.images)
    object_pixels = a.images[0][a.masks[0]]
    assert object_pixels.std(axis=0).min() > 10  # texture, not a flat colour
    assert np.all(a.images[0][~a.masks[0]] == 0)


def test_written_scene_loads_back(tmp_path):
    scene = make_scene("torus", 4)
    ibmgpu.load_scene(scene.write(tmp_path))
    loaded = ibmgpu.load_scene(tmp_path)
    np.testing.assert_array_equal(loaded.images.stack(), scene.images)
    np.testing.assert_array_equal(loaded.masks.stack(), scene.masks)
    for a, b in zip(loaded.cameras, scene.cameras, strict=True):
        np.testing.assert_array_equal(a.P, b.P)
