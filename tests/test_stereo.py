"""Plane-sweep stereo: kernel parity, analytic truth, Middlebury pairs against OpenCV SGBM, fusion on a ring."""

import cv2
import numpy as np
import pytest

import ibmgpu
from ibmgpu import backends
from ibmgpu.silhouettes import threshold_silhouette
from ibmgpu.stereo import (
    COST_CODES,
    depth_range_of_box,
    disparity_sweep,
    fuse_depth_maps,
    plane_depths,
    plane_homography,
    plane_sweep,
)
from ibmgpu.synthetic import make_scene

from .test_real_data import BOXES
from .tolerances import tolerance


@pytest.fixture(scope="module")
def textured():
    """A textured sphere (unshaded, noise-free) on a ring of 24 views; texture at the matching window's scale."""
    return make_scene(
        "sphere", 24, width=120, height=90, radius=3.0, elevation_deg=20, shading=False, texture_frequency=40.0
    )


@pytest.mark.parametrize("windows", ["running", "direct"])
@pytest.mark.parametrize("cost", ["sssd", "ssad", "sncc"])
def test_kernels_match_the_reference(backend_device, textured, cost, windows):
    """The fused sweep (chunks of 3 planes, the last one ragged; both ways of forming the window sums) against the
    NumPy reference's separate steps."""
    backend, device = backend_device
    cameras, images = textured.cameras, textured.images
    ref_grey = cv2.cvtColor(images[0], cv2.COLOR_RGB2GRAY).astype(np.float32)
    sources = np.stack([cv2.cvtColor(images[i], cv2.COLOR_RGB2GRAY).astype(np.float32) for i in (1, 23)])
    depths = plane_depths(2.4, 3.1, 8)
    homographies = np.array([[plane_homography(cameras[0], cameras[i], d) for i in (1, 23)] for d in depths])
    code = COST_CODES[cost]
    reference_sweep = backends.resolve("sweep_winner", "numpy", "cpu")
    _, ref_index, ref_volume = reference_sweep(ref_grey, sources, homographies, code, 5, 3, True)
    sweep = backends.resolve("sweep_winner", backend, device)
    state, index, volume = sweep(ref_grey, sources, homographies, code, 5, 3, True, windows=windows)
    finite = np.isfinite(ref_volume)
    assert np.array_equal(finite, np.isfinite(volume))
    # what the comparisons leave out must stay small where it matters: the sphere (12 % of the image; SNCC has no
    # cost on the flat black background). Inside it, away from the limb, every plane has a cost, and the winner
    # is clear of the runner-up on >= 85 % of the pixels (measured SNCC 88 %, SSSD / SSAD 99.6-100 %)
    inner = cv2.erode(textured.masks[0].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert finite[:, inner].all() and inner.mean() > 0.08
    np.testing.assert_allclose(volume[finite], ref_volume[finite], **tolerance("sweep_cost", "float32"))
    # the reduction: same winner wherever the best two planes differ by more than the float32 noise
    ordered = np.sort(ref_volume, axis=0)
    with np.errstate(invalid="ignore"):  # inf - inf where no plane matched
        clear = np.isfinite(ordered[0]) & (ordered[1] - ordered[0] > 0.05)
    print(f"winner compared on {clear[inner].mean():.4f} of the sphere's inner pixels")
    assert clear[inner].mean() >= 0.85
    assert np.array_equal(index[clear], ref_index[clear])
    assert_reduction_of(volume, state, index)
    print(f"{backend} on {device}: worst volume difference {np.abs(volume[finite] - ref_volume[finite]).max():.2e}")


@pytest.mark.parametrize("windows", ["running", "direct"])
@pytest.mark.parametrize("cost", ["sssd", "sncc"])
def test_masked_windows_and_two_sides_match_the_reference(backend_device, textured, cost, windows):
    """The reference's mask (windows of its masked pixels only) and the sources on two sides (the lower side's
    mean): the fused sweep against the NumPy reference, as above."""
    backend, device = backend_device
    cameras, images = textured.cameras, textured.images
    ref_grey = cv2.cvtColor(images[0], cv2.COLOR_RGB2GRAY).astype(np.float32)
    views = (1, 2, 23)
    sources = np.stack([cv2.cvtColor(images[i], cv2.COLOR_RGB2GRAY).astype(np.float32) for i in views])
    depths = plane_depths(2.4, 3.1, 8)
    homographies = np.array([[plane_homography(cameras[0], cameras[i], d) for i in views] for d in depths])
    mask = textured.masks[0].astype(np.float32)
    sides = ibmgpu.stereo.source_sides(cameras[0], [cameras[i] for i in views])
    assert sides[0] == sides[1] != sides[2]  # views 1, 2 one way round the ring, 23 the other
    extra = {"ref_mask": mask, "source_sides": sides}
    reference_sweep = backends.resolve("sweep_winner", "numpy", "cpu")
    _, ref_index, ref_volume = reference_sweep(ref_grey, sources, homographies, COST_CODES[cost], 5, 3, True, **extra)
    sweep = backends.resolve("sweep_winner", backend, device)
    state, index, volume = sweep(
        ref_grey, sources, homographies, COST_CODES[cost], 5, 3, True, windows=windows, **extra
    )
    finite = np.isfinite(ref_volume)
    assert np.array_equal(finite, np.isfinite(volume))
    masked = cv2.boxFilter(mask, -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT)
    assert (masked == 0).any() and not finite[:, masked == 0].any()  # a window without a masked pixel has no cost
    # the values where they are used: the masked pixels (the rest get no depth), whose windows hold at least 9 of
    # the 25 (a correlation over fewer is as ill-conditioned in float32 as it is meaningless)
    used = finite & ((mask > 0) & (masked >= 9))[None]
    np.testing.assert_allclose(volume[used], ref_volume[used], **tolerance("sweep_cost", "float32"))
    assert_reduction_of(volume, state, index)


def test_masked_windows_and_two_sides_take_the_bias_off_the_outline():
    """A sphere of 128x96 views with its two ring neighbours as sources: against the rendered depths, the plain
    mean over windows across the outline puts the depths near it too far (the depth at which the outlines align;
    measured median 4.6 voxels of a 64^3 box), the defaults (masked windows, the lower side) nearly unbiased
    (0.7) and tighter (median |error| 1.9 against 4.8 voxels)."""
    from ibmgpu.pipelines import nearest_views
    from ibmgpu.synthetic import Sphere, textured_scene

    scene = textured_scene(
        Sphere(radius=0.45), elevation=30, contrast=1.0, noise=2.0, shading=True, frequency=9.0, seed=11
    )
    grid = scene.grid(64, 0.08)
    errors = {}
    for rule, masked in (("sides", True), ("mean", False)):
        found = []
        for ref in range(0, 24, 4):
            depth_map = plane_sweep(
                scene.cameras, list(scene.images), ref=ref, sources=nearest_views(scene.cameras, ref, 2),
                depth_range=depth_range_of_box(scene.cameras[ref], *grid.bbox), occlusion=rule,
                masks=scene.masks if masked else None,
            )  # fmt: skip
            truth = scene.views.depths[ref]
            seen = np.isfinite(depth_map.depth) & scene.masks[ref]
            found.append((depth_map.depth[seen] - truth[seen]) / grid.voxel_size)
        errors[rule] = np.concatenate(found)
    print({rule: (round(float(np.median(e)), 2), round(float(np.median(np.abs(e))), 2)) for rule, e in errors.items()})
    assert np.median(errors["mean"]) > 3.0  # the bias the defaults remove (a peer computed here)
    assert abs(np.median(errors["sides"])) < 1.2
    assert np.median(np.abs(errors["sides"])) < 0.6 * np.median(np.abs(errors["mean"]))


@pytest.mark.parametrize("true_plane", [3.3, 2.8])
def test_sub_plane_refinement_follows_uneven_planes(true_plane):
    """A parabola of costs in plane units peaks between planes: the depth is that fraction of the step to the
    neighbour it lies toward, in inverse depth, whatever the spacing of the planes."""
    from ibmgpu.stereo import refine_winner

    depths = np.array([2.0, 2.1, 2.3, 2.6, 3.0, 3.5, 4.1])
    volume = ((np.arange(len(depths)) - true_plane) ** 2).astype(np.float32)[:, None, None] * np.ones((1, 2, 3))
    depth, best, _ = refine_winner(volume.astype(np.float32), depths)
    inverse = 1 / depths
    winner, fraction = int(round(true_plane)), true_plane - round(true_plane)
    neighbour = winner + (1 if fraction > 0 else -1)
    expected = 1 / (inverse[winner] + abs(fraction) * (inverse[neighbour] - inverse[winner]))
    np.testing.assert_allclose(depth, expected, **tolerance("depth", "float32"))


def assert_reduction_of(volume, state, index):
    """The backend's reduction state equals the reference reduction of its own volume exactly."""
    from ibmgpu.kernels.numpy import sweep as reference

    expected_state, expected_index = reference.new_winner_state(*volume.shape[1:])
    for plane, costs in enumerate(volume):
        reference.winner_update(expected_state, expected_index, costs, plane)
    assert np.array_equal(index, expected_index)
    np.testing.assert_array_equal(state, expected_state)


@pytest.mark.parametrize("cost", ["sssd", "ssad", "sncc"])
def test_cost_is_minimal_at_the_true_plane(textured, cost):
    """Noise-free textured renders: the winning plane is the one nearest the true depth (or its neighbour).

    Pixels within 7 px of the silhouette are left out (the limb is foreshortened and partly hidden from the other
    views). The texture varies at the 5 px window's scale: with the default, smoother texture a window holds a
    near-linear ramp whose correlation is ~1 at many shifts (SNCC measured 0.67 within one plane there).
    """
    truth = textured.views.depths[0]
    near, far = float(np.nanmin(truth)) * 0.95, float(np.nanmax(truth)) * 1.05
    depths = plane_depths(near, far, 48)
    result = plane_sweep(
        textured.cameras,
        list(textured.images),
        ref=0,
        sources=[1, 23],
        depths=depths,
        cost=cost,
        window=5,
        keep_volume=True,
    )
    inner = cv2.erode(textured.masks[0].astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    true_index = np.abs(1 / depths[:, None, None] - 1 / truth[None]).argmin(axis=0)
    best = np.argmin(result.volume, axis=0)
    share = np.mean(np.abs(best - true_index)[inner] <= 1)
    error = np.abs(result.depth - truth)[inner] / truth[inner]
    print(f"winner within one plane of the truth: {share:.4f}; relative depth error median {np.median(error):.5f}")
    assert share >= 0.99
    assert np.median(error) < 0.005


def _pair(shared_data, name):
    if name == "tsukuba":
        folder, left, right, truth, scale, max_disparity = (
            "middlebury2001_tsukuba",
            "im3.png",
            "im4.png",
            "disp3.pgm",
            16,
            16,
        )
    else:
        folder, left, right, truth, scale, max_disparity = (
            "middlebury2003_teddy",
            "im2.png",
            "im6.png",
            "disp2.pgm",
            4,
            64,
        )
    root = shared_data / folder
    L, R = (cv2.imread(str(root / f))[:, :, ::-1].copy() for f in (left, right))
    return L, R, cv2.imread(str(root / truth), cv2.IMREAD_UNCHANGED).astype(float) / scale, max_disparity


def _bad(disparity, truth):
    known = truth > 0
    return float(np.mean((~np.isfinite(disparity) | (np.abs(disparity - truth) > 1))[known]))


def _sgbm_rate(L, R, truth, max_disparity):
    """The peer: OpenCV's semi-global block matching (5 x 5 blocks, Hirschmueller's 8 paths) on the same pair,
    scored like ours (pixels it leaves without a disparity count as bad); ~50 ms."""
    grey_l, grey_r = (cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) for image in (L, R))
    sgbm = cv2.StereoSGBM_create(
        0, 16 * int(np.ceil((max_disparity + 1) / 16)), 5, P1=8 * 25, P2=32 * 25, mode=cv2.STEREO_SGBM_MODE_HH
    )
    disparity = sgbm.compute(grey_l, grey_r).astype(float) / 16
    return _bad(np.where(disparity > 0, disparity, np.nan), truth)


@pytest.mark.parametrize("name", ["tsukuba", "teddy"])
def test_middlebury_pairs_against_sgbm(shared_data, name):
    """Winner-take-all over a window, no smoothness term, against SGBM (a smoothness term over 8 paths) on the
    ground truth. Teddy's slanted, textured planes favour SNCC: it beats SGBM there. Tsukuba's large untextured
    regions need smoothness: a local matcher stays within 1.6 x SGBM's rate (measured 15.9 % against 10.5 %);
    test_semi_global_aggregation_closes_the_gap_to_sgbm adds the smoothness term."""
    L, R, truth, max_disparity = _pair(shared_data, name)
    rates = {}
    for cost in ("sssd", "ssad", "sncc"):
        for window in (5, 9):
            disparity = disparity_sweep(L, R, np.arange(1, max_disparity + 1.0), cost=cost, window=window)
            rates[f"{cost} w{window}"] = _bad(disparity, truth)
    rates["opencv sgbm"] = sgbm = _sgbm_rate(L, R, truth, max_disparity)
    print(name, {k: round(100 * v, 1) for k, v in rates.items()})
    if name == "teddy":
        assert rates["sncc w9"] < sgbm
    else:
        assert rates["sncc w9"] <= 1.6 * sgbm


@pytest.mark.parametrize("name", ["tsukuba", "teddy"])
def test_semi_global_aggregation_closes_the_gap_to_sgbm(shared_data, name):
    """What closes the tsukuba gap: a smoothness term over the SNCC volume (Hirschmüller's aggregation, 8 paths).
    p1, p2 = 0.2, 2.0 (1 - NCC units) were picked from two settings tried on these pairs (0.1/1.0 gave 11.4 % and
    19.7 %): an indication, not a held-out result."""
    from ibmgpu.stereo import rectified_cameras, refine_winner, semi_global_aggregation

    L, R, truth, max_disparity = _pair(shared_data, name)
    height, width = L.shape[:2]
    depths = 1.0e3 / np.arange(1, max_disparity + 1.0)[::-1]
    sweep = plane_sweep(
        rectified_cameras(width, height), [L, R], ref=0, depths=depths, cost="sncc", window=5, keep_volume=True
    )
    depth, _, _ = refine_winner(semi_global_aggregation(sweep.volume, 0.2, 2.0), depths)
    rates = {"sncc w5": _bad(1.0e3 / sweep.depth, truth), "sncc w5 + sgm": _bad(1.0e3 / depth, truth)}
    option = plane_sweep(
        rectified_cameras(width, height), [L, R], ref=0, depths=depths, cost="sncc", window=5, smoothness=(0.2, 2.0)
    )
    np.testing.assert_array_equal(option.depth, depth)  # the pipeline's option is the same computation
    assert option.volume is None
    rates["opencv sgbm"] = sgbm = _sgbm_rate(L, R, truth, max_disparity)
    print(name, {k: round(100 * v, 1) for k, v in rates.items()})
    # as good as SGBM to half a percentage point (measured tsukuba 10.4 % against 10.5 %, teddy 19.3 % against 29.6 %)
    assert rates["sncc w5 + sgm"] < rates["sncc w5"] and rates["sncc w5 + sgm"] <= sgbm + 0.005


def test_semi_global_aggregation_is_exact_in_its_limits(rng):
    from ibmgpu.stereo import semi_global_aggregation

    volume = rng.random((6, 9, 11)).astype(np.float32)
    no_smoothness = semi_global_aggregation(volume, 0.0, 0.0)
    np.testing.assert_allclose(no_smoothness, 8 * volume, **tolerance("aggregated_cost", "float32"))
    # a fronto-parallel plane under heavy noise: winner-take-all fails, the aggregation finds it
    planes = np.abs(np.arange(10) - 4)[:, None, None] * 0.1
    noisy = (planes + rng.normal(scale=0.3, size=(10, 40, 40))).astype(np.float32)
    wta = np.mean(np.abs(noisy.argmin(axis=0) - 4) <= 1)
    sgm = np.mean(np.abs(semi_global_aggregation(noisy, 0.5, 2.0).argmin(axis=0) - 4) <= 1)
    print(f"winner within one plane of the truth: wta {wta:.3f}, sgm {sgm:.3f}")
    assert sgm > 0.9 and sgm > wta + 0.2
    with pytest.raises(ValueError, match="p1 <= p2"):
        semi_global_aggregation(volume, 1.0, 0.5)


@pytest.mark.parametrize("name", ["dinoSparseRing", "templeSparseRing"])
def test_fused_ring_points_lie_in_the_hull(shared_data, name):
    """Fused points from six neighbouring views lie in the conservative hull and in the published tight box, and
    cover most of that box."""
    scene = ibmgpu.load_scene(shared_data / name)
    masks = [threshold_silhouette(image) for image in scene.images]
    lo, hi = ibmgpu.silhouette_box(scene.cameras, masks, margin=0.02)
    grid = ibmgpu.VoxelGrid.from_bbox(lo, hi, 96)
    hull = ibmgpu.visual_hull(scene.cameras, masks, grid, conservative=True).occupancy
    images = list(scene.images)
    refs = [0, 1, 2, 3, 4, 5]
    maps = [
        plane_sweep(
            scene.cameras,
            images,
            ref=ref,
            sources=[(ref - 1) % 16, (ref + 1) % 16],
            depth_range=depth_range_of_box(scene.cameras[ref], lo, hi),
            n_planes=128,
            cost="sncc",
            window=9,
            masks=masks,
        )
        for ref in refs
    ]
    # a dense ring and fine depth sampling allow a strict agreement (0.1 % of the depth, ~0.6 mm)
    points, colours, reprojection = fuse_depth_maps(maps, images, min_agree=2, tolerance=0.001, min_confidence=0.2)
    index = grid.world_to_index(points)
    in_grid = np.all((index >= 0) & (index < np.array(grid.shape)), axis=1)
    inside = np.zeros(len(points), bool)
    inside[in_grid] = hull[tuple(index[in_grid].T)]
    print(
        f"{name}: {len(points)} fused points, {inside.mean():.4f} inside the conservative hull, median reprojection "
        f"{reprojection:.3f} px"
    )
    assert inside.mean() >= 0.95 and reprojection < 1.0 and colours.shape == points.shape
    # the published tight box (README.txt), grown by 1 % of its size for points on its faces (measured 99.99 % /
    # 99.93 % inside); six consecutive views (a third of the ring) see most of the object: the points' extent
    # (0.1 % .. 99.9 % quantiles) spans >= 75 % of the box on every axis (measured >= 80 % / 91 %)
    true_lo, true_hi = (np.array(corner) for corner in BOXES[name])
    size = true_hi - true_lo
    in_box = np.all((points >= true_lo - 0.01 * size) & (points <= true_hi + 0.01 * size), axis=1)
    span = (np.quantile(points, 0.999, axis=0) - np.quantile(points, 0.001, axis=0)) / size
    print(f"{name}: {in_box.mean():.5f} inside the published box; extent {np.round(span, 3)} of its size")
    assert in_box.mean() >= 0.99 and np.all(span >= 0.75)


def test_online_reduction_equals_the_volume_reduction(rng):
    """The tracker's WTA, parabola and confidence equal a direct computation on the whole volume."""
    from ibmgpu.stereo import refine_winner

    volume = rng.random((12, 7, 9)).astype(np.float32)
    volume[:, 0, 0] = np.inf  # nothing matched
    volume[3:5, 1, 1] = 0.0  # a tie: the first minimum wins
    depths = plane_depths(1.0, 3.0, 12)
    depth, best, confidence = refine_winner(volume, depths)
    index = np.argmin(volume, axis=0)
    assert np.isnan(depth[0, 0]) and index[1, 1] == 3
    inverse = 1 / depths
    expected_depth, expected_confidence = np.full((7, 9), np.nan), np.zeros((7, 9))  # (0, 0): NaN, 0
    for r in range(7):
        for c in range(9):
            if r == 0 and c == 0:
                continue
            i = index[r, c]
            masked = volume[:, r, c].copy()
            masked[max(i - 1, 0) : i + 2] = np.inf
            value = 1 - volume[i, r, c] / masked.min() if masked.min() > 0 else 0.0
            expected_confidence[r, c] = np.clip(value, 0, 1)
            offset = 0.0
            if 0 < i < 11:
                lo, mid, hi = volume[i - 1, r, c], volume[i, r, c], volume[i + 1, r, c]
                curvature = lo - 2 * mid + hi
                offset = np.clip(0.5 * (lo - hi) / curvature, -0.5, 0.5) if curvature > 0 else 0.0
            expected_depth[r, c] = 1 / (inverse[i] + offset * (inverse[1] - inverse[0]))
    np.testing.assert_allclose(confidence, expected_confidence, **tolerance("confidence", "float32"))
    np.testing.assert_allclose(depth, expected_depth, **tolerance("depth", "float32"))  # NaN at (0, 0) in both


class TestBadInput:
    def test_errors(self, textured):
        cameras, images = textured.cameras, list(textured.images)
        with pytest.raises(ValueError, match="ref must be a view index"):
            plane_sweep(cameras, images, ref=40, depth_range=(1, 2))
        with pytest.raises(ValueError, match="0 < near < far"):
            plane_sweep(cameras, images, ref=0, depth_range=(2, 1))
        with pytest.raises(ValueError, match="0 < near < far"):
            plane_sweep(cameras, images, ref=0, depth_range=(0, 1))
        with pytest.raises(ValueError, match="window must be an odd"):
            plane_sweep(cameras, images, ref=0, depth_range=(1, 2), window=4)
        with pytest.raises(ValueError, match="cost must be one of"):
            plane_sweep(cameras, images, ref=0, depth_range=(1, 2), cost="census")
        smaller = images.copy()
        smaller[3] = smaller[3][:-4]
        with pytest.raises(ValueError, match="image 3 is 120x86, its camera 120x90"):
            plane_sweep(cameras, smaller, ref=0, depth_range=(1, 2))
        ibmgpu.set_memory_budget(2_000_000)  # two views at 120x90: the scratch fits, a 64-plane volume does not
        try:
            options = dict(ref=0, sources=[1, 23], depth_range=(2.4, 3.1), n_planes=64)
            with pytest.raises(ibmgpu.MemoryBudgetError, match="plane sweep of 64 planes x 120x90 .volume kept"):
                plane_sweep(cameras, images, keep_volume=True, **options)
            on_the_fly = plane_sweep(cameras, images, **options)  # reduced plane by plane: fits
        finally:
            ibmgpu.set_memory_budget(None)
        # the same result as without a budget (the sphere's 12 % of the image has depths; SNCC none on the black)
        unlimited = plane_sweep(cameras, images, **options)
        np.testing.assert_array_equal(on_the_fly.depth, unlimited.depth)
        assert np.isfinite(unlimited.depth).mean() > 0.1

    @pytest.mark.parametrize("smoothness", [(1e300, 1e300), (0.1, 1e7), (2e6, 3e6)])
    def test_smoothness_beyond_float32_is_refused(self, smoothness):
        from ibmgpu.stereo import PlaneSweepOptions, semi_global_aggregation

        with pytest.raises(ibmgpu.errors.InputError, match=r"smoothness must be .*<= 1e\+06"):
            PlaneSweepOptions(smoothness=smoothness).validate()
        with pytest.raises(ibmgpu.errors.InputError, match=r"SGM needs"):
            semi_global_aggregation(np.zeros((3, 4, 4), np.float32), *smoothness)

    def test_sgm_memory_estimate_counts_the_measured_volumes(self, textured):
        from ibmgpu.stereo import SGM_VOLUMES

        cameras, images = textured.cameras, list(textured.images)
        volume = 64 * 120 * 90 * 4
        ibmgpu.set_memory_budget(int(5 * volume))  # four volumes fitted the old estimate; SGM needs six
        try:
            with pytest.raises(
                ibmgpu.MemoryBudgetError, match=r"use fewer planes \(n_planes\), a smaller window or image.*smoothness"
            ) as error:
                plane_sweep(cameras, images, ref=0, sources=[1, 23], depth_range=(2.4, 3.1), n_planes=64,
                            smoothness=(0.1, 0.5))  # fmt: skip
        finally:
            ibmgpu.set_memory_budget(None)
        assert SGM_VOLUMES == 6 and "shrink the box" not in str(error.value)

    def test_identical_cameras_are_named_not_the_plane_count(self, textured):
        cameras, images = list(textured.cameras), list(textured.images)
        with pytest.raises(ibmgpu.errors.InputError, match=r"identical to the reference, or the baseline is too small"):
            plane_sweep([cameras[0], cameras[0]], [images[0], images[0]], ref=0, depth_range=(2.4, 3.1), n_planes=8)
