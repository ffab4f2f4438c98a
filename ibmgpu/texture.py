"""Texture mapping: a mesh textured from the input views (a UV atlas baked from the photographs).

The steps, each one call in :func:`texture_mesh`:

1. **View selection** (after Lempitsky & Ivanov 2007, Waechter et al. 2014): the mesh is rendered into every view
   with the z-buffer (:func:`ibmgpu.raster.render_depth_and_faces`); a face is visible in a view when it owns
   pixels there (the unoccluded part of it, at the image's resolution). Its quality in the view is
   ``pixels * |cos| * sharpness`` (the pixels it owns, the cosine between its normal and the direction to the
   camera, and optionally the image gradient over those pixels against the views' typical one: large, frontal,
   unoccluded, sharp; :func:`face_view_quality`), the data cost ``1 - quality / best quality of the face`` (0 in
   its best view), infinite where it is not visible. Adjacent faces with different views pay ``smoothness`` times
   the shared edge's length over the median edge length (Potts). The labelling is solved by alpha-expansion
   (Boykov, Veksler & Zabih 2001; every move one PyMaxflow max-flow), from the best view of every face. Faces no
   view sees take the view of a neighbour (the smoothness term alone decides them).
2. **Atlas**: xatlas charts and packs the mesh; the atlas side comes from the data: as many texels as the faces own
   pixels in their chosen views (``texels_per_pixel``), over xatlas' packing efficiency, capped at
   ``max_atlas_size``; its memory (the texel buffers of the bake) is estimated first and refused over the budget.
3. **Seam levelling**: a gain per view and colour channel, least squares on the log colour ratios at the vertices
   shared by faces of different views, between the two views' samples of that vertex (where both see it); the view
   that textures the most faces is fixed (gain 1), a weak prior pulls every other view's gain to 1 (so views with
   no seam stay as they are). (The kernel takes an offset too; the fit leaves it 0: see :func:`level_seams`.)
   Then what is left at the seams (lighting that differs between views, which no exposure gain removes) is closed
   locally: an additive offset per (vertex, view), least squares at the seams and smooth along each view's patches
   (:func:`local_offsets`, after Waechter, Moehrle & Goesele 2014), interpolated over each face when baking.
4. **Baking**: every atlas texel whose centre lies in (or within ``TEXEL_REACH`` of) a face's UV triangle takes the
   face's world point at the texel's barycentric position (rasterised on the host, :func:`texel_faces`), coloured
   by the ``texel_colours`` kernel (bilinear sample in the face's view, levelled); the atlas is then dilated
   ``dilation`` texels beyond the charts so that bilinear filtering and mip-mapping read no background at the seams.

UV convention (OBJ, glTF through trimesh): u to the right, v up; texel (row, col) of an (H, W) atlas has its centre
at ``u = (col + 0.5) / W``, ``v = 1 - (row + 0.5) / H``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import backends
from .camera import Camera, stack_projections
from .errors import InputError
from .kernels.contract import NO_FACE, TEXTURE_GAIN
from .memory import check_allocation
from .raster import Raster, mesh_arrays, render_depth_and_faces, vertex_visibility
from .views import as_array, check_cameras, check_flag, check_number, check_per_view, common_image_size

INFEASIBLE = 1.0e9  # data cost of a view that does not see the face (no labelling move takes it)
EXPANSION_CYCLES = 5  # alpha-expansion stops after this many cycles over the views, or a cycle that gains nothing
PACKING_EFFICIENCY = 0.4  # texels of the charts' surface (area x density^2) over the atlas' (xatlas, padding 2): 0.39
# on the dino's 96^3 hull (60k faces), 0.55 on a 1280-face icosphere
BYTES_PER_TEXEL = 96  # the bake's buffers per atlas texel: face, barycentrics, world point, view, colour, atlas
TEXEL_REACH = 0.75  # texels: a texel centre this close to a UV triangle is baked from it (the texel's half-diagonal)
CHUNK_CANDIDATES = 1 << 21  # (face, texel) pairs tested at once by the UV rasterisation (~100 bytes each)
LEVELLING_PRIOR = 0.05  # weight of the prior log gain 0 against one seam sample's squared log difference
LEVELLING_DARKEST = 8.0  # seam samples darker than this (levels) in either view carry no gain evidence
LEVELLING_OUTLIER = 0.5  # a seam sample whose log ratio the first fit misses by more than this is left out
# local seam levelling (after the per-view gains): the weight of a (vertex, view) offset's difference along an edge of a
# face of that view, against one seam sample's colour difference; and the weight pulling every offset to 0
LOCAL_SMOOTHNESS = 1.0
LOCAL_PRIOR = 1.0e-3
LOCAL_OUTLIER = 60.0  # levels: a seam whose two views differ by more than this is a misregistration, not exposure
DEGENERATE_AREA = 1.0e-12  # a face of less area than this times the squared bounding-box diagonal is degenerate
SEAM_EXTENSIONS = (".glb", ".obj")


@dataclass(frozen=True)
class TextureOptions:
    """Tunables of :func:`texture_mesh`.

    Attributes:
        smoothness: Potts weight (unitless, data costs are in [0, 1]) of two adjacent faces textured from different
            views, per median edge length of their shared edge.
        sharpness: weigh each view's quality by its image gradient over the face (:func:`face_view_quality`).
            Off by default: on the synthetic sphere test it lowered the held-out view's PSNR from 43.2 to 41.8 dB,
            since a gradient grows with foreshortening and so rewards oblique views; it does steer faces away from a
            blurred view.
        level_seams: fit and apply the per-view gain and offset before baking.
        level_locally: then also offsets per (vertex, view) that close what is left at each seam, smooth inside each
            view's patches (:func:`local_offsets`; with ``level_seams``).
        texels_per_pixel: texels per image pixel the faces own in their chosen views, when choosing the size.
        max_atlas_size: the chosen side's cap (texels).
        padding: texels between xatlas' charts.
        dilation: texels the charts' colours are grown by (at most ``padding`` + 2 makes gaps vanish).
        drop_degenerate: remove zero-area faces first (else they are an error).
    """

    smoothness: float = 0.5
    sharpness: bool = False
    level_seams: bool = True
    level_locally: bool = True
    texels_per_pixel: float = 1.0
    max_atlas_size: int = 4096
    padding: int = 2
    dilation: int = 4
    drop_degenerate: bool = False

    def validate(self) -> TextureOptions:
        check_number(self.smoothness, "smoothness", at_least=0)
        check_flag(self.level_seams, "level_seams")
        check_flag(self.level_locally, "level_locally")
        check_flag(self.sharpness, "sharpness")
        check_flag(self.drop_degenerate, "drop_degenerate")
        check_number(self.texels_per_pixel, "texels_per_pixel", above=0)
        for name in ("max_atlas_size", "padding", "dilation"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 0:
                raise InputError(f"{name} must be a whole number >= 0, got {value!r}")
        if not 16 <= self.max_atlas_size <= 32768:
            raise InputError(f"max_atlas_size must be 16..32768 texels, got {self.max_atlas_size}")
        return self


@dataclass
class TexturedMesh:
    """A textured mesh and how it was made.

    Attributes:
        mesh: ``trimesh.Trimesh`` with ``TextureVisuals`` (vertices split along the atlas' seams: xatlas' mapping).
        uv: (N', 2) float64 texture coordinates of ``mesh``'s vertices (module docstring's convention).
        atlas: (S, S, 3) uint8 RGB atlas image, row 0 at the top (v = 1).
        labels: (F,) int32 the view each face of the input mesh is textured from (faces in the input's order).
        gains: (V, 3, 2) float64 per view and channel the gain and offset of the seam levelling.
        report: the choices made (atlas size and why, faces per view, unseen faces, labelling energy, seams).
    """

    mesh: object
    uv: np.ndarray
    atlas: np.ndarray
    labels: np.ndarray
    gains: np.ndarray
    report: dict = field(default_factory=dict)


# ---- input ------------------------------------------------------------------------------------------------------


def _checked_mesh(mesh, drop_degenerate: bool):
    """A ``trimesh.Trimesh`` of the input (not processed: vertices and face order kept), its degenerate faces
    removed when asked, else refused."""
    import trimesh

    vertices, faces = mesh_arrays(mesh)
    corners = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    diagonal = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    degenerate = area <= DEGENERATE_AREA * max(diagonal, 1e-300) ** 2
    if degenerate.any():
        if degenerate.all():
            raise InputError(f"all {len(faces)} faces of the mesh are degenerate (zero area): nothing to texture")
        if not drop_degenerate:
            raise InputError(
                f"the mesh has {int(degenerate.sum())} degenerate (zero-area) faces, e.g. face "
                f"{int(np.flatnonzero(degenerate)[0])}; remove them (mesh.update_faces(mesh.nondegenerate_faces())) "
                f"or pass drop_degenerate=True"
            )
        faces = faces[~degenerate]
    return trimesh.Trimesh(vertices, faces, process=False), int(degenerate.sum())


def _stack_images(cameras: Sequence[Camera], images) -> np.ndarray:
    width, height = common_image_size(cameras, "texture mapping")
    check_per_view(images, "images", len(cameras))
    check_allocation(len(cameras) * height * width * 3, f"{len(cameras)} images of {width}x{height}")
    stacked = np.empty((len(cameras), height, width, 3), np.uint8)
    for view in range(len(cameras)):
        image = as_array(images[view], f"image {view}")
        if image.dtype != np.uint8 or image.shape != (height, width, 3):
            raise InputError(f"image {view} is {image.dtype} {image.shape}; its camera needs ({height}, {width}, 3) "
                             "uint8 RGB")  # fmt: skip
        stacked[view] = image
    return stacked


# ---- 1. view selection ------------------------------------------------------------------------------------------


def face_view_quality(
    mesh, cameras: Sequence[Camera], raster: Raster, images: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(V, F) int64 pixels each face owns in each view's z-buffer, and (V, F) float64 quality
    ``pixels * |cos| * sharpness``: the cosine between the face normal and the direction from its centroid to the
    camera, and (with ``images`` (V, H, W, 3) uint8) ``sharpness = (g + G) / (2 G)`` where g is the mean grey-level
    gradient magnitude (Sobel) over the face's pixels in that view and G the median over every view's covered
    pixels: a view that sees the face blurred (out of focus, moving) or in low contrast counts less, a flat face
    (g ~ 0 everywhere) falls back to area and angle; without images sharpness is 1."""
    import cv2

    faces = np.asarray(mesh.faces)
    pixels = np.zeros((len(cameras), len(faces)), np.int64)
    gradient_sum = np.zeros((len(cameras), len(faces)))
    medians = []
    for view in range(len(cameras)):
        covered = raster.face[view] != NO_FACE
        owned = raster.face[view][covered]
        pixels[view] = np.bincount(owned, minlength=len(faces))
        if images is not None:
            grey = cv2.cvtColor(images[view], cv2.COLOR_RGB2GRAY).astype(np.float32)
            magnitude = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))[covered]
            gradient_sum[view] = np.bincount(owned, weights=magnitude, minlength=len(faces))
            medians.append(np.median(magnitude) if magnitude.size else 0.0)
    sharpness = np.ones(pixels.shape)
    typical = float(np.median(medians)) if medians else 0.0
    if images is not None and typical > 0:
        mean_gradient = gradient_sum / np.maximum(pixels, 1)
        sharpness = (mean_gradient + typical) / (2 * typical)
    normals = np.asarray(mesh.face_normals, np.float64)
    centroids = np.asarray(mesh.triangles_center, np.float64)
    quality = np.zeros(pixels.shape)
    for view, camera in enumerate(cameras):
        to_camera = camera.center - centroids
        cosine = np.abs(np.sum(to_camera * normals, axis=1)) / np.linalg.norm(to_camera, axis=1)
        quality[view] = pixels[view] * cosine * sharpness[view]
    return pixels, quality


def face_adjacency(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(E, 2) int64 pairs of faces sharing an edge, and (E,) float64 each shared edge's length over the median."""
    pairs = np.asarray(mesh.face_adjacency, np.int64).reshape(-1, 2)
    edges = np.asarray(mesh.face_adjacency_edges, np.int64).reshape(-1, 2)
    lengths = np.linalg.norm(mesh.vertices[edges[:, 0]] - mesh.vertices[edges[:, 1]], axis=1)
    median = float(np.median(lengths)) if len(lengths) else 1.0
    return pairs, lengths / (median if median > 0 else 1.0)


def labelling_energy(data: np.ndarray, pairs: np.ndarray, weights: np.ndarray, labels: np.ndarray) -> float:
    """Data costs of the labels plus the Potts costs of the adjacent pairs labelled differently."""
    cut = labels[pairs[:, 0]] != labels[pairs[:, 1]]
    return float(data[np.arange(len(labels)), labels].sum() + weights[cut].sum())


def alpha_expansion(
    data: np.ndarray, pairs: np.ndarray, weights: np.ndarray, labels: np.ndarray, *, cycles: int = EXPANSION_CYCLES
) -> np.ndarray:
    """Minimise :func:`labelling_energy` (Potts) by alpha-expansion from ``labels``: for each label alpha in turn,
    the best move letting any set of faces switch to alpha is one max-flow (Kolmogorov & Zabih's construction of a
    submodular pairwise energy); moves are kept when they lower the energy.

    Args:
        data: (F, L) float64 costs >= 0. pairs: (E, 2) adjacent faces. weights: (E,) Potts weights >= 0.
        labels: (F,) the starting labelling.
    """
    import maxflow

    labels = labels.astype(np.int64).copy()
    nodes = np.arange(len(labels))
    first, second = pairs[:, 0], pairs[:, 1]
    energy = labelling_energy(data, pairs, weights, labels)
    candidates = np.flatnonzero(np.any(data < INFEASIBLE, axis=0))
    for _ in range(cycles):
        improved = False
        for alpha in candidates:
            keep_cost = data[nodes, labels].copy()  # x = 0: the face keeps its label
            switch_cost = data[:, alpha].copy()  # x = 1: it takes alpha
            lp, lq = labels[first], labels[second]
            a = weights * (lp != lq)  # E(0, 0)
            b = weights * (lp != alpha)  # E(0, 1)
            c = weights * (alpha != lq)  # E(1, 0); E(1, 1) = 0
            # E = a + (c - a) x_p - c x_q + (b + c - a) (1 - x_p) x_q, with b + c - a >= 0 (Potts is a metric)
            np.add.at(switch_cost, first, c - a)
            np.add.at(switch_cost, second, -c)
            least = np.minimum(keep_cost, switch_cost)
            graph = maxflow.Graph[float](len(labels), len(pairs))
            graph.add_nodes(len(labels))
            graph.add_edges(first, second, np.maximum(b + c - a, 0.0), np.zeros(len(pairs)))
            graph.add_grid_tedges(nodes, switch_cost - least, keep_cost - least)
            graph.maxflow()
            moved = np.where(graph.get_grid_segments(nodes), alpha, labels)
            moved_energy = labelling_energy(data, pairs, weights, moved)
            if moved_energy < energy - 1e-9 * max(1.0, abs(energy)):
                labels, energy, improved = moved, moved_energy, True
        if not improved:
            break
    return labels


def _spread_to_unseen(labels: np.ndarray, seen: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Labels of unseen faces taken from labelled neighbours, ring by ring (faces of a part no face reaches keep
    view 0)."""
    labels, known = labels.copy(), seen.copy()
    while not known.all():
        reach = pairs[known[pairs[:, 0]] & ~known[pairs[:, 1]]]
        reach = np.concatenate([reach, pairs[known[pairs[:, 1]] & ~known[pairs[:, 0]]][:, ::-1]])
        if len(reach) == 0:
            break
        labels[reach[:, 1]] = labels[reach[:, 0]]
        known[reach[:, 1]] = True
    return labels


def select_views(
    mesh, cameras: Sequence[Camera], raster: Raster, images: np.ndarray | None = None, *, smoothness: float = 0.5
) -> dict:
    """Choose the view every face is textured from (module docstring, step 1).

    Returns:
        ``labels`` (F,) int32, ``pixels`` (V, F) pixels owned, ``seen`` (F,) bool whether any view sees the face,
        ``energy`` before and after the expansion.

    Raises:
        InputError: a view that sees no face of the mesh.
    """
    pixels, quality = face_view_quality(mesh, cameras, raster, images)
    blind = np.flatnonzero(pixels.sum(axis=1) == 0)
    if len(blind):
        raise InputError(
            f"view {int(blind[0])} sees no face of the mesh (it looks away from it, or the mesh lies outside its "
            f"image); leave that view out (--views) or check its camera"
        )
    best = quality.max(axis=0)
    seen = best > 0
    data = np.where(quality > 0, 1.0 - quality / np.where(seen, best, 1.0), INFEASIBLE).T  # (F, V)
    data[~seen] = 0.0  # unseen: every view alike, the neighbours decide
    pairs, lengths = face_adjacency(mesh)
    weights = smoothness * lengths
    start = _spread_to_unseen(np.argmax(quality, axis=0), seen, pairs)
    labels = alpha_expansion(data, pairs, weights, start) if smoothness > 0 else start
    return {
        "labels": labels.astype(np.int32),
        "pixels": pixels,
        "seen": seen,
        "energy": (labelling_energy(data, pairs, weights, start), labelling_energy(data, pairs, weights, labels)),
    }


# ---- 2. atlas ---------------------------------------------------------------------------------------------------


def choose_atlas_size(owned_pixels: int, area: float, options: TextureOptions) -> tuple[int, float, str]:
    """The atlas' largest side (texels), xatlas' texels per world unit and the reason: as many texels as the faces
    own pixels in their chosen views times ``texels_per_pixel``, over the packing efficiency, the side capped at
    ``max_atlas_size`` (the density then scaled down to match)."""
    wanted = max(owned_pixels * options.texels_per_pixel, 1.0)
    side = max(64, int(16 * np.ceil(np.sqrt(wanted / PACKING_EFFICIENCY) / 16)))
    density = float(np.sqrt(wanted / area))
    why = f"{owned_pixels} pixels x {options.texels_per_pixel} texels / {PACKING_EFFICIENCY} packing"
    if side > options.max_atlas_size:
        density *= options.max_atlas_size / side
        why = f"{side} for {why}, capped at max_atlas_size"
        side = options.max_atlas_size
    return side, density, why


def parametrize(mesh, side: int, density: float, padding: int) -> tuple:
    """xatlas charts, packed at ``density`` texels per world unit into one atlas (as large as the charts and their
    padding need), packed again at a density scaled by ``side`` over the largest side found while that is over
    ``side`` (the cap).

    Returns:
        ``vmapping`` (N',) the input vertex of each atlas vertex, ``faces`` (F, 3) int64 the faces over the atlas
        vertices (the input's faces in order), ``uv`` (N', 2) float64 (module docstring's convention) and the
        atlas' (height, width) and the density used (texels per world unit).
    """
    import xatlas

    for _ in range(8):
        atlas = xatlas.Atlas()
        atlas.add_mesh(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32))
        pack = xatlas.PackOptions()
        pack.resolution = 0  # one atlas, as large as the density needs
        pack.texels_per_unit = float(density)
        pack.padding = int(padding)
        pack.bilinear = True
        atlas.generate(pack_options=pack)
        if atlas.atlas_count == 1 and max(atlas.width, atlas.height) <= side:
            break
        density *= 0.98 * side / max(atlas.width, atlas.height, side + 1)
    else:
        raise InputError(
            f"xatlas could not pack the mesh's charts into one atlas of {side} texels a side (the charts' padding "
            f"alone needs more): raise TextureOptions.max_atlas_size or simplify the mesh"
        )
    vmapping, faces, uv = atlas[0]
    uv = np.asarray(uv, np.float64)
    uv[:, 1] = 1.0 - uv[:, 1]  # xatlas' v runs down the image; OBJ / glTF (through trimesh) up
    return (
        np.asarray(vmapping, np.int64),
        np.asarray(faces, np.int64),
        uv,
        (int(atlas.height), int(atlas.width)),
        density,
    )


# ---- 3. seam levelling ------------------------------------------------------------------------------------------


def seam_samples(faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(S, 3) int64 (vertex, view a, view b), a < b, for every vertex shared by faces of views a and b."""
    corners = np.unique(np.stack([faces.ravel(), np.repeat(labels, 3)], axis=1), axis=0)  # (vertex, view)
    starts = np.flatnonzero(np.r_[True, corners[1:, 0] != corners[:-1, 0]])
    counts = np.diff(np.r_[starts, len(corners)])
    rows = []
    for offset_a in range(int(counts.max())):
        for offset_b in range(offset_a + 1, int(counts.max())):
            has = counts > offset_b
            rows.append(
                np.stack(
                    [corners[starts[has], 0], corners[starts[has] + offset_a, 1], corners[starts[has] + offset_b, 1]],
                    axis=1,
                )
            )
    return np.concatenate(rows) if rows else np.zeros((0, 3), np.int64)


def local_offsets(
    faces: np.ndarray, labels: np.ndarray, seams: np.ndarray, colours_a: np.ndarray, colours_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Local seam levelling (after Waechter, Moehrle & Goesele 2014): an additive colour offset per (vertex, view) of
    every face corner, so that the two views meet at each seam vertex while the offsets vary smoothly inside each
    view's patches; least squares over ``sum (c_a + g_a - c_b - g_b)^2`` at the seams (``colours_a``, ``colours_b``
    (S, 3) the levelled views' samples at ``seams`` (S, 3) (vertex, view a, view b); pairs differing by more than
    :data:`LOCAL_OUTLIER` left out) plus :data:`LOCAL_SMOOTHNESS` times ``sum (g_i - g_j)^2`` along the edges of
    each face for its view, plus :data:`LOCAL_PRIOR` ``sum g^2``.

    Returns:
        ``corner_offset`` (F, 3, 3) float64, the offset (levels, RGB) of each face's corners for its view, and the
        (P, 3) offsets of the P (vertex, view) pairs.
    """
    import scipy.sparse
    import scipy.sparse.linalg

    n_faces = len(faces)
    corners = np.stack([faces.ravel(), np.repeat(labels, 3)], axis=1)  # (3F, 2) (vertex, view)
    pairs, corner_pair = np.unique(corners, axis=0, return_inverse=True)
    corner_pair = corner_pair.reshape(n_faces, 3)
    key = {(int(v), int(label)): index for index, (v, label) in enumerate(pairs)}
    difference = colours_b - colours_a
    keep = np.abs(difference).max(axis=1) <= LOCAL_OUTLIER
    seam_a = np.array([key[(int(v), int(a))] for v, a in seams[keep, :2]], np.int64)
    seam_b = np.array([key[(int(v), int(b))] for v, b in seams[keep][:, [0, 2]]], np.int64)
    edges = np.concatenate([corner_pair[:, [0, 1]], corner_pair[:, [1, 2]], corner_pair[:, [2, 0]]])
    rows_seam, rows_edge = len(seam_a), len(edges)
    row = np.concatenate([np.repeat(np.arange(rows_seam), 2), rows_seam + np.repeat(np.arange(rows_edge), 2)])
    col = np.concatenate([np.stack([seam_a, seam_b], 1).ravel(), edges.ravel()])
    weight = np.sqrt(LOCAL_SMOOTHNESS)
    value = np.concatenate([np.tile([1.0, -1.0], rows_seam), np.tile([weight, -weight], rows_edge)])
    matrix = scipy.sparse.csr_matrix((value, (row, col)), shape=(rows_seam + rows_edge, len(pairs)))
    normal = (matrix.T @ matrix + LOCAL_PRIOR * scipy.sparse.identity(len(pairs))).tocsc()
    target = np.zeros((rows_seam + rows_edge, 3))
    target[:rows_seam] = difference[keep]
    solve = scipy.sparse.linalg.factorized(normal)
    offsets = np.stack([solve(matrix.T @ target[:, channel]) for channel in range(3)], axis=1)
    return offsets[corner_pair], offsets


def level_seams(colours_a: np.ndarray, colours_b: np.ndarray, views_a, views_b, n_views: int, anchor: int):
    """(V, 3, 2) gain and offset per view and channel that make the views agree at the seams: per channel, the log
    gains minimise ``sum (log g_a + log c_a - log g_b - log c_b)^2`` over the seam samples (both colours at least
    ``LEVELLING_DARKEST`` levels) plus ``LEVELLING_PRIOR`` times ``sum (log g)^2``, the ``anchor`` view fixed at
    gain 1; samples off by more than ``LEVELLING_OUTLIER`` (log units) after a first fit are left out of a second.
    The offsets stay 0: a gain-only (exposure) model in the log domain cannot collapse to the trivial agreement of
    gain 0 and a common offset, which a joint gain-and-offset fit reaches where few seams touch the anchor.

    Args:
        colours_a, colours_b: (S, 3) float64 the two views' samples of each seam vertex. views_a, views_b: (S,).
    """
    gains = np.zeros((n_views, 3, 2))
    gains[:, :, TEXTURE_GAIN] = 1.0
    free = np.array([view for view in range(n_views) if view != anchor], np.int64)
    column = np.full(n_views, -1)
    column[free] = np.arange(len(free))
    if len(free) == 0 or len(colours_a) == 0:
        return gains
    views_a, views_b = np.asarray(views_a, np.int64), np.asarray(views_b, np.int64)
    for channel in range(3):
        a, b = colours_a[:, channel], colours_b[:, channel]
        usable = (a >= LEVELLING_DARKEST) & (b >= LEVELLING_DARKEST)
        for _ in range(2):
            index = np.flatnonzero(usable)
            matrix = np.zeros((len(index) + len(free), len(free)))
            rows = np.arange(len(index))
            for sign, views in ((1.0, views_a[index]), (-1.0, views_b[index])):
                is_free = column[views] >= 0
                matrix[rows[is_free], column[views[is_free]]] += sign
            matrix[len(index) + np.arange(len(free)), np.arange(len(free))] = np.sqrt(LEVELLING_PRIOR)
            target = np.concatenate([np.log(b[index]) - np.log(a[index]), np.zeros(len(free))])
            solution = np.linalg.lstsq(matrix, target, rcond=None)[0]
            residual = np.abs(matrix[: len(index)] @ solution - target[: len(index)])
            usable[index[residual > LEVELLING_OUTLIER]] = False
        gains[free, channel, TEXTURE_GAIN] = np.exp(solution)
    return gains


# ---- 4. baking --------------------------------------------------------------------------------------------------


def texel_faces(
    uv: np.ndarray, faces: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterise the UV triangles into a ``height`` x ``width`` atlas, conservatively: every texel whose centre lies
    within ``TEXEL_REACH`` texels of a face's UV triangle takes the nearest such face (a centre inside one: that one)
    and the barycentric position of the nearest point of the triangle (clamped), so that charts of faces smaller
    than a texel still own their texels.

    Returns:
        ``texels`` (T,) int64 flat indices (row * width + col), ``face`` (T,) int64, ``bary`` (T, 3) float64.
    """
    corners = uv[faces] * [width, -height] + [-0.5, height - 0.5]  # (F, 3, 2) texel coordinates (col, row)
    top = np.array([width - 1, height - 1])
    low = np.ceil(corners.min(axis=1) - TEXEL_REACH).astype(np.int64).clip(0, top)
    high = np.floor(corners.max(axis=1) + TEXEL_REACH).astype(np.int64).clip(0, top)
    extent = np.maximum(high - low + 1, 0)
    counts = extent[:, 0] * extent[:, 1]
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    counts[np.abs(area) < 1e-12] = 0  # degenerate in the atlas: covers nothing
    lengths = np.linalg.norm(corners[:, [2, 0, 1]] - corners[:, [1, 2, 0]], axis=2)  # edge opposite each vertex
    texels, owner, barys, outside = [], [], [], []
    ends = np.cumsum(counts)
    start = 0
    while start < len(faces):
        stop = int(np.searchsorted(ends, (ends[start - 1] if start else 0) + CHUNK_CANDIDATES, side="right"))
        stop = max(stop, start + 1)
        chunk = np.arange(start, stop)
        face = np.repeat(chunk, counts[chunk])
        first = np.repeat(np.cumsum(counts[chunk]) - counts[chunk], counts[chunk])
        k = np.arange(len(face)) - first
        across = np.maximum(extent[face, 0], 1)
        col, row = low[face, 0] + k % across, low[face, 1] + k // across
        px, py = col - a[face, 0], row - a[face, 1]
        e1, e2 = b[face] - a[face], c[face] - a[face]
        l1 = (px * e2[:, 1] - py * e2[:, 0]) / area[face]
        l2 = (e1[:, 0] * py - e1[:, 1] * px) / area[face]
        bary = np.stack([1.0 - l1 - l2, l1, l2], axis=1)
        # distance (texels) outside each edge's line: -bary_i * 2 area / |edge_i|; the largest bounds the distance
        beyond = np.max(-bary * np.abs(area[face, None]) / np.maximum(lengths[face], 1e-12), axis=1)
        near = beyond <= TEXEL_REACH
        clamped = np.clip(bary[near], 0.0, None)
        texels.append(row[near] * width + col[near])
        owner.append(face[near])
        barys.append(clamped / clamped.sum(axis=1, keepdims=True))
        outside.append(np.maximum(beyond[near], 0.0))
        start = stop
    texels, owner, bary = np.concatenate(texels), np.concatenate(owner), np.concatenate(barys)
    order = np.lexsort((np.concatenate(outside), texels))  # per texel, the nearest face first (inside: 0)
    texels, first = np.unique(texels[order], return_index=True)
    return texels, owner[order][first], bary[order][first]


def dilate(atlas: np.ndarray, filled: np.ndarray, steps: int) -> np.ndarray:
    """Grow the filled texels' colours ``steps`` texels outwards: an empty texel with filled 8-neighbours takes
    their mean, ring by ring."""
    atlas, filled = atlas.astype(np.float64), filled.copy()
    for _ in range(steps):
        total = np.zeros_like(atlas)
        count = np.zeros(filled.shape)
        padded, mask = np.pad(atlas * filled[..., None], ((1, 1), (1, 1), (0, 0))), np.pad(filled, 1)
        height, width = filled.shape
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr or dc:
                    total += padded[1 + dr : 1 + dr + height, 1 + dc : 1 + dc + width]
                    count += mask[1 + dr : 1 + dr + height, 1 + dc : 1 + dc + width]
        grow = ~filled & (count > 0)
        if not grow.any():
            break
        atlas[grow] = total[grow] / count[grow, None]
        filled |= grow
    return np.clip(np.round(atlas), 0, 255).astype(np.uint8)


# ---- the pipeline -----------------------------------------------------------------------------------------------


def texture_mesh(
    mesh,
    cameras: Sequence[Camera],
    images,
    options: TextureOptions | None = None,
    *,
    backend: str = "auto",
    device: str = "cpu",
) -> TexturedMesh:
    """Texture ``mesh`` from the views (module docstring: view selection, atlas, seam levelling, baking).

    Args:
        mesh: a ``trimesh.Trimesh`` or (vertices (N, 3), faces (F, 3)), world units. cameras: V sized cameras of one
            image size; images: V (H, W, 3) uint8 RGB. backend, device: for the z-buffer and the bake.

    Raises:
        InputError: a mesh with no faces, degenerate faces (unless ``drop_degenerate``), a view that sees no face,
            images that do not match their cameras. MemoryBudgetError: the z-buffers or the atlas over the budget
            (estimated before the work).
    """
    import trimesh

    options = (options or TextureOptions()).validate()
    cameras = check_cameras(cameras, "texture mapping")
    surface, dropped = _checked_mesh(mesh, options.drop_degenerate)
    stacked = _stack_images(cameras, images)
    raster = render_depth_and_faces(cameras, surface, backend=backend, device=device)
    sharp = stacked if options.sharpness else None
    selection = select_views(surface, cameras, raster, sharp, smoothness=options.smoothness)
    labels = selection["labels"]
    owned = int(selection["pixels"][labels, np.arange(len(labels))].sum())
    side, density, why = choose_atlas_size(owned, float(surface.area), options)
    check_allocation(
        side * side * BYTES_PER_TEXEL + CHUNK_CANDIDATES * 100,
        f"a texture atlas of about {side}x{side} ({why})",
        advice="set a smaller TextureOptions.max_atlas_size (default 4096 texels)",
    )
    vmapping, atlas_faces, uv, (height, width), density = parametrize(
        surface, options.max_atlas_size, density, options.padding
    )
    check_allocation(
        height * width * BYTES_PER_TEXEL + CHUNK_CANDIDATES * 100,
        f"the texture atlas of {width}x{height} xatlas packed ({why})",
        advice="set a smaller TextureOptions.max_atlas_size (default 4096 texels)",
    )
    if not np.array_equal(vmapping[atlas_faces], np.asarray(surface.faces)):
        raise RuntimeError("xatlas changed the faces' order or corners (bug: the labels no longer match)")
    faces = np.asarray(surface.faces, np.int64)
    vertices = np.asarray(surface.vertices, np.float64)
    P = stack_projections(cameras)
    texel_colours = backends.resolve("texel_colours", backend, device)
    gains = np.zeros((len(cameras), 3, 2))
    gains[:, :, TEXTURE_GAIN] = 1.0
    counts = np.bincount(labels, minlength=len(cameras))
    anchor = int(np.argmax(counts))
    seams = seam_samples(faces, labels)
    if options.level_seams and len(seams):
        seen = vertex_visibility(cameras, surface, raster, footprint="bilinear")
        seams = seams[seen[seams[:, 1], seams[:, 0]] & seen[seams[:, 2], seams[:, 0]]]
        identity = gains.copy()
        points = vertices[seams[:, 0]]
        colours_a = np.asarray(texel_colours(P, stacked, points, seams[:, 1].astype(np.int32), identity), np.float64)
        colours_b = np.asarray(texel_colours(P, stacked, points, seams[:, 2].astype(np.int32), identity), np.float64)
        gains = level_seams(colours_a, colours_b, seams[:, 1], seams[:, 2], len(cameras), anchor)
        corner_offset = None
        if options.level_locally:
            apply = gains[:, :, TEXTURE_GAIN]  # the per-view gains first, then what is left at each seam
            corner_offset, _ = local_offsets(
                faces, labels, seams, np.clip(colours_a * apply[seams[:, 1]], 0, 255),
                np.clip(colours_b * apply[seams[:, 2]], 0, 255),
            )  # fmt: skip
    texels, face, bary = texel_faces(uv, atlas_faces, height, width)
    points = np.einsum("tk,tkd->td", bary, vertices[faces[face]])
    colours = np.asarray(texel_colours(P, stacked, points, labels[face], gains), np.float64)
    if options.level_seams and len(seams) and corner_offset is not None:
        colours = np.clip(colours + np.einsum("tk,tkc->tc", bary, corner_offset[face]), 0, 255)
    atlas = np.zeros((height * width, 3))
    atlas[texels] = colours
    filled = np.zeros(height * width, bool)
    filled[texels] = True
    atlas = dilate(atlas.reshape(height, width, 3), filled.reshape(height, width), options.dilation)
    textured = trimesh.Trimesh(vertices[vmapping], atlas_faces, process=False)
    textured.visual = trimesh.visual.TextureVisuals(uv=uv, image=_pil(atlas))
    report = {
        "atlas_size": (height, width),
        "atlas_rule": why,
        "texels_per_unit": density,
        "texels": int(len(texels)),
        "utilisation": float(len(texels) / (height * width)),
        "faces_per_view": counts.tolist(),
        "unseen_faces": int((~selection["seen"]).sum()),
        "dropped_degenerate_faces": dropped,
        "energy_start_end": selection["energy"],
        "seam_samples": int(len(seams)),
        "anchor_view": anchor,
    }
    return TexturedMesh(textured, uv, atlas, labels, gains, report)


def _pil(atlas: np.ndarray):
    from PIL import Image

    return Image.fromarray(np.ascontiguousarray(atlas, np.uint8), "RGB")


# ---- output -----------------------------------------------------------------------------------------------------


def textured_outputs(path: str | Path) -> list[Path]:
    """The files :func:`save_textured_mesh` writes for ``path``: itself for .glb; for .obj the OBJ, its MTL and its
    PNG beside it (``NAME.obj``, ``NAME.mtl``, ``NAME.png``)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SEAM_EXTENSIONS:
        raise InputError(f"textured mesh file {path}: expected .glb or .obj (with .mtl and .png), got {suffix!r}")
    return [path] if suffix == ".glb" else [path, path.with_suffix(".mtl"), path.with_suffix(".png")]


def save_textured_mesh(mesh, uv, atlas_image, path: str | Path) -> list[Path]:
    """Write a textured mesh: binary glTF (.glb, the atlas embedded as PNG) or OBJ + MTL + PNG (names from
    ``path``). Every file is written to a temporary name and renamed once all are written (a failure leaves none).

    Args:
        mesh: ``trimesh.Trimesh`` or (vertices, faces); uv: (N, 2) per vertex (module docstring's convention);
            atlas_image: (S, T, 3) uint8 RGB, row 0 at v = 1.

    Returns:
        The paths written.
    """
    import io

    import trimesh

    from .outputs import atomic_path

    outputs = textured_outputs(path)
    vertices, faces = mesh_arrays(mesh)
    uv = as_array(uv, "uv")
    if uv.dtype.kind != "f" or uv.shape != (len(vertices), 2) or not np.all(np.isfinite(uv)):
        raise InputError(f"uv must be ({len(vertices)}, 2) finite floats (one per vertex), got {uv.dtype} {uv.shape}")
    atlas_image = as_array(atlas_image, "atlas_image")
    if atlas_image.dtype != np.uint8 or atlas_image.ndim != 3 or atlas_image.shape[2] != 3 or atlas_image.size == 0:
        raise InputError(f"atlas_image must be (H, W, 3) uint8 RGB, got {atlas_image.dtype} {atlas_image.shape}")
    image = _pil(atlas_image)
    with contextlib.ExitStack() as stack:
        temporaries = [stack.enter_context(atomic_path(output)) for output in outputs]
        if len(outputs) == 1:
            textured = trimesh.Trimesh(vertices, faces, process=False)
            textured.visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
            temporaries[0].write_bytes(textured.export(file_type="glb"))
        else:
            obj, mtl, png = outputs
            lines = [f"# ibmgpu textured mesh: {len(vertices)} vertices, {len(faces)} faces", f"mtllib {mtl.name}"]
            lines += ["v " + " ".join(f"{x:.9g}" for x in row) for row in vertices]
            lines += ["vt " + " ".join(f"{x:.9g}" for x in row) for row in uv]
            lines += ["usemtl atlas"]
            lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in (faces + 1).tolist()]
            temporaries[0].write_text("\n".join(lines) + "\n")
            material = ["newmtl atlas", "Ka 1 1 1", "Kd 1 1 1", "Ks 0 0 0", "d 1", "illum 1", f"map_Kd {png.name}"]
            temporaries[1].write_text("\n".join(material) + "\n")
            buffer = io.BytesIO()
            image.save(buffer, format="PNG")
            temporaries[2].write_bytes(buffer.getvalue())
    return outputs


# ---- rendering (checks) -----------------------------------------------------------------------------------------


def pixel_barycentrics(mesh, camera: Camera, **execution) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel of ``camera`` the nearest face and the barycentric coordinates of the ray's hit on it.

    Returns:
        ``covered`` (H, W) bool, ``face`` (C,) int64 and ``bary`` (C, 3) float64 for the covered pixels (row-major).
    """
    check_cameras([camera], "rendering")
    vertices, faces = mesh_arrays(mesh)
    raster = render_depth_and_faces([camera], (vertices, faces), **execution)
    covered = raster.face[0] != NO_FACE
    face = raster.face[0][covered].astype(np.int64)
    rows, cols = np.nonzero(covered)
    rays = np.stack([cols, rows, np.ones_like(cols)], axis=1).astype(np.float64) @ np.linalg.inv(camera.K).T
    directions = rays @ camera.R  # R^T d in world axes
    a, b, c = (vertices[faces[face, k]] for k in range(3))
    e1, e2 = b - a, c - a
    p = np.cross(directions, e2)
    det = np.sum(e1 * p, axis=1)
    det = np.where(np.abs(det) > 1e-300, det, 1e-300)
    s = camera.center - a
    l1 = np.sum(s * p, axis=1) / det
    l2 = np.sum(directions * np.cross(s, e1), axis=1) / det
    bary = np.clip(np.stack([1.0 - l1 - l2, l1, l2], axis=1), 0.0, 1.0)
    return covered, face, bary / bary.sum(axis=1, keepdims=True)


def sample_atlas(atlas: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 3) float64 bilinear samples of an (S, T, 3) atlas at (N, 2) uv (module docstring's convention; the
    border replicated)."""
    height, width = atlas.shape[:2]
    col = np.clip(uv[:, 0] * width - 0.5, 0, width - 1)
    row = np.clip((1.0 - uv[:, 1]) * height - 0.5, 0, height - 1)
    from .kernels.numpy.texture import bilinear

    return bilinear(atlas[None].astype(np.float64), np.zeros(len(uv), np.int64), col, row)


def render_textured(mesh, uv, atlas, camera: Camera, **execution) -> tuple[np.ndarray, np.ndarray]:
    """The textured mesh seen by ``camera``: per pixel the nearest face (z-buffer), the ray's barycentric position
    on it, its interpolated uv and the atlas' bilinear sample there (no lighting: the atlas holds what the views saw).

    Returns:
        (H, W, 3) uint8 image (0 where the mesh covers nothing) and (H, W) bool coverage.
    """
    covered, face, bary = pixel_barycentrics(mesh, camera, **execution)
    _, faces = mesh_arrays(mesh)
    uv = np.asarray(uv, np.float64)
    texel_uv = np.einsum("ck,ckd->cd", bary, uv[faces[face]])
    image = np.zeros((*covered.shape, 3))
    image[covered] = sample_atlas(np.asarray(atlas), texel_uv)
    return np.clip(np.round(image), 0, 255).astype(np.uint8), covered


def render_vertex_coloured(mesh, colours, camera: Camera, **execution) -> tuple[np.ndarray, np.ndarray]:
    """The mesh seen by ``camera`` with per-vertex colours (N, 3) interpolated barycentrically (as a viewer shows a
    vertex-coloured PLY), for comparison with :func:`render_textured`. Returns as it does."""
    covered, face, bary = pixel_barycentrics(mesh, camera, **execution)
    _, faces = mesh_arrays(mesh)
    colours = np.asarray(colours, np.float64)
    image = np.zeros((*covered.shape, 3))
    image[covered] = np.einsum("ck,ckd->cd", bary, colours[faces[face]])
    return np.clip(np.round(image), 0, 255).astype(np.uint8), covered


def write_textured_mesh(
    mesh,
    path: str | Path,
    cameras: Sequence[Camera],
    images,
    options: TextureOptions | None = None,
    *,
    backend: str = "auto",
    device: str = "cpu",
) -> str:
    """:func:`texture_mesh` then :func:`save_textured_mesh` to ``path`` (.glb, or .obj with .mtl and .png).

    Returns:
        A one-line summary: the mesh, the atlas and the choices made.
    """
    textured_outputs(path)  # a wrong extension is known before the work
    result = texture_mesh(mesh, cameras, images, options, backend=backend, device=device)
    written = save_textured_mesh(result.mesh, result.uv, result.atlas, path)
    report = result.report
    used = sum(count > 0 for count in report["faces_per_view"])
    return (
        f"{len(result.labels)} faces textured from {used} of {len(report['faces_per_view'])} views, atlas "
        f"{report['atlas_size'][1]}x{report['atlas_size'][0]} ({report['atlas_rule']}; {report['texels']} texels), "
        f"{report['unseen_faces']} faces no view sees, {report['dropped_degenerate_faces']} degenerate faces dropped, "
        f"seams levelled to view {report['anchor_view']}; files: {', '.join(p.name for p in written)}"
    )
