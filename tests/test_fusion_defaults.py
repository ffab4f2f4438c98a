"""Fusion's data-driven defaults (issue 15): the tolerance from the depth maps' resolution, min_confidence from
their confidences; measured against the analytic truth on a scene no default was tuned for."""

import numpy as np
import pytest

from ibmgpu.camera import Camera
from ibmgpu.stereo import (
    DepthMap,
    choose_min_confidence,
    choose_tolerance,
    fuse_depth_maps,
    plane_depths,
)
from ibmgpu.synthetic import CrateredBlock, point_accuracy_completeness, scene_depth_maps, scene_truth, textured_scene

N_PLANES = 64


@pytest.fixture(scope="module")
def cratered():
    """A rounded block with a crater (none of perf/bench_accuracy.py's five scenes), 16 views of 96x72, and its
    plane-sweep depth maps (every view against its two nearest, depth range from the box, masks given)."""
    scene = textured_scene(
        CrateredBlock(), elevation=35, contrast=0.7, noise=2.0, shading=True, frequency=10.0, seed=21, n_views=16,
        width=96, height=72,
    )  # fmt: skip
    grid = scene.grid(48, 0.08)
    images = list(scene.images)
    maps = scene_depth_maps(scene, grid, n_planes=N_PLANES)
    truth, seen = scene_truth(scene, grid)
    return scene, grid, images, maps, truth, seen


def test_defaults_fuse_most_of_the_seen_surface(cratered):
    """With no option given, the fused points cover most of the surface the views see and lie near it; the old
    fixed values (tolerance 0.002, min_confidence 0.2, tuned on the 640x480 Middlebury rings) keep almost
    nothing here (measured: completeness 0.78 with the defaults and their merge, 0.02 with the old values)."""
    scene, grid, images, maps, truth, seen = cratered
    notes = []
    fused = fuse_depth_maps(maps, images, log=notes.append)
    points, colours, reprojection = fused
    accuracy, completeness = point_accuracy_completeness(points, grid, truth, seen=seen)
    old = fuse_depth_maps(maps, images, tolerance=0.002, min_confidence=0.2)[0]
    old_completeness = point_accuracy_completeness(old, grid, truth, seen=seen)[1]
    print(f"defaults {fused.choices}: {len(points)} points, accuracy {accuracy:.2f} voxels, completeness "
          f"{completeness:.3f} (old fixed values: {len(old)} points, completeness {old_completeness:.3f})")  # fmt: skip
    assert completeness >= 0.6 and old_completeness < 0.2
    assert accuracy <= 6.0  # 90 % of the points within 6 voxels (a ~1 px disparity error over 128 planes' range)
    assert colours.shape == points.shape and reprojection < 1.0
    assert fused.choices["chosen"] == ["tolerance", "min_confidence", "merge_spacing"]
    assert notes == fused.notes and len(notes) == 3  # tolerance, min_confidence, the merge (spacing and counts)


def test_the_tolerance_is_never_finer_than_the_planes(cratered):
    """The chosen tolerance is at least the planes' relative spacing at the maps' depths (computed here from the
    depth range and the plane count), and far below the depth range itself."""
    _, _, _, maps, _, _ = cratered
    tolerance, evidence = choose_tolerance(maps)
    spacings = []
    for depth_map in maps:
        near, far = depth_map.depths.min(), depth_map.depths.max()
        z = depth_map.depth[np.isfinite(depth_map.depth)]
        spacings.append((1 / near - 1 / far) / (N_PLANES - 1) * z)
    spacing = float(np.median(np.concatenate(spacings)))
    span = min((m.depths.max() - m.depths.min()) / m.depths.max() for m in maps)
    print(f"tolerance {tolerance:.4f}, plane spacing {spacing:.4f}, depth span {span:.3f}: {evidence}")
    assert spacing * (1 - 1e-6) <= tolerance <= span / 4


def test_random_depths_do_not_survive(cratered):
    """A quarter of every map's depths replaced by random depths within its sweep range: the chosen tolerance
    keeps most of the clean depths and under half the share of random ones that a tolerance accepting nearly
    anything (0.5) keeps (measured 0.29 against 0.97: a random depth lands within 1.3 % of the surface, or of
    another map's depth near a grazing rim, by chance)."""
    scene, grid, images, maps, truth, seen = cratered
    rng = np.random.default_rng(5)
    corrupted, marked = [], []
    for depth_map in maps:
        depth = depth_map.depth.copy()
        valid = np.isfinite(depth)
        noise = valid & (rng.random(depth.shape) < 0.25)
        inverse = rng.uniform(1 / depth_map.depths.max(), 1 / depth_map.depths.min(), depth.shape)
        depth[noise] = (1 / inverse[noise]).astype(np.float32)
        corrupted.append(DepthMap(depth, depth_map.cost, depth_map.confidence, depth_map.depths, depth_map.ref,
                                  depth_map.camera))  # fmt: skip
        marked.append(noise)
    points = fuse_depth_maps(corrupted, images, min_confidence=0.0, merge_spacing=0)[0]  # the pixels themselves
    # which fused points came from corrupted pixels: their back-projections, recomputed
    from scipy.spatial import cKDTree

    bad = np.concatenate([m.camera.backproject(np.argwhere(n)[:, ::-1].astype(float), m.depth[n].astype(float))
                          for m, n in zip(corrupted, marked, strict=True)])  # fmt: skip
    kept_bad = np.mean(cKDTree(points).query(bad)[0] < 1e-9)
    n_clean = sum(int(np.isfinite(m.depth).sum() - n.sum()) for m, n in zip(corrupted, marked, strict=True))
    kept_clean = (len(points) - kept_bad * len(bad)) / n_clean
    loose = fuse_depth_maps(corrupted, images, tolerance=0.5, min_confidence=0.0, merge_spacing=0)[0]
    loose_bad = np.mean(cKDTree(loose).query(bad)[0] < 1e-9)
    print(f"random depths kept: {kept_bad:.3f} (tolerance 0.5: {loose_bad:.3f}); clean depths kept {kept_clean:.3f}")
    assert kept_bad < 0.5 * loose_bad and kept_clean > 0.5


