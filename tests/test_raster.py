"""Visibility by rasterization: kernel parity, coverage and depth against analytic truth (a triangle, a cube, a
closed icosphere covering every centre of its silhouette exactly once), occlusion, bad input, and the users
(visibility, vertex colours, silhouette IoU)."""

from dataclasses import dataclass

import numpy as np
import pytest
import trimesh
from ibmgpu.kernels.numpy.raster import covered_pixels
from scipy.spatial import ConvexHull

from ibmgpu import Camera, backends
from ibmgpu.camera import look_at
from ibmgpu.errors import InputError
from ibmgpu.synthetic import Solid, Sphere, make_scene, texture

from .tolerances import tolerance

WIDTH, HEIGHT = 64, 48
K = np.array([[60.0, 0, 31.7], [0, 60.0, 23.3], [0, 0, 1]])
# the depths of the float32 kernels against the float64 reference: 1 / z interpolated in float32 (a few ulps)
DEPTH = tolerance("depth", "float32")
SNAP = 0.5 / 256  # the kernels move a vertex at most this far (pixels) when they snap it


def camera_at(center, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), k=K, size=(WIDTH, HEIGHT)) -> Camera:
    R, t = look_at(center, target, up)
    return Camera(k, R, t, width=size[0], height=size[1])


def rasterize(backend, device, cameras, vertices, faces, size=(WIDTH, HEIGHT)):
    P = np.stack([c.P for c in cameras])
    depth, face = backends.resolve("rasterize", backend, device)(P, vertices, faces, size[1], size[0])
    return np.asarray(depth, np.float64), np.asarray(face)


def pixel_centres(height=HEIGHT, width=WIDTH) -> np.ndarray:
    """(H, W, 2) (u, v) of every pixel centre."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([u, v], axis=-1)


def distance_to_segments(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(...,) distance (pixels) from each point to the nearest edge of a closed polygon (M, 2)."""
    best = np.full(points.shape[:-1], np.inf)
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
        s = np.clip(np.sum((points - a) * (b - a), axis=-1) / np.sum((b - a) ** 2), 0, 1)
        best = np.minimum(best, np.linalg.norm(points - (a + s[..., None] * (b - a)), axis=-1))
    return best


