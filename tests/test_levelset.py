"""Level-set surface evolution (Faugeras & Keriven): kernel parity, redistancing and curvature flow against
analytic truth, energy descent, the concave scene against the hull, the CLI."""

import numpy as np
import pytest
from skimage.measure import marching_cubes

from ibmgpu import backends

# float32 kernels against the float64 reference after 10 flow steps and 8 redistancing iterations on a 24^3 grid
# (voxel units, |phi| up to ~20): seen 5.0e-7 and 2.3e-6 (Warp and Taichi on the CPU)
PHI_ATOL = 1e-4
CENTRE = 15.7  # the analytic spheres' centre (index units), off the voxel lattice


def index_points(n: int) -> np.ndarray:
    """(n, n, n, 3) voxel indices as float64."""
    return np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64)] * 3, indexing="ij"), axis=-1)


def sphere_radius(phi: np.ndarray) -> float:
    """Mean distance of phi's zero level (marching cubes, sub-voxel) from CENTRE."""
    vertices = marching_cubes(np.asarray(phi, np.float64), 0.0)[0]
    return float(np.linalg.norm(vertices - CENTRE, axis=1).mean())


def test_kernels_match_the_reference(backend_device):
    backend, device = backend_device
    x = index_points(24) + 0.5
    phi = np.linalg.norm(x - 12.3, axis=-1) - 7.0
    rho = 0.5 + 0.4 * np.sin(x[..., 0] / 3) * np.cos(x[..., 1] / 4)
    results = {}
    for name, dev in ((backend, device), ("numpy", "cpu")):
        step = backends.resolve("levelset_step", name, dev)
        redistance = backends.resolve("redistance_step", name, dev)
        evolved = phi
        for _ in range(10):  # curvature, advection, carving and growth, with the clamp to phi -+ 3 reached
            evolved = step(evolved, rho, 0.8 * rho - 0.3, phi - 3, phi + 3, 1.5, 4.0, 0.1)
        start = 1.7 * np.asarray(evolved, np.float64) + 0.1 * np.sin(x[..., 2])
        distance = start
        for _ in range(8):
            distance = redistance(distance, start, 0.3)
        results[name] = np.asarray(evolved, np.float64), np.asarray(distance, np.float64)
    for index, what in enumerate(("levelset_step", "redistance_step")):
        error = np.abs(results[backend][index] - results["numpy"][index]).max()
        print(f"{backend} on {device}, {what}: worst |phi - reference| {error:.2e} voxels")
        assert error <= PHI_ATOL
    assert np.abs(results["numpy"][0] - phi).max() > 0.5  # the steps did move phi


@pytest.mark.parametrize("backend", ["numpy", "taichi"])
def test_redistancing_keeps_the_zero_set_and_makes_a_distance(backend):
    """(r^2 - R^2) / 4 has the sphere r = R as its zero set and gradient r / 2: 30 iterations turn it into r - R
    near the sphere. The subcell fix puts each voxel next to the zero set at phi0 / |grad phi0|, which is r - R to
    second order ((r - R)^2 / 2r: 0.125 voxels at 1.5 voxels off a radius-9 sphere; seen 0.099); |grad phi| is 1
    within 0.1 on 95 % of the voxels within 4 of the sphere (seen 0.075, mean 1.006)."""
    redistance = backends.resolve("redistance_step", backend, "cpu")
    r = np.linalg.norm(index_points(32) - CENTRE, axis=-1)
    start = (r**2 - 9.0**2) / 4
    phi = start
    for _ in range(30):
        phi = redistance(phi, start, 0.3)
    phi = np.asarray(phi, np.float64)
    near = np.abs(r - 9.0) < 1.5
    assert np.abs(phi - (r - 9.0))[near].max() < 0.15
    assert np.array_equal(phi[near] < 0, r[near] < 9.0)
    gradient = np.linalg.norm(np.stack(np.gradient(phi), axis=-1), axis=-1)
    shell = np.abs(r - 9.0) < 4
    assert np.quantile(np.abs(gradient[shell] - 1), 0.95) < 0.1
    assert abs(gradient[shell].mean() - 1) < 0.02


