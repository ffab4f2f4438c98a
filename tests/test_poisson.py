"""Screened Poisson reconstruction (ibmgpu.poisson): meshes of analytic point clouds against their analytic surfaces,
the data-chosen density trim, the depth maps' oriented normals, input errors and the missing-extra message.

The solver is Open3D, the optional extra ``ibmgpu[poisson]``, also in the test extra (so .ci/run installs it): a
test that needs it fails under CI when it does not load, and skips elsewhere saying so (``open3d`` fixture).
"""

from __future__ import annotations

import builtins
import sys

import numpy as np
import pytest

from ibmgpu.errors import BackendUnavailableError, InputError

from .scenes import unavailable


@pytest.fixture(scope="module")
def open3d():
    from ibmgpu.poisson import load_open3d

    try:
        return load_open3d()
    except BackendUnavailableError as error:
        unavailable(f"open3d, the optional extra ibmgpu[poisson], is not usable here: {error}")


def sphere_points(n: int, radius: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n seeded uniform points on a sphere of ``radius`` about the origin, and their outward unit normals."""
    directions = np.random.default_rng(seed).normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return radius * directions, directions


def torus_points(n: int, major: float, minor: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n seeded points on a torus about the z axis (uniform in its two angles), and their outward unit normals
    (the direction from the tube's centre circle)."""
    around, tube = np.random.default_rng(seed).uniform(0, 2 * np.pi, (2, n))
    ring = np.stack([np.cos(around), np.sin(around), np.zeros(n)], axis=1)
    normals = np.cos(tube)[:, None] * ring + np.sin(tube)[:, None] * np.array([0.0, 0.0, 1.0])
    return major * ring + minor * normals, normals


def test_a_sphere_gives_a_closed_sphere(open3d):
    """Analytic points and normals: every vertex within a quarter of the finest cell of the sphere (seen 0.07),
    a closed genus-0 surface (Euler number 2), nothing trimmed, and the enclosed volume within 1 % of 4/3 pi r^3."""
    from ibmgpu.poisson import poisson_mesh

    radius = 0.5
    points, normals = sphere_points(8000, radius, seed=3)
    lines = []
    mesh = poisson_mesh(points, normals, log=lines.append)
    choices = mesh.metadata["poisson"]
    error = np.abs(np.linalg.norm(mesh.vertices, axis=1) - radius) / choices["finest_cell"]
    print(lines, f"max |r - {radius}| {error.max():.3f} cells (cell {choices['finest_cell']:.4g})")
    assert lines[0].startswith("poisson: octree depth") and "density trim" in lines[1]
    assert error.max() <= 0.25
    assert mesh.is_watertight and mesh.euler_number == 2
    assert choices["vertices_removed"] == 0 and choices["density_quantile"] == 0
    assert abs(mesh.volume / (4 / 3 * np.pi * radius**3) - 1) <= 0.01


def test_a_torus_keeps_its_hole(open3d):
    """A torus (irregularly sampled: uniform in the angles, so the outer rim is sparser): closed, genus 1 (Euler
    number 0), every vertex within half a finest cell of the analytic surface (seen 0.18)."""
    from ibmgpu.poisson import poisson_mesh
    from ibmgpu.synthetic import Torus

    torus = Torus(major_radius=0.4, minor_radius=0.15)
    points, normals = torus_points(6000, 0.4, 0.15, seed=4)
    assert np.max(np.abs(torus.sdf(points))) < 1e-12  # the test's own points are on the surface it measures
    mesh = poisson_mesh(points, normals)
    cell = mesh.metadata["poisson"]["finest_cell"]
    error = np.abs(torus.sdf(np.asarray(mesh.vertices))) / cell
    print(f"max |sdf| {error.max():.3f} cells, p90 {np.quantile(error, 0.9):.3f}", mesh.metadata["poisson_notes"])
    assert error.max() <= 0.5
    assert mesh.is_watertight and mesh.euler_number == 0


def test_the_density_trim_removes_the_patch_over_a_hole(open3d):
    """A sphere with its cap above z = 0.3 unsampled: the solver closes it (vertices up to the pole, 0.18 from any
    point), the chosen trim removes that patch (kept vertices within the sampling's reach of a point) and a
    given density_quantile=0 keeps it."""
    from scipy.spatial import cKDTree

    from ibmgpu.poisson import poisson_mesh

    points, normals = sphere_points(8000, 0.5, seed=5)
    below = points[:, 2] < 0.3
    points, normals = points[below], normals[below]
    trimmed = poisson_mesh(points, normals)
    closed = poisson_mesh(points, normals, density_quantile=0)
    choices = trimmed.metadata["poisson"]
    far_trimmed = cKDTree(points).query(trimmed.vertices)[0].max()
    far_closed = cKDTree(points).query(closed.vertices)[0].max()
    print(choices, f"farthest vertex from a point: trimmed {far_trimmed:.4f}, untrimmed {far_closed:.4f}")
    assert choices["vertices_removed"] > 0 and 0 < choices["density_quantile"] < 0.2
    assert far_trimmed <= 1.5 * choices["support_distance"]
    assert far_closed >= 3 * choices["support_distance"]
    assert closed.metadata["poisson"]["vertices_removed"] == 0
    assert trimmed.vertices[:, 2].max() < 0.3 + choices["support_distance"] < closed.vertices[:, 2].max()


def test_a_plane_depth_map_has_the_plane_normal_towards_the_camera():
    """Every pixel of a tilted plane's depth map gets the plane's normal (to 1e-9), signed towards the camera;
    a pixel with no neighbour along an axis gets none."""
    from ibmgpu import Camera
    from ibmgpu.poisson import depth_map_normals
    from ibmgpu.stereo import DepthMap

    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    angle = 0.4
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    camera = Camera(K, R, np.array([0.1, -0.2, 3.0]), width=64, height=48)
    normal, offset = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0]), -0.4  # plane n.X = offset
    v, u = np.mgrid[0:48, 0:64]
    rays = camera.backproject(np.stack([u.ravel(), v.ravel()], 1), np.ones(u.size)) - camera.center  # depth 1
    depth = ((offset - normal @ camera.center) / (rays @ normal)).reshape(48, 64)
    assert np.all(depth > 0)
    depth[10, 20:] = np.nan  # pixels beside a gap take the one-sided tangent
    depth[30, 40] = np.nan
    depth[:, 0] = np.nan
    depth[5, [1, 3]] = np.nan  # (5, 2): no neighbour left or right
    depth_map = DepthMap(depth, np.zeros_like(depth), np.ones_like(depth), np.array([1.0]), 0, camera)  # float64
    normals = depth_map_normals(depth_map)
    towards = normal if normal @ camera.center > offset else -normal
    defined = np.isfinite(normals).all(axis=-1)
    assert not defined[5, 2] and not defined[10, 20] and not defined[:, 0].any()
    assert defined.sum() >= 0.9 * depth.size
    assert np.max(np.abs(normals[defined] - towards)) < 1e-9