def test_an_explicit_value_wins(cratered):
    """Given values are used as given (no note for them); the chosen ones, passed back explicitly, repeat the run."""
    _, _, images, maps, _, _ = cratered
    fused = fuse_depth_maps(maps, images, tolerance=0.004, merge_spacing=0)
    assert fused.choices["tolerance"] == 0.004 and fused.choices["chosen"] == ["min_confidence"]
    assert len(fused.notes) == 1 and "min_confidence" in fused.notes[0]
    again = fuse_depth_maps(
        maps, images, tolerance=0.004, min_confidence=fused.choices["min_confidence"], merge_spacing=0
    )
    assert again.notes == [] and np.array_equal(again[0], fused[0])
    merged = fuse_depth_maps(maps, images, tolerance=0.004)
    repeated = fuse_depth_maps(
        maps, images, **{k: merged.choices[k] for k in ("tolerance", "min_confidence", "merge_spacing")}
    )
    assert repeated.notes[0].startswith("fusion merged") and len(repeated.notes) == 1  # the counts only
    assert np.array_equal(repeated[0], merged[0]) and np.array_equal(repeated[1], merged[1])


def _flat_map(depth: np.ndarray, confidence: np.ndarray, depths: np.ndarray, ref: int = 0) -> DepthMap:
    height, width = depth.shape
    K = np.array([[100.0, 0, (width - 1) / 2], [0, 100.0, (height - 1) / 2], [0, 0, 1]])
    camera = Camera(K, np.eye(3), np.zeros(3), width=width, height=height)
    return DepthMap(depth.astype(np.float32), np.zeros_like(depth, np.float32), confidence.astype(np.float32),
                    depths, ref, camera)  # fmt: skip


def test_tolerance_rule_on_analytic_maps():
    """A fronto-parallel map (no depth change between pixels): the tolerance is the planes' relative spacing
    ``|d(1/z)| z`` at its depth; a map whose depth grows by g per pixel adds half of g / z."""
    depths = plane_depths(2.0, 3.0, 33)
    step = (1 / 2.0 - 1 / 3.0) / 32
    flat = _flat_map(np.full((20, 30), 2.5), np.full((20, 30), 0.5), depths)
    tolerance, _ = choose_tolerance([flat, flat])
    np.testing.assert_allclose(tolerance, step * 2.5, rtol=1e-4)
    g = 0.002
    ramp = 2.5 + g * (np.arange(30) - 14.5)[None, :] * np.ones((20, 1))
    tolerance, _ = choose_tolerance([_flat_map(ramp, np.full((20, 30), 0.5), depths)] * 2)
    np.testing.assert_allclose(tolerance, step * 2.5 + g / (2 * 2.5), rtol=2e-3)


def test_min_confidence_rule_on_a_mixture():
    """Confidences of two classes (ambiguous near 0.05, distinct near 0.6): the bound lies at the ambiguous class's
    lower edge (its mean less one deviation), below the split and above 0; one value everywhere: no filter."""
    rng = np.random.default_rng(3)
    low, high = rng.normal(0.05, 0.02, 3000).clip(0, 1), rng.normal(0.6, 0.1, 2000).clip(0, 1)
    confidence = np.concatenate([low, high]).reshape(50, 100)
    depth_map = _flat_map(np.full((50, 100), 2.5), confidence, plane_depths(2.0, 3.0, 33))
    bound, evidence = choose_min_confidence([depth_map])
    print(bound, evidence)
    assert 0.05 - 0.02 - 0.01 <= bound <= 0.05 - 0.02 + 0.01
    same = _flat_map(np.full((50, 100), 2.5), np.full((50, 100), 0.3), plane_depths(2.0, 3.0, 33))
    assert choose_min_confidence([same])[0] == 0.0


def test_the_verb_prints_its_choices_and_takes_explicit_ones(tmp_path, capsys):
    """``ibmgpu stereo --fuse`` prints each chosen value with its evidence; a value given on the command line is
    used as given and not printed as chosen."""
    from ibmgpu.cli import main

    scene = textured_scene(
        CrateredBlock(), elevation=35, contrast=0.7, noise=2.0, shading=True, frequency=10.0, seed=8, n_views=6,
        width=64, height=48,
    )  # fmt: skip
    folder = scene.write(tmp_path / "block")
    common = ["stereo", str(folder), "--fuse", "--planes", "16", "--window", "5", "--min-agree", "1", "--quiet"]
    assert main([*common, "--out", str(tmp_path / "a.ply")]) == 0
    out = capsys.readouterr().out
    assert "fusion tolerance" in out and "fusion min_confidence" in out and "chosen from" in out
    assert main([*common, "--tolerance", "0.01", "--out", str(tmp_path / "b.ply")]) == 0
    out = capsys.readouterr().out
    assert "fusion tolerance" not in out and "fusion min_confidence" in out and "fused points" in out