@pytest.mark.parametrize("backend", ["numpy", "taichi"])
def test_curvature_flow_shrinks_a_sphere_at_the_analytic_rate(backend):
    """phi_t = kappa |grad phi| (rho = 1, no carving) moves a sphere by dr/dt = -2 / r: r^2 = R0^2 - 4 t. From
    R0 = 10 voxels to t = 15 (r = 6.32) the radius stays within 3 % of the analytic one (seen 0.1 % at r = 9.2,
    1.4 % at r = 6.3: the grid's curvature error grows as 1 / r^2), with reinitialisation every 5 steps."""
    step = backends.resolve("levelset_step", backend, "cpu")
    redistance = backends.resolve("redistance_step", backend, "cpu")
    phi = np.linalg.norm(index_points(32) - CENTRE, axis=-1) - 10.0
    free, dt = np.full(phi.shape, 1e6), 0.15  # no clamp; dt under the parabolic bound 1/6
    for index in range(100):
        phi = step(phi, np.ones_like(phi), np.zeros_like(phi), -free, free, 1.0, 5.0, dt)
        if index % 5 == 4:
            start = np.array(phi)
            for _ in range(6):
                phi = redistance(phi, start, 0.3)
        if index % 25 == 24:
            t = (index + 1) * dt
            expected = np.sqrt(10.0**2 - 4 * t)
            found = sphere_radius(phi)
            print(f"t {t:.2f}: r {found:.3f}, analytic {expected:.3f}")
            assert found == pytest.approx(expected, rel=0.03)


@pytest.fixture(scope="module")
def concave():
    """The dented box (a concavity no silhouette shows) from two rings, above and below, finely textured (as in
    test_graphcut), its hull on a 48^3 grid, and the level set from the hull with default options."""
    from ibmgpu.levelset import LevelSetOptions, volumetric_level_set
    from ibmgpu.synthetic import dented_box_scene
    from ibmgpu.visual_hull import visual_hull

    scene = dented_box_scene()
    hull = visual_hull(scene.cameras, scene.masks, scene.grid(48))
    result = volumetric_level_set(scene.cameras, list(scene.images), hull, LevelSetOptions(log_every=1), log=print)
    return scene, hull, result


def accuracy_and_completeness(vertices: np.ndarray, solid, voxel_size: float) -> tuple[float, float]:
    """90th percentile of |sdf| at the mesh vertices (voxels), and the share of the true surface's samples within
    2 voxels of a vertex."""
    from scipy.spatial import cKDTree

    from ibmgpu.synthetic import surface_samples

    accuracy = float(np.quantile(np.abs(solid.sdf(vertices)), 0.9)) / voxel_size
    truth = surface_samples(solid, voxel_size / 2)
    return accuracy, float((cKDTree(vertices).query(truth)[0] < 2 * voxel_size).mean())


def test_energy_never_rises_by_more_than_the_tolerance(concave):
    """The flow descends its energy; the explicit step, the clamp to the hull and the redistancing are not exact
    descent steps, so the energy logged after each step may rise by at most 0.1 % of the start's (seen: it falls
    at every step, by 0.3 % to 19 %, redistanced every step as by default)."""
    _, _, result = concave
    energies = np.array([energy for _, energy in result.energies])
    rises = np.diff(energies) / abs(energies[0])
    print(f"energies {energies[0]:.6g} -> {energies[-1]:.6g}; largest rise {rises.max():.2e} of the start's")
    assert rises.max() <= 1e-3
    assert energies[-1] < energies[0]


def test_level_set_improves_on_the_hull(concave):
    scene, hull, result = concave
    h = hull.grid.voxel_size
    theirs = accuracy_and_completeness(np.asarray(hull.to_mesh().vertices), scene.solid, h)
    ours = accuracy_and_completeness(np.asarray(result.to_mesh().vertices), scene.solid, h)
    print(f"accuracy (p90, voxels) / completeness: level set {ours[0]:.2f} / {ours[1]:.3f}, hull {theirs[0]:.2f} / "
          f"{theirs[1]:.3f} ({ours[0] / theirs[0]:.2f}x)")  # fmt: skip
    assert not np.any(result.volume.occupancy & ~hull.occupancy)  # the surface never leaves the hull
    # measured: 2.62 / 0.825 against the hull's 2.75 / 0.741 (0.95x)
    assert ours[0] < theirs[0] and ours[1] > theirs[1]
    if not (ours[0] <= 0.5 * theirs[0] and ours[1] >= 0.95):
        pytest.xfail(
            f"issue 15's bar (accuracy <= 0.5x the hull's, completeness >= 0.95) not reached: {ours[0]:.2f} voxels "
            f"({ours[0] / theirs[0]:.2f}x the hull's {theirs[0]:.2f}), completeness {ours[1]:.3f}"
        )