def inside_convex(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Whether each point lies strictly inside the convex polygon (M, 2) (either orientation)."""
    sides = []
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
        sides.append((b[0] - a[0]) * (points[..., 1] - a[1]) - (b[1] - a[1]) * (points[..., 0] - a[0]))
    sides = np.stack(sides)
    return np.all(sides > 0, axis=0) | np.all(sides < 0, axis=0)


def polygon_area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def parity_scene():
    """Random triangles in front of three cameras, a closed icosphere (shared edges), a background triangle larger
    than every image, a duplicated face (an exact depth tie), and faces the contract skips: degenerate, behind the
    camera, crossing the near plane."""
    rng = np.random.default_rng(7)
    centres = rng.uniform([-1.2, -0.9, -1.0], [1.2, 0.9, 1.0], (300, 1, 3))
    random_vertices = (centres + rng.normal(0, 0.25, (300, 3, 3))).reshape(-1, 3)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.6)
    parts = [random_vertices, sphere.vertices + [0.3, 0.1, 0.2]]
    parts.append([[-50.0, -50, -3], [50, -50, -3], [0, 60, -3]])  # background, behind everything
    parts.append([[0.1, 0.1, 0.5], [0.1, 0.1, 0.5], [0.4, 0.2, 0.5]])  # degenerate
    parts.append([[0, 0, 9.0], [1, 0, 9], [0, 1, 9]])  # behind camera 0 (at z = 4.5 looking at -z)
    parts.append([[0, 0, 4.0], [0.5, 0, 5], [0, 0.5, 4]])  # crosses camera 0's near plane
    offsets = np.cumsum([0] + [len(p) for p in parts])
    vertices = np.vstack(parts)
    faces = [np.arange(900).reshape(-1, 3), sphere.faces + offsets[1]]
    faces += [offsets[k] + np.array([[0, 1, 2]]) for k in (2, 3, 4, 5)]
    faces = np.vstack(faces + [faces[0][:5]])  # the first five random faces again: exact ties
    cameras = [camera_at([0.3, 0.4, 4.5]), camera_at([3.5, -1.0, 2.5]), camera_at([-2.0, 2.0, 3.5])]
    return cameras, vertices, faces.astype(np.int32)


def test_kernel_matches_the_reference(backend_device):
    """Coverage exactly (vertices are snapped in float64 and tested with integer edge functions in every backend);
    the face where the float32 depth breaks a near-tie the other way (counted: seen 0 of ~6000 covered pixels);
    the depth to float32 tolerance."""
    backend, device = backend_device
    cameras, vertices, faces = parity_scene()
    depth_ref, face_ref = rasterize("numpy", "cpu", cameras, vertices, faces)
    depth, face = rasterize(backend, device, cameras, vertices, faces)
    covered = face_ref >= 0
    assert np.array_equal(face >= 0, covered)
    assert np.all(np.isinf(depth[~covered])) and np.all(np.isinf(depth_ref[~covered]))
    error = np.abs(depth[covered] - depth_ref[covered]) / depth_ref[covered]
    differ = face != face_ref
    print(f"{backend} on {device}: worst relative depth error {error.max():.2e}, {differ.sum()} faces differ of "
          f"{covered.sum()} covered pixels")  # fmt: skip
    np.testing.assert_allclose(depth[covered], depth_ref[covered], **DEPTH)
    assert differ.sum() <= 1e-3 * covered.sum()
    # the duplicated faces tie exactly in every backend: the smaller index wins
    n_faces = len(faces)
    assert not np.any(np.isin(face, np.arange(n_faces - 5, n_faces)))
    assert np.any(np.isin(face_ref, np.arange(5)))
    # the skipped faces never show, the background does
    background = len(faces) - 5 - 4
    assert not np.any(np.isin(face_ref, [background + 1, background + 2, background + 3]))
    assert np.count_nonzero(face_ref == background) > 0.2 * face_ref.size


def test_the_reference_gives_the_same_buffers_in_small_chunks(monkeypatch):
    """The reference's chunking (triangles' boxes cut into bands of rows, chunks of pairs) changes nothing."""
    from ibmgpu.kernels.numpy import raster

    cameras, vertices, faces = parity_scene()
    whole = rasterize("numpy", "cpu", cameras, vertices, faces)
    monkeypatch.setattr(raster, "CANDIDATES_PER_CHUNK", 50)  # the background triangle: ~60 bands per view
    banded = rasterize("numpy", "cpu", cameras, vertices, faces)
    assert np.array_equal(whole[0], banded[0]) and np.array_equal(whole[1], banded[1])


def test_one_triangle_covers_its_projection_at_the_plane_depth():
    """Coverage: the pixel centres inside the exact projected triangle, except centres within the snap distance
    of an edge; the count within the boundary pixels of the analytic area; depth: the ray-plane intersection."""
    camera = camera_at([0.0, 0.0, 3.0], up=(0.0, -1.0, 0.0))
    triangle = np.array([[-0.6, -0.4, 0.2], [0.5, -0.3, -0.3], [0.1, 0.55, 0.4]])
    depth, face = rasterize("numpy", "cpu", [camera], triangle, np.array([[0, 1, 2]]))
    projected = camera.project(triangle)[0]
    centres = pixel_centres()
    truth = inside_convex(centres, projected)
    differ = (face[0] == 0) != truth
    assert np.all(distance_to_segments(centres[differ], projected) <= 2 * SNAP)
    assert abs(np.count_nonzero(face[0] == 0) - polygon_area(projected)) <= np.sum(
        np.linalg.norm(projected - np.roll(projected, -1, axis=0), axis=1)
    )
    # the ray through pixel (u, v) is x_cam = z K^-1 (u, v, 1); the plane n . x_cam = c in the camera's frame
    corners = triangle @ camera.R.T + camera.t
    normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
    rays = np.concatenate([centres, np.ones(centres.shape[:-1] + (1,))], axis=-1) @ np.linalg.inv(camera.K).T
    plane_depth = (normal @ corners[0]) / (rays @ normal)
    hit = face[0] == 0
    # snapping moves each vertex by <= SNAP pixels (in u and v), so the snapped plane is off by at most about that
    # shift times the depth's screen gradient (here ~0.04 world units per pixel: 3e-5 relative)
    slope = np.hypot(*np.gradient(plane_depth))[hit].max()
    np.testing.assert_allclose(depth[0][hit], plane_depth[hit], rtol=1e-12, atol=2 * np.sqrt(2) * SNAP * slope)
    assert np.all(np.isinf(depth[0][~hit]))


def box_depths(camera: Camera, half: float) -> np.ndarray:
    """(H, W) depth of the axis-aligned cube [-half, half]^3 along each pixel centre's ray (slab method), +inf
    where the ray misses it."""
    centres = pixel_centres()
    rays = np.concatenate([centres, np.ones(centres.shape[:-1] + (1,))], axis=-1) @ np.linalg.inv(camera.K).T
    directions = rays @ camera.R  # world directions whose camera-frame z is 1: the parameter is the depth
    with np.errstate(divide="ignore", invalid="ignore"):
        low = (-half - camera.center) / directions
        high = (half - camera.center) / directions
    near = np.max(np.minimum(low, high), axis=-1)
    far = np.min(np.maximum(low, high), axis=-1)
    return np.where(near <= far, near, np.inf)


def test_a_cube_covers_its_outline_at_the_true_depths():
    camera = camera_at([2.2, 1.7, 2.9], up=(0.0, 0.0, 1.0))
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    depth, face = rasterize("numpy", "cpu", [camera], cube.vertices, cube.faces)
    truth = box_depths(camera, 0.5)
    projected = camera.project(cube.vertices)[0]
    outline = projected[ConvexHull(projected).vertices]
    centres = pixel_centres()
    differ = (face[0] >= 0) != np.isfinite(truth)
    assert np.all(distance_to_segments(centres[differ], outline) <= 2 * SNAP)
    perimeter = np.sum(np.linalg.norm(outline - np.roll(outline, -1, axis=0), axis=1))
    assert abs(np.count_nonzero(face[0] >= 0) - polygon_area(outline)) <= perimeter
    both = (face[0] >= 0) & np.isfinite(truth)
    np.testing.assert_allclose(depth[0][both], truth[both], rtol=1e-4)


def test_a_cube_over_a_view_shows_its_faces_headlit():
    """Opaque: each covered pixel's grey is that of the cube face its ray hits (slab method), 40 + 200 |n . axis|;
    half opaque: the mean of that and the image; uncovered pixels keep the image."""
    from ibmgpu.raster import render_over_view

    camera = camera_at([2.2, 1.7, 2.9], up=(0.0, 0.0, 1.0))
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    image = np.random.default_rng(5).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    opaque = render_over_view(cube, camera, image, opacity=1.0, backend="numpy")
    half = render_over_view(cube, camera, image, opacity=0.5, backend="numpy")
    truth = box_depths(camera, 0.5)
    centres = pixel_centres()
    rays = np.concatenate([centres, np.ones(centres.shape[:-1] + (1,))], axis=-1) @ np.linalg.inv(camera.K).T
    points = camera.center + truth[..., None] * (rays @ camera.R)  # the ray's hit on the cube
    normal_axis = np.argmax(np.abs(points), axis=-1)  # the face it lies on: the coordinate at +-0.5
    grey = 40 + 200 * np.abs(camera.R[2][normal_axis])
    outline = camera.project(cube.vertices)[0][ConvexHull(camera.project(cube.vertices)[0]).vertices]
    inner = np.isfinite(truth) & (distance_to_segments(centres, outline) > 2 * SNAP)
    # away from the cube's outline and from its edges between faces (where the nearest face is a tie)
    second = np.sort(np.abs(points), axis=-1)[..., -2]
    away = inner & (second < 0.5 - 0.01)
    assert away.sum() > 200
    assert np.all(np.abs(opaque[away].astype(float) - grey[away, None]) <= 0.5)
    expected_half = 0.5 * image[away].astype(float) + 0.5 * grey[away, None]
    assert np.all(np.abs(half[away] - expected_half) <= 0.5)
    outside = ~np.isfinite(truth) & (distance_to_segments(centres, outline) > 2 * SNAP)
    assert np.array_equal(opaque[outside], image[outside])
    painted = np.tile(np.array([200, 30, 0], np.uint8), (len(cube.vertices), 1))
    assert np.all(render_over_view(cube, camera, image, colours=painted, opacity=1.0)[away] == [200, 30, 0])
    with pytest.raises(InputError, match="opacity"):
        render_over_view(cube, camera, image, opacity=1.5)
    with pytest.raises(InputError, match="colours must be"):
        render_over_view(cube, camera, image, colours=np.zeros((3, 3), np.uint8))


def front_facing(mesh, camera: Camera) -> np.ndarray:
    """(F,) bool: the outward face normal points toward the camera."""
    to_camera = camera.center - mesh.triangles_center
    return np.sum(mesh.face_normals * to_camera, axis=1) > 0


def test_a_closed_mesh_covers_each_centre_of_its_silhouette_exactly_once():
    """Counted over every (triangle, pixel) pair of the reference: the front faces cover each centre of the
    silhouette once, the back faces once again, nothing covers a centre twice from one side (no double coverage on
    shared edges and vertices) or leaves one out (no cracks)."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.9)
    for camera in (camera_at([0.2, 0.3, 2.6]), camera_at([1.9, -1.1, 1.2], up=(0.0, 0.0, 1.0))):
        front = front_facing(sphere, camera)
        counts = np.zeros((2, HEIGHT, WIDTH), np.int64)
        for ids, rows, cols, _ in covered_pixels(camera.P, sphere.vertices, sphere.faces, HEIGHT, WIDTH):
            np.add.at(counts, (np.where(front[ids], 0, 1), rows, cols), 1)
        silhouette = counts.sum(axis=0) > 0
        assert silhouette.sum() > 500
        assert np.all(counts[0][silhouette] == 1) and np.all(counts[1][silhouette] == 1)
        # the silhouette is the projected hull of the vertices
        projected = camera.project(sphere.vertices)[0]
        outline = projected[ConvexHull(projected).vertices]
        centres = pixel_centres()
        differ = silhouette != inside_convex(centres, outline)
        assert np.all(distance_to_segments(centres[differ], outline) <= 2 * SNAP)