def test_fused_points_get_their_maps_normals(torus_maps):
    """fuse_depth_maps's points, each with the normal of the map it came from: all found, the median angle to the
    analytic normal under 2 degrees (seen 1.1; a pixel's one-sided tangent at the silhouette costs ~5 degrees on a
    tube 5 pixels wide), every one on the outward side; a point on no map is refused."""
    from ibmgpu.poisson import oriented_points
    from ibmgpu.stereo import fuse_depth_maps

    torus, maps, images = torus_maps
    points, colours, _ = fuse_depth_maps(maps, images, tolerance=0.01, min_confidence=0, merge_spacing=0)
    lines = []
    oriented = oriented_points(points, maps, colors=colours, log=lines.append)
    cosine = np.sum(oriented.normals * torus.normal(oriented.points), axis=1)
    angle = np.degrees(np.arccos(np.clip(cosine, -1, 1)))
    print(lines, f"angle to the analytic normal: median {np.median(angle):.2f}, p90 {np.quantile(angle, 0.9):.2f}")
    assert len(oriented.points) == len(points) and np.array_equal(oriented.colors, colours)
    assert np.median(angle) < 2.0 and np.all(cosine > 0)
    assert set(np.unique(oriented.views)) <= {m.ref for m in maps}
    with pytest.raises(InputError, match="none of the 3 points lies on a pixel"):
        oriented_points(np.full((3, 3), 5.0), maps)
    half = oriented_points(np.vstack([points[:100], np.full((4, 3), 5.0)]), maps)
    assert len(half.points) == 100 and "4 left out" in half.notes[0]


