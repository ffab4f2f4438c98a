"""Synthetic scenes with known truth, shared by tests and ``perf/``.

Analytic solids (signed distance functions) with a procedural colour texture, rendered by sphere tracing from
rings of cameras into images, masks and depth maps, with exact occupancy at voxel centres. Everything is
deterministic (no random numbers unless a seeded ``noise`` is asked for).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import Camera, look_at
from .errors import InputError
from .grid import Volume, VoxelGrid


class Solid:
    """A solid given by a signed distance function (negative inside, 1-Lipschitz)."""

    def sdf(self, X: np.ndarray) -> np.ndarray:
        """(...,) signed distance at world points X (..., 3)."""
        raise NotImplementedError

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) tight world box."""
        raise NotImplementedError

    def contains(self, X: np.ndarray) -> np.ndarray:
        """(...,) bool: the point is in the closed solid."""
        return self.sdf(X) <= 0.0

    def occupancy(self, grid: VoxelGrid) -> np.ndarray:
        """(nx, ny, nz) bool: exact occupancy of the voxel centres."""
        return self.contains(grid.centers())

    def normal(self, X: np.ndarray, eps: float = 1e-5) -> np.ndarray:
        """(..., 3) unit outward normals from central differences of the SDF."""
        offsets = np.eye(3) * eps
        gradient = np.stack([self.sdf(X + o) - self.sdf(X - o) for o in offsets], axis=-1)
        return gradient / np.maximum(np.linalg.norm(gradient, axis=-1, keepdims=True), 1e-12)


@dataclass(frozen=True)
class Sphere(Solid):
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.5

    def sdf(self, X):
        return np.linalg.norm(X - np.asarray(self.center), axis=-1) - self.radius

    def bbox(self):
        c = np.asarray(self.center, dtype=np.float64)
        return c - self.radius, c + self.radius


@dataclass(frozen=True)
class Box(Solid):
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    half_size: tuple[float, float, float] = (0.4, 0.3, 0.25)

    def sdf(self, X):
        q = np.abs(X - np.asarray(self.center)) - np.asarray(self.half_size)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(q.max(axis=-1), 0.0)

    def bbox(self):
        c, h = np.asarray(self.center, dtype=np.float64), np.asarray(self.half_size, dtype=np.float64)
        return c - h, c + h


@dataclass(frozen=True)
class Torus(Solid):
    """A torus around the z axis through ``center``."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    major_radius: float = 0.4
    minor_radius: float = 0.15

    def sdf(self, X):
        d = X - np.asarray(self.center)
        ring = np.hypot(d[..., 0], d[..., 1]) - self.major_radius
        return np.hypot(ring, d[..., 2]) - self.minor_radius

    def bbox(self):
        c = np.asarray(self.center, dtype=np.float64)
        r = self.major_radius + self.minor_radius
        return c - [r, r, self.minor_radius], c + [r, r, self.minor_radius]


@dataclass(frozen=True)
class DentedBox(Solid):
    """A box with a spherical dent in its top (+z) face: a concavity no silhouette shows, since the dent lies
    strictly inside the face's rim. (Its SDF ``max(box, -sphere)`` is a 1-Lipschitz bound, exact in sign.)"""

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    half_size: tuple[float, float, float] = (0.4, 0.4, 0.3)
    dent_radius: float = 0.28
    dent_depth: float = 0.18

    def _dent(self) -> Sphere:
        c = np.asarray(self.center, dtype=np.float64)
        top = c[2] + self.half_size[2]
        return Sphere((c[0], c[1], top + self.dent_radius - self.dent_depth), self.dent_radius)

    def sdf(self, X):
        return np.maximum(Box(self.center, self.half_size).sdf(X), -self._dent().sdf(X))

    def bbox(self):
        return Box(self.center, self.half_size).bbox()

    def dent_occupancy(self, grid: VoxelGrid) -> np.ndarray:
        """(nx, ny, nz) bool: voxel centres in the dent (inside the box, outside the solid)."""
        X = grid.centers()
        return (Box(self.center, self.half_size).sdf(X) <= 0) & ~self.contains(X)


SOLIDS = ("sphere", "box", "torus", "dented_box")


def solid_by_name(name: str) -> Solid:
    """One of the standard test solids (:data:`SOLIDS`), in its default size and place."""
    solids = {"sphere": Sphere, "box": Box, "torus": Torus, "dented_box": DentedBox}
    if name not in solids:
        raise InputError(f"unknown solid {name!r}; choose from {', '.join(SOLIDS)}")
    return solids[name]()


def texture(X: np.ndarray, frequency: float = 9.0) -> np.ndarray:
    """(..., 3) float64 RGB albedo in [0.1, 0.9] at world points: sinusoids along three skew directions, so every
    patch of every surface is textured (what photo-consistency and stereo need)."""
    directions = np.array([[1.0, 0.6, 0.3], [-0.4, 1.0, 0.7], [0.5, -0.7, 1.0]])
    phases = np.array([0.3, 1.7, 4.1])
    waves = np.sin(frequency * X @ directions.T + phases) * np.sin(0.61 * frequency * X @ directions[[1, 2, 0]].T)
    return 0.5 + 0.4 * waves


