"""Incremental reconstruction (Snavely et al. 2006; Schoenberger & Frahm 2016, "Structure-from-Motion Revisited").

One model grows from a two-view seed:

1. **initial pair**: among the verified pairs with most inliers, the first whose relative pose (E from F and the
   focal prior, four poses with cheirality) triangulates enough points with enough parallax (median angle at least
   ``seed_angle``) and that a homography does not explain (``homography_share`` under ``max_homography_share``);
2. **next image**: the unregistered image that sees the most triangulated tracks; its pose by EPnP inside RANSAC
   (OpenCV's ``solvePnPRansac``) on the undistorted pixels, refined by our Levenberg-Marquardt on the reprojection
   error (``ibmgpu.optimize``); where it sees too few points for that, from the relative pose of its best verified
   pair with a registered image, scaled by the points it does see;
3. **triangulation** of every track seen by at least two registered images and not triangulated yet (linear, in
   normalised coordinates, by the project's kernel), kept when it is in front of its cameras, its rays meet at
   ``min_angle`` or more and it reprojects within ``max_error``;
4. **local bundle adjustment** of the new image and its best-connected registered neighbours, then filtering of
   the observations over ``max_error`` and of points left with fewer than two;
5. **global bundle adjustment** whenever the model has grown by ``global_growth`` since the last one (the focal
   length free from :data:`MIN_VIEWS_FOR_INTRINSICS` views), re-triangulation of the tracks that failed before;
   at the end the principal point and k1, k2 too, each kept only on very strong evidence (:meth:`refined_if_it_pays`).

When no further image registers, the images left start a new model, merged into the first by the similarity that
maps one's points onto the other's (Umeyama inside RANSAC), or else that puts an image both registered at one pose;
growth then goes on from the merged model.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import InputError
from ..geometry import essential_from_fundamental, recover_pose, triangulate_points
from ..io._common import check_distortion
from ..optimize import levenberg_marquardt
from .alignment import Similarity, similarity_transform
from .tracks import Tracks, VerifiedPair, homography_share

MIN_VIEWS_FOR_INTRINSICS = 4  # registered images before bundle adjustment refines the focal length and distortion
MIN_VIEWS_FOR_PRINCIPAL_POINT = 8  # registered images before the final adjustment refines the principal point too
# the intrinsic parameters a bundle adjustment refines (names of ``bundle.INTRINSIC_NAMES``)
HELD: tuple[str, ...] = ()
SEED_RELAXATIONS = (1.0, 0.5, 0.25)  # factors on seed_angle for the rounds of seed(), planar pairs from the second
# a BIC difference over 10 is "very strong" evidence (Kass & Raftery 1995): the principal point of a ring at one
# elevation trades against the pitch (dinoSparseRing: a gain of 27 against 18, the principal point 153 px off and
# 2.75 degrees of rotation when refined), while Middlebury's temple gains 350 against 20
STRONG_EVIDENCE = 10.0
# a real camera's principal point lies within this share of the image diagonal of the centre (Middlebury's temple:
# 17 px of 800, its dino 39 px)
PRINCIPAL_POINT_REACH = 0.05
PAIR_MIN_POINTS = 5  # 2D-3D points that must agree with a pose found from a verified pair (register_by_pair)
PAIR_MIN_EPIPOLAR = 0.9  # share of that pair's matches in front of both cameras under its relative pose
MAX_PARTIAL_MODELS = 3  # further models grown from the images a model left, each merged into it
MIN_SHARED_POINTS = 12  # points two models must share (and agree on) to be merged
MERGE_RANSAC_ITERATIONS = 500  # similarity hypotheses from 3 shared points
MERGE_TOLERANCE = 0.02  # a shared point agrees within this share of the model's median point spread
FOCAL = ("f",)
PRINCIPAL_POINT = ("cx", "cy")
DISTORTION = ("k1", "k2")
# the principal point and distortion are kept free only where the information criterion prefers them (free k1, k2 on
# undistorted photos trade against the focal length: Middlebury's temple 1.0 % -> 1.6 % focal error)


@dataclass(frozen=True)
class IncrementalOptions:
    """Tunables of the incremental reconstruction (pixels unless stated).

    Attributes:
        max_error: reprojection error above which an observation is an outlier (COLMAP's mapper: 4 px).
        min_angle: degrees between two rays of a newly triangulated point (COLMAP: 1.5).
        seed_angle: median triangulation angle (degrees) the initial pair must reach.
        max_homography_share: an initial pair whose F inliers a homography explains more than this is refused.
        pnp_min_inliers: 2D-3D inliers a new image needs to register.
        local_neighbours: registered images adjusted together with a new one in local bundle adjustment.
        global_growth: relative growth of the model that triggers a global bundle adjustment.
        loss_scale: robust (Huber) loss scale of bundle adjustment.
    """

    max_error: float = 4.0
    min_angle: float = 1.5
    seed_angle: float = 3.0
    max_homography_share: float = 0.8
    pnp_min_inliers: int = 12
    local_neighbours: int = 6
    global_growth: float = 0.25
    loss_scale: float = 2.0

    def __post_init__(self):
        from ..views import check_number

        check_number(self.max_error, "max_error", above=0, at_most=100, unit="(pixels)")
        check_number(self.min_angle, "min_angle", at_least=0, below=60, unit="(degrees)")
        check_number(self.seed_angle, "seed_angle", at_least=0, below=60, unit="(degrees)")
        check_number(self.max_homography_share, "max_homography_share", above=0, at_most=1)
        check_number(self.pnp_min_inliers, "pnp_min_inliers", at_least=4, whole=True)
        check_number(self.local_neighbours, "local_neighbours", at_least=0, whole=True)
        check_number(self.global_growth, "global_growth", above=0)
        check_number(self.loss_scale, "loss_scale", above=0, unit="(pixels)")


# ---- camera model (RADIAL, ibmgpu's pixel convention) ---------------------------------------------------------


def rotation_matrix(omega: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of an axis-angle vector (Rodrigues)."""
    return cv2.Rodrigues(np.asarray(omega, np.float64).reshape(3, 1))[0]


def axis_angle(R: np.ndarray) -> np.ndarray:
    """(3,) axis-angle vector of a rotation matrix."""
    return cv2.Rodrigues(np.asarray(R, np.float64))[0].ravel()


def project(pose: np.ndarray, intrinsics: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths (N,) of world points X (N, 3) under ``pose`` (6,) = axis-angle, t and
    ``intrinsics`` (5,) = f, cx, cy, k1, k2."""
    Xc = X @ rotation_matrix(pose[:3]).T + pose[3:]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = Xc[:, :2] / z[:, None]
    r2 = np.sum(xy**2, axis=1, keepdims=True)
    f, cx, cy, k1, k2 = intrinsics
    return f * xy * (1 + k1 * r2 + k2 * r2**2) + (cx, cy), z


def normalised(pixels: np.ndarray, intrinsics: np.ndarray, iterations: int = 20) -> np.ndarray:
    """(N, 2) undistorted normalised coordinates of measured pixels (the radial model inverted by fixed point)."""
    f, cx, cy, k1, k2 = intrinsics
    distorted = (pixels - (cx, cy)) / f
    xy = distorted.copy()
    if k1 or k2:
        for _ in range(iterations):
            r2 = np.sum(xy**2, axis=1, keepdims=True)
            xy = distorted / (1 + k1 * r2 + k2 * r2**2)
    return xy


def intrinsic_matrix(intrinsics: np.ndarray) -> np.ndarray:
    f, cx, cy = intrinsics[:3]
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])


# ---- the model --------------------------------------------------------------------------------------------------


@dataclass
class Model:
    """One growing reconstruction over the images of a scene.

    Attributes:
        poses: (V, 6) axis-angle + translation per image (meaningful where ``registered``).
        registered: (V,) bool.
        intrinsics: (C, 5) f, cx, cy, k1, k2 per camera group; group: (V,) int64 group of each image.
        points: (T, 3) per track (meaningful where ``triangulated``); triangulated: (T,) bool.
        inlier: (O,) bool per track observation (``tracks``' order): used by the model.
        order: images in the order they registered.
        stopped: the pass ended early at :attr:`Incremental.stop_pass` (grown part way, not finished).
    """

    poses: np.ndarray
    registered: np.ndarray
    intrinsics: np.ndarray
    group: np.ndarray
    points: np.ndarray
    triangulated: np.ndarray
    inlier: np.ndarray
    order: list[int] = field(default_factory=list)
    stopped: bool = False

    def observation_mask(self, tracks: Tracks) -> np.ndarray:
        """(O,) observations that enter the model: inlier, of a registered image and a triangulated track."""
        return self.inlier & self.registered[tracks.image] & self.triangulated[tracks.track]


class _PassStopped(Exception):
    """Raised by :meth:`Incremental.grow` when :attr:`Incremental.stop_pass` ends the pass; carries the model."""

    def __init__(self, model: Model):
        super().__init__("pass stopped")
        self.model = model


class Incremental:
    """The incremental mapper over fixed features, tracks and verified pairs (see the module docstring)."""

    def __init__(
        self,
        keypoints: Sequence[np.ndarray],
        tracks: Tracks,
        pairs: Sequence[VerifiedPair],
        intrinsics: np.ndarray,
        group: np.ndarray,
        options: IncrementalOptions,
        *,
        adjust: Callable,
        log: Callable[[str], None] = print,
        verify_threshold: float = 1.5,
        image_sizes: Sequence[tuple[int, int]] | None = None,
    ):
        self.keypoints = keypoints
        self.tracks = tracks
        self.pairs = sorted(pairs, key=lambda p: -len(p.matches))
        self.options = options
        # bundle adjustment: (model, free images or None for all, free intrinsics, final=False) -> None; ``final``:
        # to full convergence (the last adjustments and their comparisons), else to the growth's looser tolerance
        self.adjust = adjust
        self.log = log
        self.verify_threshold = verify_threshold  # pixels, the verification's: for the homography of a seed
        # (width, height) per image, for the lens test of the distortion; default: the keypoints' extent
        self.image_sizes = image_sizes or [tuple(np.ceil(k.max(axis=0) + 1).astype(int)) for k in keypoints]
        n_views = len(keypoints)
        self.initial_intrinsics = np.array(intrinsics, np.float64)
        self.group = np.asarray(group, np.int64)
        self.pixels = (
            np.concatenate([keypoints[v][f][None] for v, f in zip(tracks.image, tracks.feature, strict=True)])
            if len(tracks.image)
            else np.zeros((0, 2))
        )
        self.connections = np.zeros((n_views, n_views), np.int64)
        for pair in pairs:
            self.connections[pair.i, pair.j] = self.connections[pair.j, pair.i] = len(pair.matches)
        self.failed_seeds: set[tuple[int, int, int]] = set()
        self.distortion_kept = False
        # called with the model after each global adjustment that refines the focal length while it grows; True
        # ends the pass there (the model comes back ``stopped``): the caller restarts from the refined focal
        self.stop_pass: Callable[[Model], bool] | None = None

    # -- the model's state --

    def new_model(self) -> Model:
        n_views, n_tracks = len(self.keypoints), self.tracks.count
        return Model(
            np.zeros((n_views, 6)),
            np.zeros(n_views, bool),
            self.initial_intrinsics.copy(),
            self.group,
            np.zeros((n_tracks, 3)),
            np.zeros(n_tracks, bool),
            np.ones(len(self.tracks.track), bool),
        )

    def errors(self, model: Model, where: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reprojection errors (pixels) and depths of the observations ``where`` (indices) under the model."""
        tracks = self.tracks
        errors, depths = np.empty(len(where)), np.empty(len(where))
        images = tracks.image[where]
        for view in np.unique(images):
            rows = where[images == view]
            pix, z = project(model.poses[view], model.intrinsics[model.group[view]], model.points[tracks.track[rows]])
            mask = images == view
            errors[mask] = np.linalg.norm(pix - self.pixels[rows], axis=1)
            depths[mask] = z
        return errors, depths

    # -- step 1: the seed --

    def seed(self, model: Model, available: np.ndarray) -> bool:
        """Register an initial pair among ``available`` images; False when none qualifies.

        The pairs are tried with most verified matches first, under ``seed_angle`` and ``max_homography_share``;
        when none qualifies, again with the angle relaxed by :data:`SEED_RELAXATIONS` (a short baseline: a stereo
        pair) and with pairs that a homography explains posed from that homography (a planar scene: a poster, a
        chessboard), the relaxation logged."""
        options = self.options
        for level, factor in enumerate(SEED_RELAXATIONS):
            angle = max(options.seed_angle * factor, options.min_angle)
            for pair in self.pairs:
                key = (pair.i, pair.j, level)
                if key in self.failed_seeds or not (available[pair.i] and available[pair.j]):
                    continue
                if len(pair.matches) < 2 * options.pnp_min_inliers:
                    continue
                x1, x2 = self.keypoints[pair.i], self.keypoints[pair.j]
                planar = homography_share(pair, x1, x2, threshold=self.verify_threshold) > options.max_homography_share
                if planar and (level == 0 or pair.H is None):
                    continue
                if self._try_seed(model, pair, angle, planar):
                    relaxed = "" if level == 0 else f"; relaxed to a median angle of {angle:g} degrees"
                    posed = " (posed from its homography: the scene looks planar)" if planar else ""
                    self.log(
                        f"initial pair: images {pair.i} and {pair.j} ({len(pair.matches)} verified matches, "
                        f"{int(model.triangulated.sum())} points){posed}{relaxed}"
                    )
                    return True
                self.failed_seeds.add(key)
        return False

    def _relative_pose(self, model: Model, pair: VerifiedPair, planar: bool):
        """(R, t, in front) of image j relative to image i: from E (F and the intrinsics, four poses) or, for a
        planar pair, from the homography (its decompositions, the one with most points in front of both)."""
        Ki = intrinsic_matrix(model.intrinsics[model.group[pair.i]])
        Kj = intrinsic_matrix(model.intrinsics[model.group[pair.j]])
        xi = self.keypoints[pair.i][pair.matches[:, 0]]
        xj = self.keypoints[pair.j][pair.matches[:, 1]]
        if not planar:
            E = essential_from_fundamental(pair.F, Ki, Kj)
            return recover_pose(E, xi, xj, Ki, Kj, backend="numpy")
        H = np.linalg.inv(Kj) @ pair.H @ Ki  # between normalised coordinates
        _, rotations, translations, _ = cv2.decomposeHomographyMat(H / np.cbrt(np.linalg.det(H)), np.eye(3))
        P1 = Ki @ np.hstack([np.eye(3), np.zeros((3, 1))])
        best = None
        for R, t in zip(rotations, translations, strict=True):
            t = t.ravel() / max(np.linalg.norm(t), 1e-12)
            X = triangulate_points([P1, Kj @ np.hstack([R, t[:, None]])], np.stack([xi, xj], 1), backend="numpy")
            front = np.isfinite(X).all(axis=1)
            front[front] &= (X[front, 2] > 0) & ((X[front] @ R.T + t)[:, 2] > 0)
            if best is None or front.sum() > best[2].sum():
                best = (R, t, front)
        return best

    def _try_seed(self, model: Model, pair: VerifiedPair, angle: float, planar: bool) -> bool:
        options = self.options
        R, t, front = self._relative_pose(model, pair, planar)
        if front.sum() < 2 * options.pnp_min_inliers:
            return False
        model.poses[pair.i] = 0.0
        model.poses[pair.j] = np.concatenate([axis_angle(R), t])
        model.registered[[pair.i, pair.j]] = True
        model.order = [pair.i, pair.j]
        # no reprojection test before the seed's adjustment: a focal prior far off (a chessboard's 536 px against
        # the 768 px prior) leaves every point pixels away until bundle adjustment moves them; filtered after it
        added = self.triangulate(model, max_error=np.inf)
        angles = self._angles(model, np.flatnonzero(model.triangulated))
        if added < 2 * options.pnp_min_inliers or np.median(angles) < angle:
            self._reset(model)
            return False
        self.adjust(model, None, HELD)
        self.filter(model)
        if model.triangulated.sum() < 2 * options.pnp_min_inliers:
            self._reset(model)
            return False
        return True

    def _reset(self, model: Model) -> None:
        fresh = self.new_model()
        for name in ("poses", "registered", "intrinsics", "points", "triangulated", "inlier"):
            setattr(model, name, getattr(fresh, name))
        model.order = []

    # -- step 2: registration --

    def next_images(self, model: Model, available: np.ndarray) -> list[int]:
        """Unregistered available images, most triangulated tracks seen first (those that see none left out)."""
        tracks = self.tracks
        seen = (
            model.triangulated[tracks.track] & model.inlier & available[tracks.image] & ~model.registered[tracks.image]
        )
        counts = np.bincount(tracks.image[seen], minlength=len(self.keypoints))
        enough = min(self.options.pnp_min_inliers, PAIR_MIN_POINTS)  # what either way of registering needs
        return [int(v) for v in np.argsort(-counts, kind="stable") if counts[v] >= enough]

    def register(self, model: Model, view: int) -> bool:
        """Pose of ``view`` from its 2D-3D correspondences (EPnP RANSAC), else from its best verified pair with a
        registered image (:meth:`register_by_pair`); True when it registered."""
        return self.register_by_pnp(model, view) or self.register_by_pair(model, view)

    def register_by_pnp(self, model: Model, view: int) -> bool:
        """Pose of ``view`` from its 2D-3D correspondences; True when it registered."""
        options = self.options
        tracks = self.tracks
        rows = np.flatnonzero((tracks.image == view) & model.triangulated[tracks.track] & model.inlier)
        if len(rows) < options.pnp_min_inliers:
            return False
        intr = model.intrinsics[model.group[view]]
        world = model.points[tracks.track[rows]]
        normal = normalised(self.pixels[rows], intr)
        K = intrinsic_matrix(intr)
        image_points = normal * intr[0] + intr[1:3]
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            world.astype(np.float64),
            image_points.astype(np.float64),
            K,
            None,
            iterationsCount=2000,
            reprojectionError=options.max_error,
            confidence=0.9999,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inliers is None or len(inliers) < options.pnp_min_inliers:
            return False
        inliers = inliers.ravel()
        pose0 = np.concatenate([rvec.ravel(), tvec.ravel()])

        def residuals(pose):
            return (project(pose, intr, world[inliers])[0] - self.pixels[rows[inliers]]).ravel()

        pose = levenberg_marquardt(residuals, pose0, max_iterations=30, tolerance=1e-10).x
        return self._accept(model, view, rows, pose, options.pnp_min_inliers)

    def _accept(self, model: Model, view: int, rows: np.ndarray, pose: np.ndarray, needed: int) -> bool:
        """Register ``view`` at ``pose`` when ``needed`` of its 2D-3D observations ``rows`` reproject within
        ``max_error`` in front of it (the others are marked outliers)."""
        intr = model.intrinsics[model.group[view]]
        error, depth = project(pose, intr, model.points[self.tracks.track[rows]])
        error = np.linalg.norm(error - self.pixels[rows], axis=1)
        good = (error < self.options.max_error) & (depth > 0)
        if good.sum() < needed:
            return False
        model.poses[view] = pose
        model.registered[view] = True
        model.order.append(view)
        model.inlier[rows[~good]] = False
        return True

    def register_by_pair(self, model: Model, view: int) -> bool:
        """Pose of ``view`` from the relative pose of its verified pair with the most matches to a registered image
        (E from F and the intrinsics, four poses with cheirality), its scale along the baseline from the 2D-3D
        correspondences (linear least squares), refined by LM on them. For the weak links of a ring of a
        low-texture object, where a new image sees too few points of three-view tracks for PnP (dinoSparseRing:
        12-13) but shares 25-30 verified matches with its neighbour. Registered when :data:`PAIR_MIN_POINTS` points
        reproject within ``max_error`` and :data:`PAIR_MIN_EPIPOLAR` of the pair's matches stay in front of both
        cameras."""
        tracks = self.tracks
        rows = np.flatnonzero((tracks.image == view) & model.triangulated[tracks.track] & model.inlier)
        if len(rows) < PAIR_MIN_POINTS:
            return False
        links = [p for p in self.pairs if view in (p.i, p.j) and model.registered[p.j if p.i == view else p.i]]
        if not links:
            return False
        pair = links[0]  # the most matches (self.pairs is sorted)
        other = pair.j if pair.i == view else pair.i
        mine, theirs = (
            (pair.matches[:, 0], pair.matches[:, 1]) if pair.i == view else (pair.matches[:, 1], pair.matches[:, 0])
        )
        intr_v, intr_o = model.intrinsics[model.group[view]], model.intrinsics[model.group[other]]
        x_v = normalised(self.keypoints[view][mine], intr_v)
        x_o = normalised(self.keypoints[other][theirs], intr_o)
        # the pair's F is between pixels; in normalised coordinates of the other image (1) and this one (2) E = F's
        F = pair.F if pair.i == other else pair.F.T  # x_view^T F x_other = 0
        E = essential_from_fundamental(F, intrinsic_matrix(intr_o), intrinsic_matrix(intr_v))
        try:
            R_rel, t_rel, front = recover_pose(E, x_o, x_v, np.eye(3), np.eye(3), backend="numpy")
        except InputError:
            return False
        if front.mean() < PAIR_MIN_EPIPOLAR:
            return False
        R_o, t_o = rotation_matrix(model.poses[other, :3]), model.poses[other, 3:]
        R_v, base = R_rel @ R_o, R_rel @ t_o
        world = model.points[tracks.track[rows]]
        target = normalised(self.pixels[rows], intr_v)
        A = world @ R_v.T + base  # the camera-frame point without the baseline term s t_rel
        # (A + s t)_x - u (A + s t)_z = 0 and likewise for v: linear in s
        a = np.concatenate([t_rel[0] - target[:, 0] * t_rel[2], t_rel[1] - target[:, 1] * t_rel[2]])
        b = np.concatenate([target[:, 0] * A[:, 2] - A[:, 0], target[:, 1] * A[:, 2] - A[:, 1]])
        scale = float(a @ b / (a @ a)) if a @ a > 0 else 0.0
        if not scale > 0:
            return False
        pose0 = np.concatenate([axis_angle(R_v), base + scale * t_rel])
        intr = intr_v

        def residuals(pose):
            return (project(pose, intr, world)[0] - self.pixels[rows]).ravel()

        pose = levenberg_marquardt(residuals, pose0, max_iterations=30, tolerance=1e-10).x
        if not self._accept(model, view, rows, pose, PAIR_MIN_POINTS):
            return False
        self.log(f"image {view} registered from its pair with image {other} ({len(pair.matches)} matches)")
        return True

    # -- step 3: triangulation --

    def _angles(self, model: Model, track_ids: np.ndarray) -> np.ndarray:
        """Largest angle (degrees) between the rays of each track's registered inlier observations."""
        tracks = self.tracks
        angles = np.zeros(len(track_ids))
        where = {t: i for i, t in enumerate(track_ids)}
        mask = np.isin(tracks.track, track_ids) & model.registered[tracks.image] & model.inlier
        rows = np.flatnonzero(mask)
        centres = {}
        for view in np.unique(tracks.image[rows]):
            R = rotation_matrix(model.poses[view, :3])
            centres[view] = -R.T @ model.poses[view, 3:]
        by_track: dict[int, list[int]] = {}
        for row in rows:
            by_track.setdefault(int(tracks.track[row]), []).append(int(tracks.image[row]))
        for track, views in by_track.items():
            X = model.points[track]
            rays = np.array([X - centres[v] for v in views])
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            cosines = np.clip(rays @ rays.T, -1, 1)
            angles[where[track]] = np.degrees(np.arccos(cosines.min()))
        return angles

    def triangulate(self, model: Model, retry: bool = False, max_error: float | None = None) -> int:
        """Triangulate the tracks seen by two or more registered images that have no point yet (``retry``: also
        observations once filtered out, as re-triangulation), keeping observations within ``max_error`` (default
        the options'); returns how many points were added."""
        options = self.options
        tracks = self.tracks
        usable = model.registered[tracks.image] & (model.inlier | retry) & ~model.triangulated[tracks.track]
        counts = np.bincount(tracks.track[usable], minlength=tracks.count)
        candidates = np.flatnonzero(counts >= 2)
        if len(candidates) == 0:
            return 0
        views = np.flatnonzero(model.registered)
        column = {int(v): c for c, v in enumerate(views)}
        index = {int(t): n for n, t in enumerate(candidates)}
        pixels = np.zeros((len(candidates), len(views), 2))
        visible = np.zeros((len(candidates), len(views)), bool)
        rows = np.flatnonzero(usable & (counts[tracks.track] >= 2))
        for view in np.unique(tracks.image[rows]):
            these = rows[tracks.image[rows] == view]
            normal = normalised(self.pixels[these], model.intrinsics[model.group[view]])
            n = [index[int(t)] for t in tracks.track[these]]
            pixels[n, column[int(view)]] = normal
            visible[n, column[int(view)]] = True
        P = np.stack([np.hstack([rotation_matrix(model.poses[v, :3]), model.poses[v, 3:, None]]) for v in views])
        X = triangulate_points(P, pixels, visible, backend="numpy")
        finite = np.isfinite(X).all(axis=1)
        model.points[candidates[finite]] = X[finite]
        model.triangulated[candidates[finite]] = True
        if retry:
            model.inlier[rows] = True
        # keep the points in front of all their cameras, reprojecting within max_error, with enough parallax
        new = candidates[finite]
        obs = np.flatnonzero(np.isin(tracks.track, new) & model.registered[tracks.image] & model.inlier)
        errors, depths = self.errors(model, obs)
        bad_obs = (errors > (options.max_error if max_error is None else max_error)) | (depths <= 0)
        model.inlier[obs[bad_obs]] = False
        angles = self._angles(model, new)
        views_left = np.bincount(tracks.track[obs[~bad_obs]], minlength=tracks.count)[new]
        drop = (angles < options.min_angle) | (views_left < 2)
        model.triangulated[new[drop]] = False
        if retry:  # observations of dropped tracks go back to their earlier state: unused
            model.inlier[np.isin(tracks.track, new[drop]) & usable] = False
        return int((~drop).sum())

    # -- step 4: filtering --

    def filter(self, model: Model) -> int:
        """Drop observations over ``max_error`` or behind their camera, then points with fewer than two
        observations; returns the observations dropped."""
        tracks = self.tracks
        obs = np.flatnonzero(model.observation_mask(tracks))
        errors, depths = self.errors(model, obs)
        bad = (errors > self.options.max_error) | (depths <= 0)
        model.inlier[obs[bad]] = False
        left = np.bincount(tracks.track[obs[~bad]], minlength=tracks.count)
        model.triangulated &= left >= 2
        return int(bad.sum())

    def local_window(self, model: Model, view: int) -> list[int]:
        """``view`` and its best-connected registered neighbours."""
        links = self.connections[view] * model.registered
        links[view] = 0
        neighbours = [
            int(v) for v in np.argsort(-links, kind="stable")[: self.options.local_neighbours] if links[v] > 0
        ]
        return [view, *neighbours]

    # -- the whole loop --

    def run(self, available: np.ndarray, progress: Callable[[int], None] | None = None) -> Model | None:
        """Grow a model over the ``available`` images; where it stops short, grow further models from the images
        left and merge each into it by the similarity of their shared points (then grow on). None when no initial
        pair qualifies; a model ``stopped`` (not finished) when :attr:`stop_pass` ended the pass."""
        try:
            return self._run(available, progress)
        except _PassStopped as stop:
            stop.model.stopped = True
            return stop.model

    def _run(self, available: np.ndarray, progress: Callable[[int], None] | None) -> Model | None:
        model = self.new_model()
        if not self.seed(model, available):
            return None
        if progress:
            progress(2)
        self.grow(model, available, progress)
        for _ in range(MAX_PARTIAL_MODELS):
            left = available & ~model.registered
            if left.sum() < 2:
                break
            other = self.new_model()
            if not self.seed(other, left):
                break
            self.grow(other, available, None)
            merged = self.merge(model, other)
            if merged is None:
                ours, theirs = int(model.registered.sum()), int(other.registered.sum())
                self.log(
                    f"a second model of {theirs} images shares too few points with the first ({ours} images) to "
                    f"merge; the {'first' if theirs > ours else 'second'} is dropped"
                )
                if theirs > ours:
                    model = other
                break
            model = merged
            self.grow(model, available, progress)
        return self.finish(model)

    def grow(self, model: Model, available: np.ndarray, progress: Callable[[int], None] | None) -> None:
        """Register images one by one while any can (steps 2-5 of the module docstring)."""
        last_global = int(model.registered.sum())
        while True:
            registered_any = False
            for view in self.next_images(model, available):
                if not self.register(model, view):
                    continue
                registered_any = True
                self.triangulate(model)
                count = int(model.registered.sum())
                # local adjustment holds the intrinsics: a few views of a narrow lens trade the focal length for
                # depth freely (seen on dinoSparseRing: 3150 -> 11900 px with 4 views); global ones refine them
                # from MIN_VIEWS_FOR_INTRINSICS views on
                self.adjust(model, self.local_window(model, view), HELD)
                self.filter(model)
                if count >= (1 + self.options.global_growth) * last_global:
                    lens = FOCAL if count >= MIN_VIEWS_FOR_INTRINSICS else HELD
                    self.adjust(model, None, lens)
                    self.filter(model)
                    self.triangulate(model, retry=True)
                    last_global = count
                    if lens == FOCAL and self.stop_pass is not None and self.stop_pass(model):
                        raise _PassStopped(model)
                if progress:
                    progress(1)
                break  # the ranking changes with every new image
            if not registered_any:
                break

    def merge(self, model: Model, other: Model) -> Model | None:
        """``other`` brought into ``model``'s frame by a similarity, its images and points added, then adjusted
        together. The similarity maps the points both triangulated onto each other (Umeyama inside RANSAC); where
        fewer than :data:`MIN_SHARED_POINTS` agree, it puts an image both registered at one pose. None when neither
        holds."""
        shared = np.flatnonzero(model.triangulated & other.triangulated)
        similarity = self._similarity_from_points(model, other, shared)
        how = f"{len(shared)} shared points"
        if similarity is None:
            similarity, how = self._similarity_from_a_camera(model, other)
        if similarity is None:
            return None
        merged = copy.deepcopy(model)
        rotation = similarity.rotation
        for view in np.flatnonzero(other.registered & ~model.registered):
            R = rotation_matrix(other.poses[view, :3]) @ rotation.T
            t = similarity.scale * other.poses[view, 3:] - R @ similarity.translation
            merged.poses[view] = np.concatenate([axis_angle(R), t])
            merged.registered[view] = True
            merged.order.append(int(view))
        new_points = other.triangulated & ~model.triangulated
        merged.points[new_points] = similarity.apply(other.points[new_points])
        merged.triangulated |= new_points
        tracks = self.tracks
        from_other = other.registered[tracks.image] & ~model.registered[tracks.image]
        merged.inlier = np.where(from_other | new_points[tracks.track], other.inlier, model.inlier)
        self.log(
            f"merged a second model of {int(other.registered.sum())} images by the similarity of {how}: "
            f"{int(merged.registered.sum())} images"
        )
        count = int(merged.registered.sum())
        self.adjust(merged, None, FOCAL if count >= MIN_VIEWS_FOR_INTRINSICS else HELD)
        self.filter(merged)
        self.triangulate(merged, retry=True)
        return merged

    def _similarity_from_points(self, model: Model, other: Model, shared: np.ndarray):
        """Umeyama inside RANSAC on the points both models triangulated; None when fewer than
        :data:`MIN_SHARED_POINTS` agree."""
        if len(shared) < MIN_SHARED_POINTS:
            return None
        source, target = other.points[shared], model.points[shared]
        rng = np.random.default_rng(0)
        best_inliers = np.zeros(len(shared), bool)
        spread = np.median(np.linalg.norm(target - np.median(target, axis=0), axis=1))
        for _ in range(MERGE_RANSAC_ITERATIONS):
            sample = rng.choice(len(shared), 3, replace=False)
            try:
                similarity = similarity_transform(source[sample], target[sample])
            except InputError:  # a degenerate (collinear) sample
                continue
            inliers = np.linalg.norm(similarity.apply(source) - target, axis=1) < MERGE_TOLERANCE * spread
            if inliers.sum() > best_inliers.sum():
                best_inliers = inliers
        if best_inliers.sum() < MIN_SHARED_POINTS:
            return None
        return similarity_transform(source[best_inliers], target[best_inliers])

    def _similarity_from_a_camera(self, model: Model, other: Model):
        """The similarity that puts an image both models registered at the same pose, its scale the ratio of the
        median depths of the points each model sees in that image (the same object seen from the same place); with
        the image of the most such points. (None, "") when the models share no image."""
        tracks = self.tracks
        best = None
        for view in np.flatnonzero(model.registered & other.registered):
            depths = []
            for m in (model, other):
                rows = np.flatnonzero((tracks.image == view) & m.triangulated[tracks.track] & m.inlier)
                depths.append(project(m.poses[view], m.intrinsics[m.group[view]], m.points[tracks.track[rows]])[1])
            count = min(len(d) for d in depths)
            if count >= MIN_SHARED_POINTS and (best is None or count > best[1]):
                best = (int(view), count, float(np.median(depths[0]) / np.median(depths[1])))
        if best is None:
            return None, ""
        view, count, scale = best
        R_a, R_b = rotation_matrix(model.poses[view, :3]), rotation_matrix(other.poses[view, :3])
        rotation = R_a.T @ R_b  # X_model = s Q X_other + c with Q = R_a^T R_b
        centre_a, centre_b = -R_a.T @ model.poses[view, 3:], -R_b.T @ other.poses[view, 3:]
        similarity = Similarity(scale, rotation, centre_a - scale * rotation @ centre_b)
        return similarity, f"image {view}, registered by both (scale from {count}+ points' depths)"

    def finish(self, model: Model) -> Model:
        """The final global adjustments (module docstring, step 5)."""
        count = int(model.registered.sum())
        lens = FOCAL if count >= MIN_VIEWS_FOR_INTRINSICS else HELD
        self.adjust(model, None, lens, final=True)
        self.filter(model)
        self.triangulate(model, retry=True)
        # the principal point and the radial distortion last, each kept only where it explains the residuals: free,
        # they trade against the rotations and the focal length (a ring at one elevation leaves the principal point's
        # height to the pitch: 19 px and 1.4 degrees on a synthetic ring), yet Middlebury's temple has its principal
        # point 17 px off the image centre (0.64 degrees of every rotation)
        if lens != HELD:
            if count >= MIN_VIEWS_FOR_PRINCIPAL_POINT:
                model, lens = self.refined_if_it_pays(model, lens, PRINCIPAL_POINT, "principal point")
            model, lens = self.refined_if_it_pays(model, lens, DISTORTION, "radial distortion k1, k2")
            self.distortion_kept = "k1" in lens
        return model

    def squared_errors(self, model: Model) -> np.ndarray:
        """Squared reprojection errors (pixels^2) of the model's observations."""
        return self.errors(model, np.flatnonzero(model.observation_mask(self.tracks)))[0] ** 2

    def refined_if_it_pays(
        self, model: Model, lens: tuple[str, ...], extra: tuple[str, ...], what: str
    ) -> tuple[Model, tuple[str, ...]]:
        """The model adjusted with the intrinsics ``extra`` free too, and the free intrinsics, when the Bayesian
        information criterion prefers it strongly: the sum of squared errors must fall by ``ln(n)`` noise variances
        per parameter added (n residuals, the variance from the held model's) plus :data:`STRONG_EVIDENCE`; else the
        model as it is. The choice is logged."""
        trial = copy.deepcopy(model)
        self.adjust(trial, None, lens + extra, final=True)
        held, refined = self.squared_errors(model), self.squared_errors(trial)
        n = len(held)
        variance = held.sum() / max(2 * n - 6 * int(model.registered.sum()) - 3 * int(model.triangulated.sum()), 1)
        gain = (held.sum() - refined.sum()) / variance
        needed = len(extra) * model.intrinsics.shape[0] * np.log(2 * n)
        kept = gain - needed > STRONG_EVIDENCE
        lens_ok = ("k1" not in extra or self.distortion_is_a_lens(trial)) and (
            "cx" not in extra or self.principal_point_is_plausible(trial)
        )
        self.log(
            f"{what}: squared error falls by {gain:.1f} noise variances when refined (the information criterion asks "
            f"{needed:.1f} + {STRONG_EVIDENCE}): {'refined' if kept and lens_ok else 'held'}"
            + ("" if lens_ok else " (what it found cannot be this camera's: see the log's reason)")
        )
        return (trial, lens + extra) if kept and lens_ok else (model, lens)

    def principal_point_is_plausible(self, model: Model) -> bool:
        """Whether every camera's principal point lies within :data:`PRINCIPAL_POINT_REACH` of the image diagonal
        of the image centre, as a real camera's does; a ring at one elevation lets it slide along the pitch instead
        (dinoSparseRing: 153 px, 2.75 degrees of every rotation)."""
        for group in np.unique(model.group[model.registered]):
            view = int(np.flatnonzero(model.registered & (model.group == group))[0])
            width, height = self.image_sizes[view]
            shift = np.hypot(
                model.intrinsics[group, 1] - (width - 1) / 2, model.intrinsics[group, 2] - (height - 1) / 2
            )
            if shift > PRINCIPAL_POINT_REACH * np.hypot(width, height):
                self.log(f"the principal point found is {shift:.0f} px off the image centre: not a real camera's")
                return False
        return True

    def distortion_is_a_lens(self, model: Model) -> bool:
        """Whether every camera's k1, k2 can be a lens over its images (the loader's test, ``check_distortion``:
        the distorted radius increasing to the corners, most of the undistorted image inside the photographed one);
        a planar scene's few tilts let bundle adjustment fit k1 = -47, k2 = 6000 (OpenCV's chessboards)."""
        for group in np.unique(model.group[model.registered]):
            view = int(np.flatnonzero(model.registered & (model.group == group))[0])
            width, height = self.image_sizes[view]
            intrinsics = model.intrinsics[group]
            try:
                check_distortion(intrinsic_matrix(intrinsics), [*intrinsics[3:5], 0, 0], width, height, None)
            except InputError as error:
                self.log(f"the k1, k2 found cannot be a lens: {error}")
                return False
        return True