def test_fused_stereo_points_mesh_to_the_torus(open3d, torus_maps):
    """The user's path (stereo --fuse poisson): fused points, merged, with their maps' normals -> poisson_mesh: a
    closed genus-1 mesh whose vertices lie
    within a tenth of a finest cell of the torus at the 90th percentile (seen 0.04) and half a cell at worst (seen
    0.13)."""
    from ibmgpu.poisson import poisson_mesh
    from ibmgpu.stereo import fuse_depth_maps

    torus, maps, images = torus_maps
    fused = fuse_depth_maps(maps, images, tolerance=0.01, min_confidence=0)  # merged, with the maps' normals
    points, colours, _ = fused
    has = np.isfinite(fused.normals).all(axis=1)
    mesh = poisson_mesh(points[has], fused.normals[has], colors=colours[has])
    cell = mesh.metadata["poisson"]["finest_cell"]
    error = np.abs(torus.sdf(np.asarray(mesh.vertices))) / cell
    print(mesh.metadata["poisson_notes"], f"|sdf| p90 {np.quantile(error, 0.9):.3f}, max {error.max():.3f} cells")
    assert np.quantile(error, 0.9) <= 0.1 and error.max() <= 0.5
    assert mesh.is_watertight and mesh.euler_number == 0
    assert mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)


@pytest.mark.parametrize(
    ("points", "normals", "options", "message"),
    [
        (np.zeros((0, 3)), np.zeros((0, 3)), {}, "at least 10 points"),
        (np.zeros((20, 2)), np.zeros((20, 2)), {}, r"points must be an \(N, 3\) array"),
        ("abc", np.zeros((20, 3)), {}, r"points must be an \(N, 3\) array"),
        (np.vstack([np.full((1, 3), np.nan), np.ones((19, 3))]), np.ones((20, 3)), {}, "points has 1 rows with NaN"),
        (np.ones((20, 3)), np.ones((19, 3)), {}, "normals has 19 rows but there are 20 points"),
        (np.ones((20, 3)), np.vstack([np.ones((19, 3)), [[np.inf, 0, 0]]]), {}, "normals has 1 rows with NaN"),
        (np.ones((20, 3)), np.zeros((20, 3)), {}, "normals has 20 zero rows"),
        (np.ones((20, 3)), np.ones((20, 3)), {"depth": 0}, "depth"),
        (np.ones((20, 3)), np.ones((20, 3)), {"depth": 7.5}, "depth"),
        (np.ones((20, 3)), np.ones((20, 3)), {"density_quantile": 1.0}, "density_quantile"),
        (np.ones((20, 3)), np.ones((20, 3)), {"scale": 0.5}, "scale"),
        (np.ones((20, 3)), np.ones((20, 3)), {"colors": np.ones((20, 3))}, "colors must be"),
        (np.ones((20, 3)), np.ones((20, 3)), {"log": "print"}, "log must be a function"),
    ],
)
def test_bad_input_is_refused_before_the_solver_starts(points, normals, options, message, monkeypatch):
    """Each bad input names itself; none reaches Open3D (whose absence here would say something else)."""
    from ibmgpu import poisson

    monkeypatch.setattr(poisson, "load_open3d", lambda: pytest.fail("the solver was reached"))
    with pytest.raises(InputError, match=message):
        poisson.poisson_mesh(points, normals, **options)