LIGHT_DIRECTION = np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87])


def ring_cameras(
    n_views: int,
    *,
    radius: float = 3.0,
    elevation_deg: float = 25.0,
    target=(0.0, 0.0, 0.0),
    width: int = 96,
    height: int = 72,
    focal: float | None = None,
    start_deg: float = 0.0,
) -> list[Camera]:
    """``n_views`` cameras evenly spaced on a horizontal circle around ``target``, looking at it (world z up).

    Args:
        radius: distance from the target; elevation_deg: angle above the target's horizontal plane.
        width, height: image size; focal: in pixels (default: the solid of radius 1 fills ~ 2/3 of the width).
    """
    if n_views < 1:
        raise InputError(f"n_views must be >= 1, got {n_views}")
    focal = focal if focal is not None else 0.66 * width * radius / 2.0
    K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    target = np.asarray(target, dtype=np.float64)
    elevation = np.radians(elevation_deg)
    cameras = []
    for azimuth in np.radians(start_deg) + 2 * np.pi * np.arange(n_views) / n_views:
        offset = radius * np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        R, t = look_at(target + offset, target, up=(0.0, 0.0, 1.0))
        cameras.append(Camera(K, R, t, width=width, height=height))
    return cameras


@dataclass
class SyntheticViews:
    """Renders of a solid.

    Attributes:
        images: (V, H, W, 3) uint8 RGB; masks: (V, H, W) bool (pixel centre ray hits the solid, conservatively);
        depths: (V, H, W) float32 camera-frame z of the first hit, NaN on background.
    """

    images: np.ndarray
    masks: np.ndarray
    depths: np.ndarray


def _pixel_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    directions_camera = np.linalg.solve(camera.K, pixels.T).T  # z = 1
    directions = directions_camera @ camera.R  # R^T d, as rows
    norms = np.linalg.norm(directions, axis=1)
    return directions / norms[:, None], 1.0 / norms  # unit world directions; depth per unit ray length


def sphere_trace(solid: Solid, origin: np.ndarray, directions: np.ndarray, *, max_steps: int = 300, eps: float = 1e-5):
    """Ray lengths to the first surface hit (inf for a miss). A ray counts as a hit when it comes within ``eps``
    of the surface, so masks err on the side of the object (a hull from them contains the solid)."""
    lo, hi = solid.bbox()
    centre, bound = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2 * 1.001
    # start on the bounding sphere
    oc = origin - centre
    b = directions @ oc
    disc = b * b - (oc @ oc - bound * bound)
    lengths = np.full(len(directions), np.inf)
    active = np.flatnonzero(disc > 0)
    t = np.maximum(-b[active] - np.sqrt(disc[active]), 0.0)
    t_far = -b[active] + np.sqrt(disc[active])
    for _ in range(max_steps):
        if active.size == 0:
            break
        distance = solid.sdf(origin + t[:, None] * directions[active])
        hit = distance < eps
        lengths[active[hit]] = t[hit]
        keep = ~hit & (t < t_far)
        active, t, t_far = active[keep], t[keep] + distance[keep], t_far[keep]
    return lengths


def render(
    solid: Solid,
    cameras: Sequence[Camera],
    *,
    background=(0, 0, 0),
    shading: bool = True,
    noise: float = 0.0,
    seed: int = 0,
    texture_frequency: float = 9.0,
) -> SyntheticViews:
    """Render ``solid`` from each camera (which needs an image size).

    Colour = texture albedo (:func:`texture` at ``texture_frequency``) times Lambertian shading under a fixed light
    (view-independent, so a matte surface point has one colour in every view); background pixels take
    ``background``. ``noise`` adds seeded Gaussian noise of that standard deviation (in 0..255 levels).
    """
    rng = np.random.default_rng(seed)
    images, masks, depths = [], [], []
    for camera in cameras:
        if camera.image_size is None:
            raise InputError("render needs cameras with an image size")
        directions, depth_per_length = _pixel_rays(camera)
        lengths = sphere_trace(solid, camera.center, directions)
        hit = np.isfinite(lengths)
        points = camera.center + lengths[hit, None] * directions[hit]
        colour = texture(points, texture_frequency)
        if shading:
            colour = colour * (0.35 + 0.65 * np.clip(solid.normal(points) @ LIGHT_DIRECTION, 0.0, 1.0))[:, None]
        rgb = np.tile(np.asarray(background, dtype=np.float64), (len(directions), 1))
        rgb[hit] = colour * 255.0
        if noise > 0:
            rgb += rng.normal(0.0, noise, rgb.shape)
        depth = np.full(len(directions), np.nan)
        depth[hit] = lengths[hit] * depth_per_length[hit]
        shape = (camera.height, camera.width)
        images.append(np.clip(np.round(rgb), 0, 255).astype(np.uint8).reshape(*shape, 3))
        masks.append(hit.reshape(shape))
        depths.append(depth.astype(np.float32).reshape(shape))
    return SyntheticViews(np.stack(images), np.stack(masks), np.stack(depths))