def test_a_closed_mesh_shows_its_front_faces_in_every_backend(backend_device):
    backend, device = backend_device
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.9)
    cameras = [camera_at([0.2, 0.3, 2.6]), camera_at([1.9, -1.1, 1.2], up=(0.0, 0.0, 1.0))]
    _, face = rasterize(backend, device, cameras, sphere.vertices, sphere.faces)
    _, face_ref = rasterize("numpy", "cpu", cameras, sphere.vertices, sphere.faces)
    assert np.array_equal(face >= 0, face_ref >= 0)
    for view, camera in enumerate(cameras):
        shown = face[view][face[view] >= 0]
        assert np.all(front_facing(sphere, camera)[shown])


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_a_small_triangle_in_front_hides_a_big_one(backend, request):
    name = "numpy" if backend == "numpy" else backends.choose_backend("auto", "cpu", "rasterize")
    camera = camera_at([0.0, 0.0, 3.0], up=(0.0, -1.0, 0.0))
    big = np.array([[-3.0, -3.0, -1.0], [3.0, -3.0, -1.0], [0.0, 3.0, -1.0]])
    small = np.array([[-0.2, -0.2, 0.5], [0.25, -0.15, 0.5], [0.0, 0.3, 0.5]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])  # the big one first: the order must not matter
    depth, face = rasterize(name, "cpu", [camera], np.vstack([big, small]), faces)
    outline = camera.project(small)[0]
    hidden = inside_convex(pixel_centres(), outline)
    clear = distance_to_segments(pixel_centres(), outline) > 2 * SNAP  # (a centre on an edge: the tie rule decides)
    assert hidden.sum() > 20
    assert np.all(face[0][hidden] == 1) and np.all(face[0][~hidden & clear & (face[0] >= 0)] == 0)
    np.testing.assert_allclose(depth[0][hidden], 2.5, rtol=1e-6)
    np.testing.assert_allclose(depth[0][face[0] == 0], 4.0, rtol=1e-6)