def test_the_memory_estimate_is_checked_before_the_solver_starts(monkeypatch):
    import ibmgpu
    from ibmgpu import poisson
    from ibmgpu.errors import MemoryBudgetError

    monkeypatch.setattr(poisson, "load_open3d", lambda: pytest.fail("the solver was reached"))
    points, normals = sphere_points(1000, 0.5, seed=7)
    ibmgpu.set_memory_budget(1000 * poisson.POISSON_BYTES_PER_POINT - 1)
    try:
        with pytest.raises(MemoryBudgetError, match="Poisson reconstruction of 1000 points needs about .*fewer points"):
            poisson.poisson_mesh(points, normals)
    finally:
        ibmgpu.set_memory_budget(None)


def test_coincident_points_and_a_trim_of_everything_are_refused(open3d):
    from ibmgpu.poisson import poisson_mesh

    with pytest.raises(InputError, match="the points all coincide"):
        poisson_mesh(np.ones((20, 3)), np.ones((20, 3)))
    points, normals = sphere_points(2000, 0.5, seed=8)
    with pytest.raises(InputError, match="leaves no face.*density_quantile=0"):
        poisson_mesh(points, normals, density_quantile=0.99999)


def test_without_open3d_the_message_names_the_extra(monkeypatch):
    from ibmgpu.poisson import load_open3d, poisson_mesh

    monkeypatch.setitem(sys.modules, "open3d", None)  # what `import open3d` meets when it is not installed
    points, normals = sphere_points(50, 0.5, seed=6)
    with pytest.raises(BackendUnavailableError, match=r'pip install "ibmgpu\[poisson\]"'):
        poisson_mesh(points, normals)
    with pytest.raises(BackendUnavailableError, match="needs Open3D, an optional extra"):
        load_open3d()


def test_an_open3d_that_does_not_load_names_the_system_library(monkeypatch):
    from ibmgpu.poisson import load_open3d

    real_import = builtins.__import__

    def failing_import(name, *args, **kwargs):
        if name == "open3d":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return real_import(name, *args, **kwargs)

    monkeypatch.delitem(sys.modules, "open3d", raising=False)
    monkeypatch.setattr(builtins, "__import__", failing_import)
    with pytest.raises(BackendUnavailableError, match="installed but does not load .*apt-get install libusb-1.0-0"):
        load_open3d()


def test_stereo_fuse_poisson_meshes_the_fused_points_nearer_the_truth_than_the_hull(open3d, tmp_path, capsys):
    """``ibmgpu stereo --fuse poisson`` on the dented box (12 views of 120 x 90, finely textured, masks given): the
    fused points' Poisson mesh lies nearer the true surface than the hull's mesh (seen: median 0.43 / p90 1.00
    voxels of the 32^3 grid against 1.09 / 3.91); its choices are printed."""
    import trimesh

    from ibmgpu.cli import main
    from ibmgpu.synthetic import make_scene

    scene = make_scene("dented_box", 12, width=120, height=90, texture_frequency=30.0)
    folder = scene.write(tmp_path / "scene")
    out = tmp_path / "poisson.ply"
    assert main(["stereo", str(folder), "--fuse", "poisson", "--planes", "64", "--quiet", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "fused points have a normal from their depth maps" in printed and "poisson: octree depth" in printed
    assert "fusion merged" in printed and f"wrote {out}" in printed
    assert main(["hull", str(folder), "--resolution", "32", "--quiet", "--out", str(tmp_path / "hull.ply")]) == 0
    voxel = scene.grid(32).voxel_size
    errors = {}
    for name in ("poisson", "hull"):
        mesh = trimesh.load(tmp_path / f"{name}.ply")
        errors[name] = np.abs(scene.solid.sdf(np.asarray(mesh.vertices))) / voxel
    print({name: (float(np.median(e)), float(np.quantile(e, 0.9))) for name, e in errors.items()})
    assert np.median(errors["poisson"]) < 0.6 * np.median(errors["hull"])
    assert np.quantile(errors["poisson"], 0.9) < np.quantile(errors["hull"], 0.9)