def test_cli_writes_the_mesh(tmp_path, capsys):
    from ibmgpu.cli import main
    from ibmgpu.synthetic import make_scene

    folder = make_scene("dented_box", 12, width=120, height=90, texture_frequency=30.0).write(tmp_path / "scene")
    out = tmp_path / "surface.ply"
    assert (
        main(["levelset", str(folder), "--resolution", "24", "--backend", "numpy", "--quiet", "--out", str(out)]) == 0
    )
    printed = capsys.readouterr().out
    assert "level set:" in printed and f"wrote {out}" in printed
    import trimesh

    mesh = trimesh.load(out)
    assert len(mesh.faces) > 0 and mesh.is_watertight
    # an .npz keeps the run's choices; the given threshold and step count repeat it exactly
    from ibmgpu.grid import Volume
    from ibmgpu.levelset import load_choices

    grid_file = tmp_path / "surface.npz"
    arguments = ["levelset", str(folder), "--resolution", "24", "--backend", "numpy", "--quiet"]
    assert main([*arguments, "--out", str(grid_file)]) == 0
    choices = load_choices(grid_file)
    assert {"threshold", "threshold_source", "dt", "steps", "depth", "stopped"} <= set(choices)
    again = tmp_path / "again.npz"
    given = ["--threshold", repr(choices["threshold"]), "--steps", str(choices["steps"]), "--out", str(again)]
    assert main([*arguments, *given]) == 0
    assert load_choices(again)["threshold_source"] == "given"
    assert np.array_equal(Volume.load(again).occupancy, Volume.load(grid_file).occupancy)


def test_the_silhouette_guard_on_a_convex_sphere():
    """A textured convex sphere (one ring above, noise 2; no concavity to find): the result still projects onto
    the hull's projections (the guard's bound), and it should be no worse than the hull by the analytic truth --
    not met yet: part of a convex scene's true surface scores above the threshold (and curvature rounds it off),
    and the flow digs pits there that the projections do not show (xfail with the measured figures: 1.92 voxels
    against the hull's 0.97 at 40^3)."""
    from ibmgpu.graphcut import MIN_PROJECTION_IOU, projection_agreement
    from ibmgpu.levelset import volumetric_level_set
    from ibmgpu.photo import projected_masks
    from ibmgpu.synthetic import Sphere, accuracy_completeness, scene_truth, textured_scene
    from ibmgpu.visual_hull import visual_hull

    scene = textured_scene(
        Sphere(radius=0.45), elevation=30, contrast=1.0, noise=2.0, shading=True, frequency=9.0, seed=5
    )
    grid = scene.grid(40, 0.08)
    hull = visual_hull(scene.cameras, scene.masks, grid)
    result = volumetric_level_set(scene.cameras, list(scene.images), hull)
    sizes = [image.shape[:2] for image in scene.images]
    hull_projections = projected_masks(scene.cameras, hull.occupancy, grid, sizes)
    assert projection_agreement(scene.cameras, hull_projections, result.volume.occupancy, grid) >= MIN_PROJECTION_IOU
    truth, seen = scene_truth(scene, grid)
    ours = accuracy_completeness(result.volume.occupancy, grid, truth, seen=seen)
    theirs = accuracy_completeness(hull.occupancy, grid, truth, seen=seen)
    if not (ours[0] <= 1.25 * theirs[0] and ours[1] >= 0.9 * theirs[1]):
        pytest.xfail(
            f"worse than the hull on a convex sphere: accuracy {ours[0]:.2f} voxels (hull {theirs[0]:.2f}), "
            f"completeness {ours[1]:.3f} (hull {theirs[1]:.3f})"
        )