def test_bad_input_is_refused():
    from ibmgpu.raster import render_depth_and_faces

    cameras = [camera_at([0.0, 0.0, 3.0])]
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(InputError, match="no faces"):
        render_depth_and_faces(cameras, (vertices, np.zeros((0, 3), np.int32)))
    with pytest.raises(InputError, match="face 0 has vertex indices \\[0, 1, 3\\] outside 0..2"):
        render_depth_and_faces(cameras, (vertices, [[0, 1, 3]]))
    with pytest.raises(InputError, match="outside"):
        render_depth_and_faces(cameras, (vertices, [[0, -1, 2]]))
    with pytest.raises(InputError, match="vertex 1 is not finite"):
        render_depth_and_faces(cameras, (np.array([[0.0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), [[0, 1, 2]]))
    with pytest.raises(InputError, match="vertex indices"):
        render_depth_and_faces(cameras, (vertices, [[0.0, 1.0, 2.0]]))
    with pytest.raises(InputError, match="trimesh.Trimesh or a \\(vertices, faces\\) pair"):
        render_depth_and_faces(cameras, vertices)
    with pytest.raises(InputError, match="one image size"):
        render_depth_and_faces([*cameras, camera_at([0.0, 0, 3], size=(32, 24))], (vertices, [[0, 1, 2]]))
    with pytest.raises(InputError, match="at least one view"):
        render_depth_and_faces([], (vertices, [[0, 1, 2]]))
    # degenerate faces are allowed and cover nothing
    raster = render_depth_and_faces(cameras, (vertices, [[0, 1, 1], [0, 2, 2]]), backend="numpy")
    assert not raster.covered.any() and np.all(np.isinf(raster.depth))


def test_the_memory_estimate_comes_first():
    from ibmgpu.errors import MemoryBudgetError
    from ibmgpu.memory import set_memory_budget
    from ibmgpu.raster import render_depth_and_faces

    set_memory_budget(1000)
    try:
        with pytest.raises(MemoryBudgetError, match="z-buffers of 1 views of 64x48"):
            render_depth_and_faces([camera_at([0.0, 0, 3])], trimesh.creation.icosphere(1), backend="numpy")
    finally:
        set_memory_budget(None)


def ray_hits_sphere(origins: np.ndarray, targets: np.ndarray, centre, radius: float) -> np.ndarray:
    """Whether the segment origin -> target crosses the sphere (each (N, 3))."""
    direction = targets - origins
    s = np.clip(np.sum((centre - origins) * direction, axis=1) / np.sum(direction**2, axis=1), 0, 1)
    closest = origins + s[:, None] * direction
    return np.linalg.norm(closest - centre, axis=1) < radius


def test_visibility_is_true_occlusion():
    """A big sphere partly hidden behind a small one: a vertex is seen when it faces the camera and the line to
    the camera misses the small sphere (both with a margin: the meshes are inscribed polyhedra)."""
    from ibmgpu.raster import vertex_visibility

    big = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    small = trimesh.creation.icosphere(subdivisions=2, radius=0.35)
    small.vertices += [0.2, 0.0, 1.5]
    mesh = trimesh.util.concatenate([big, small])
    camera = camera_at([0.3, 0.1, 4.0], size=(160, 120), k=np.array([[120.0, 0, 79.5], [0, 120, 59.5], [0, 0, 1]]))
    seen = vertex_visibility([camera], mesh, backend="numpy")[0][: len(big.vertices)]
    points = big.vertices
    to_camera = camera.center - points
    cosine = np.sum(to_camera * big.vertex_normals, axis=1) / np.linalg.norm(to_camera, axis=1)
    blocked_wide = ray_hits_sphere(points, np.repeat(camera.center[None], len(points), 0), small.center_mass, 0.37)
    blocked_narrow = ray_hits_sphere(points, np.repeat(camera.center[None], len(points), 0), small.center_mass, 0.31)
    clear = (cosine > 0.3) & ~blocked_wide  # (outline vertices of the polyhedron, cos up to ~0.2, may be off it)
    hidden = (cosine < -0.15) | blocked_narrow
    assert blocked_narrow.sum() > 20 and clear.sum() > 100
    assert np.all(seen[clear]) and not np.any(seen[hidden])


def test_visibility_agrees_with_ray_casting():
    """Against Embree (Open3D's RaycastingScene, the mesh's own triangles): a facing vertex is visible when the ray
    from the camera reaches it before anything else. Seen: 99.6-100 % agree on the facing vertices of each of
    three views; 0-2 vertices per view we call seen where the ray grazes the occluder first, the rest of the
    disagreements vertices we call hidden (their pixel centre falls on the occluder's outline)."""
    o3d = pytest.importorskip("open3d")
    from ibmgpu.raster import vertex_visibility

    big = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    small = trimesh.creation.icosphere(subdivisions=3, radius=0.35)
    small.vertices += [0.2, 0.0, 1.5]
    mesh = trimesh.util.concatenate([big, small])
    k = np.array([[240.0, 0, 159.5], [0, 240, 119.5], [0, 0, 1]])
    cameras = [camera_at(c, size=(320, 240), k=k) for c in ([0.3, 0.1, 4.0], [2.5, 0.5, 3.0], [-1.0, 3.0, 2.5])]
    seen = vertex_visibility(cameras, mesh, backend="numpy")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    for view, camera in enumerate(cameras):
        to_vertex = mesh.vertices - camera.center
        distance = np.linalg.norm(to_vertex, axis=1)
        rays = np.hstack([np.repeat(camera.center[None], len(distance), 0), to_vertex / distance[:, None]])
        reached = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy() >= distance - 1e-3
        cosine = -np.sum(to_vertex * mesh.vertex_normals, axis=1) / distance
        facing = cosine > 0.3
        agree = np.mean(seen[view][facing] == reached[facing])
        print(f"view {view}: {agree:.4f} agree, {np.sum(seen[view] & ~reached & facing)} seen but not reached")
        assert agree >= 0.98 and np.sum(seen[view] & ~reached & facing) <= 0.005 * facing.sum()


def test_vertex_colours_come_from_the_views_that_see_them():
    """Each view paints its whole image one colour: a vertex takes the colour of the views that see it, mixed by
    the cosines of its viewing angles; grey where none sees it."""
    from ibmgpu.raster import UNSEEN_COLOUR, visible_vertex_colours

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    cameras = [camera_at([4.0, 0.0, 0.0], up=(0.0, 0.0, 1.0)), camera_at([0.0, 4.0, 0.0], up=(0.0, 0.0, 1.0))]
    paints = np.array([[250, 0, 0], [0, 0, 250]], np.uint8)
    images = [np.broadcast_to(p, (HEIGHT, WIDTH, 3)).copy() for p in paints]
    colours = visible_vertex_colours(sphere, cameras, images, fill_unseen=False, backend="numpy").astype(np.float64)
    cosines = []
    for camera in cameras:
        to_camera = camera.center - sphere.vertices
        cosines.append(np.sum(to_camera * sphere.vertex_normals, axis=1) / np.linalg.norm(to_camera, axis=1))
    cosines = np.array(cosines)
    only_first = (cosines[0] > 0.3) & (cosines[1] < -0.3)
    both = (cosines[0] > 0.3) & (cosines[1] > 0.3)
    neither = (cosines[0] < -0.3) & (cosines[1] < -0.3)
    assert only_first.sum() > 50 and both.sum() > 20 and neither.sum() > 50
    assert np.all(colours[only_first] == paints[0])
    expected = (cosines[0, both, None] * paints[0] + cosines[1, both, None] * paints[1]) / (
        cosines[0, both] + cosines[1, both]
    )[:, None]
    assert np.abs(colours[both] - expected).max() <= 1.0
    assert np.all(colours[neither] == UNSEEN_COLOUR)
    # filled: an unseen vertex takes the colour of the nearest coloured one
    filled = visible_vertex_colours(sphere, cameras, images, backend="numpy")
    coloured = ~np.all(colours == UNSEEN_COLOUR, axis=1)
    assert np.array_equal(filled[coloured], colours[coloured])
    distances = np.linalg.norm(sphere.vertices[neither, None] - sphere.vertices[None, coloured], axis=2)
    nearest = colours[coloured][np.argmin(distances, axis=1)]
    assert np.array_equal(filled[neither], nearest)


@dataclass(frozen=True)
class TwoSpheres(Solid):
    """The union of two spheres (the synthetic renderer takes any signed distance)."""

    first: Sphere
    second: Sphere

    def sdf(self, X):
        return np.minimum(self.first.sdf(X), self.second.sdf(X))

    def bbox(self):
        (lo1, hi1), (lo2, hi2) = self.first.bbox(), self.second.bbox()
        return np.minimum(lo1, lo2), np.maximum(hi1, hi2)


def test_vertex_colours_match_the_true_albedo_despite_occlusion():
    """A small sphere hides part of a big one from some of 12 ring views (rendered by sphere tracing, unshaded: each
    image shows the albedo). The icospheres' vertices lie on the true spheres, so each coloured vertex must take its
    own albedo: seen p99 2.5 and max 15.6 levels. Ignoring occlusion (a tolerance no occluder exceeds) mixes in the
    occluder's colour: seen p90 22, max 154."""
    from ibmgpu.raster import UNSEEN_COLOUR, visible_vertex_colours

    solid = TwoSpheres(Sphere((0.0, 0.0, 0.0), 0.5), Sphere((0.75, 0.0, 0.0), 0.18))
    scene = make_scene(solid, 12, width=128, height=96, elevation_deg=10, shading=False, texture_frequency=3.0)
    big, small = trimesh.creation.icosphere(3, 0.5), trimesh.creation.icosphere(2, 0.18)
    small.vertices += [0.75, 0, 0]
    mesh = trimesh.util.concatenate([big, small])
    truth = texture(np.asarray(mesh.vertices), 3.0) * 255
    errors = {}
    for name, slack in (("visibility", None), ("no occlusion", 1e6)):
        colours = visible_vertex_colours(
            mesh, scene.cameras, scene.images, tolerance=slack, fill_unseen=False, backend="numpy"
        )
        coloured = ~np.all(colours == UNSEEN_COLOUR, axis=1)
        errors[name] = np.abs(colours - truth).max(axis=1)[coloured]
        print(name, coloured.sum(), "coloured, error p90 / p99 / max", np.quantile(errors[name], [0.9, 0.99]),
              errors[name].max())  # fmt: skip
    assert len(errors["visibility"]) > 0.8 * len(mesh.vertices)
    assert np.quantile(errors["visibility"], 0.99) <= 4 and errors["visibility"].max() <= 25
    assert np.quantile(errors["no occlusion"], 0.9) > 10  # the test tells visibility from its absence


def test_visibility_renders_each_image_size_apart():
    from ibmgpu.raster import vertex_visibility

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.8)
    wide = camera_at([0.0, 0.0, 3.0])
    narrow = camera_at([2.5, 0.0, 1.0], k=np.array([[40.0, 0, 15.5], [0, 40, 11.5], [0, 0, 1]]), size=(32, 24))
    together = vertex_visibility([wide, narrow, wide], sphere, backend="numpy")
    apart = [vertex_visibility([camera], sphere, backend="numpy")[0] for camera in (wide, narrow)]
    assert np.array_equal(together, np.stack([apart[0], apart[1], apart[0]]))
    assert 0 < together[1].sum() < len(sphere.vertices)


def sphere_outline(camera: Camera, centre, radius: float) -> np.ndarray:
    """(H, W) bool: the pixel centres whose rays pass within the sphere (the angle to its centre under asin(r / d))."""
    centres = pixel_centres()
    rays = np.concatenate([centres, np.ones(centres.shape[:-1] + (1,))], axis=-1) @ np.linalg.inv(camera.K).T @ camera.R
    to_centre = np.asarray(centre, np.float64) - camera.center
    cosine = rays @ to_centre / (np.linalg.norm(rays, axis=-1) * np.linalg.norm(to_centre))
    return cosine > np.cos(np.arcsin(radius / np.linalg.norm(to_centre)))


def test_silhouette_iou_against_the_true_outline():
    """Against the true sphere's outline the inscribed icosphere scores ~1 (it loses a part of the boundary ring);
    against the outline of a sphere of half the angular radius, seen on its axis, the area ratio ~1/4."""
    from ibmgpu.raster import silhouette_iou_of_mesh

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.8)
    cameras = [camera_at([0.0, 0.0, 3.0]), camera_at([2.0, 1.0, 2.0], target=(0.3, -0.2, 0.1))]  # off-axis: an ellipse
    iou = silhouette_iou_of_mesh(sphere, cameras, [sphere_outline(c, np.zeros(3), 0.8) for c in cameras])
    print("IoU with the true outlines", iou)
    assert iou.shape == (2,) and np.all(iou > 0.97)
    half = 3.0 * np.sin(np.arctan(np.tan(np.arcsin(0.8 / 3.0)) / 2))  # the radius whose outline is half as wide
    iou = silhouette_iou_of_mesh(sphere, cameras[:1], [sphere_outline(cameras[0], np.zeros(3), half)])
    assert iou[0] == pytest.approx(0.25, abs=0.03)