@dataclass
class SyntheticScene:
    """A solid, a camera ring and its renders: everything a test needs, with the truth."""

    solid: Solid
    cameras: list[Camera]
    views: SyntheticViews

    @property
    def images(self) -> np.ndarray:
        return self.views.images

    @property
    def masks(self) -> np.ndarray:
        return self.views.masks

    def grid(self, resolution: int, margin: float = 0.1) -> VoxelGrid:
        """A grid over the solid's box grown by ``margin`` of its size on each side."""
        lo, hi = self.solid.bbox()
        pad = margin * (hi - lo)
        return VoxelGrid.from_bbox(lo - pad, hi + pad, resolution)

    def write(self, folder: str | Path, *, masks: bool = True) -> Path:
        """Write a Middlebury-format scene folder (``synthetic_par.txt``, PNGs, optional ``masks/``) that
        :func:`ibmgpu.load_scene` reads."""
        import cv2

        from .io.middlebury import write_middlebury
        from .outputs import write_bytes

        folder = Path(folder)
        (folder / "masks").mkdir(parents=True, exist_ok=True) if masks else folder.mkdir(parents=True, exist_ok=True)
        names = [f"view{index:03d}.png" for index in range(len(self.cameras))]
        for name, image, mask in zip(names, self.views.images, self.views.masks, strict=True):
            write_bytes(folder / name, cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))[1].tobytes())
            if masks:
                write_bytes(folder / "masks" / name, cv2.imencode(".png", mask.astype(np.uint8) * 255)[1].tobytes())
        write_middlebury(folder / "synthetic_par.txt", self.cameras, names)
        return folder


def make_scene(
    solid: Solid | str = "sphere",
    n_views: int = 12,
    *,
    width: int = 96,
    height: int = 72,
    radius: float = 3.0,
    elevation_deg: float = 25.0,
    **render_options,
) -> SyntheticScene:
    """A ring of ``n_views`` cameras around ``solid`` (a :class:`Solid` or a name for :func:`solid_by_name`),
    rendered. Sized for CI by default (96x72)."""
    solid = solid_by_name(solid) if isinstance(solid, str) else solid
    lo, hi = solid.bbox()
    cameras = ring_cameras(
        n_views, radius=radius, elevation_deg=elevation_deg, target=(lo + hi) / 2, width=width, height=height
    )
    return SyntheticScene(solid, cameras, render(solid, cameras, **render_options))


def surface_accuracy(volume: Volume, solid: Solid, *, fraction: float = 0.9) -> dict[str, float]:
    """How close a reconstruction's surface lies to the analytic one (world units).

    The reconstruction's surface is its marching-cubes mesh; distances are ``|sdf|`` at the mesh vertices (exact
    for the sphere, box and torus; a lower bound for the dented box). Returns ``accuracy`` (the ``fraction``
    quantile of the distances, the Middlebury "90 % accuracy"), ``mean`` and ``max``.
    """
    mesh = volume.to_mesh()
    if len(mesh.vertices) == 0:
        raise InputError("the volume is empty: no surface to measure")
    distance = np.abs(solid.sdf(np.asarray(mesh.vertices)))
    return {
        "accuracy": float(np.quantile(distance, fraction)),
        "mean": float(distance.mean()),
        "max": float(distance.max()),
    }


def surface_samples(solid: Solid, spacing: float) -> np.ndarray:
    """(N, 3) points on the analytic surface about ``spacing`` apart: grid points within a spacing of it, moved
    along the normal by their signed distance (kept where that lands on the surface to 1e-3 spacing)."""
    lo, hi = (np.asarray(corner, dtype=np.float64) for corner in solid.bbox())
    shape = np.ceil((hi - lo) / spacing).astype(int) + 4
    X = VoxelGrid(lo - 2 * spacing, spacing, tuple(int(n) for n in shape)).centers().reshape(-1, 3)
    X = X[np.abs(solid.sdf(X)) < spacing]
    Y = X - solid.sdf(X)[:, None] * solid.normal(X)
    return Y[np.abs(solid.sdf(Y)) < 1e-3 * spacing]


def chamfer_distance(volume: Volume, solid: Solid, *, spacing: float | None = None) -> dict[str, float]:
    """Symmetric mean distance between a reconstruction's marching-cubes surface and the analytic one.

    ``to_truth``: mean ``|sdf|`` at the mesh vertices; ``to_reconstruction``: mean distance from analytic surface
    samples (``spacing`` apart, default half a voxel) to the nearest mesh vertex; ``chamfer``: their mean.
    """
    from scipy.spatial import cKDTree

    mesh = volume.to_mesh()
    if len(mesh.vertices) == 0:
        raise InputError("the volume is empty: no surface to measure")
    vertices = np.asarray(mesh.vertices)
    truth = surface_samples(solid, spacing or volume.grid.voxel_size / 2)
    to_truth = float(np.abs(solid.sdf(vertices)).mean())
    to_reconstruction = float(cKDTree(vertices).query(truth)[0].mean())
    return {"chamfer": (to_truth + to_reconstruction) / 2, "to_truth": to_truth, "to_reconstruction": to_reconstruction}
