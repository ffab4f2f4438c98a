"""``ibmgpu.sfm``: photographs -> :class:`Reconstruction`, the stages of this package in order.

images -> features (SIFT, RootSIFT) -> pairs to match -> descriptor matching (kernel) -> geometric verification
(F RANSAC) -> tracks (union-find) -> incremental reconstruction with bundle adjustment -> merged model.

Camera groups: the images of one size share one camera (focal, principal point, k1, k2), as photos from one
camera do; images of another size get their own. The focal length of a group comes from ``focal`` (given: held
fixed), else from the EXIF of its photos (a prior, refined by bundle adjustment), else from a prior of
:data:`FOCAL_PRIOR` times the longer side (refined), or with ``focal="self"`` from self-calibration of image
triplets where they agree (refined); which one is said in ``Reconstruction.focal_source``.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Sequence
from glob import escape as glob_escape
from pathlib import Path
from typing import Literal

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..io.images import folder_images, read_mask, read_rgb
from ..pipelines import DEFAULT_EXECUTION, Execution, bar
from ..views import check_number
from .features import exif_focal_pixels, extract_features
from .incremental import MIN_VIEWS_FOR_INTRINSICS, Incremental, IncrementalOptions, Model, project, rotation_matrix
from .matching import match_pair, plan_pairs
from .reconstruction import Observations, Reconstruction
from .self_calibrated_focal import self_calibrated_focal
from .tracks import build_tracks, verify_pair

Order = Literal["ring", "video", "unordered"]

FOCAL_PRIOR = 1.2  # focal prior / longer image side without EXIF (COLMAP's default prior, a ~45 degree view)
MIN_FEATURES = 50  # an image with fewer keypoints cannot register (PnP needs 15 inliers among its matches)
VERIFY_THRESHOLD = 1.5  # pixels (Sampson distance) per 1000 pixels of image diagonal, at least 1.5 px
MAX_FOCAL_RESTARTS = 3  # new passes of the incremental reconstruction from a refined focal length
FOCAL_RESTART_CHANGE = 0.02  # relative change of the focal length during a pass that calls for another
# a pass that will restart stops early once the focal estimates of two successive global adjustments agree within
# this share (a third of FOCAL_RESTART_CHANGE), so that the next pass, from that estimate, need not restart again:
# templeSparseRing's first pass (768 px prior) estimates 1205, 1467, 1481, 1524, 1531 px at 4, 5, 7, 9, 12 of its 16
# images and ends at 1529 px, dinoSparseRing's 2085, 3384, 3281, 3299 px at 4, 5, 7, 9 images and its next pass
# ends at 3282 px; a test of 1 % would stop the temple at 7 images, 3.4 % short, and its next pass would restart
FOCAL_SETTLED = FOCAL_RESTART_CHANGE / 3
# ... and only with this many images registered: a few views along a ring's arc settle on a focal they do not keep
# (dinoSparseRing's second pass: 3244 and 3228 px at 4 and 5 images of a partial model, 3282 px at the end)
SETTLED_MIN_VIEWS = 8
MIN_PAIR_INLIERS = 15  # verified matches a pair needs to enter the view graph (COLMAP: 15)
# bundle adjustments while a model grows stop when an iteration lowers the cost by less than this share; the final
# ones (``final``) at FINAL_COST_TOLERANCE. On templeSparseRing the growth's global adjustments fall by
# 0.4-2 % in their first iterations, then creep at 1e-6 to 1e-5 of the cost per iteration for up to 40 more (the
# focal length's valley): 0.005-0.03 % of the cost that the next adjustments would take anyway
GROWTH_COST_TOLERANCE = 1e-5
# the model's last adjustments: at 1e-6 the temple's and the dino's cameras, aligned to their calibrations, are those
# of 1e-10 (bundle_adjust's default) to 1e-4 degree and 1e-5 of the radius, in 0.5-0.7 s less (the final global
# adjustment ran its 50 iterations at 1e-10, creeping)
FINAL_COST_TOLERANCE = 1e-6


def mask_files(folder: str | Path, names: Sequence[str]) -> list[Path]:
    """The mask file of each image name in ``folder``: the same file name, else the same stem in any format."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"masks folder {folder} does not exist")
    found = []
    for name in names:
        candidates = [folder / name, *sorted(folder.glob(glob_escape(Path(name).stem) + ".*"))]
        path = next((c for c in candidates if c.is_file()), None)
        if path is None:
            raise InputError(f"no mask for {name} in {folder} (same file name, or the same stem in any format)")
        found.append(path)
    return found


def _load(
    images, masks, allow_truncated: bool = False
) -> tuple[list[str], list[np.ndarray], list[Path | None], list[np.ndarray] | None]:
    """Names, RGB arrays, paths (None for arrays) and masks of the ``images`` argument (a folder, paths or arrays)."""
    if isinstance(images, str | Path):
        folder = Path(images)
        paths = folder_images(folder)
        if not paths:
            raise InputError(f"no images (.png, .jpg, ...) in {folder}")
    elif isinstance(images, Sequence) and images and all(isinstance(p, str | Path) for p in images):
        paths = [Path(p) for p in images]
    else:
        paths = None
    if paths is not None:
        names = [p.name for p in paths]
        arrays = [read_rgb(p, allow_truncated=allow_truncated) for p in paths]
    else:
        if not isinstance(images, Sequence):
            raise InputError(
                "images must be a folder, a list of image paths or a list of (H, W, 3) arrays, "
                f"got {type(images).__name__}"
            )
        arrays = [np.asarray(a) for a in images]
        for index, array in enumerate(arrays):
            if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
                raise InputError(
                    f"images[{index}] must be an (H, W, 3) uint8 RGB array, got {array.dtype} {array.shape}"
                )
        names = [f"image{index:04d}.png" for index in range(len(arrays))]
        paths = [None] * len(arrays)
    if len(arrays) < 2:
        raise InputError(f"structure from motion needs at least 2 images, got {len(arrays)}")
    if len(set(names)) != len(names):
        raise InputError("two images have the same file name; give every image its own name")
    mask_arrays = None
    if masks is not None:
        if isinstance(masks, str | Path):
            mask_arrays = [read_mask(path) for path in mask_files(masks, names)]
        else:
            mask_arrays = [np.asarray(m, bool) for m in masks]
        for name, array, mask in zip(names, arrays, mask_arrays, strict=True):
            if mask.shape != array.shape[:2]:
                raise InputError(
                    f"the mask of {name} is {mask.shape[1]}x{mask.shape[0]}, "
                    f"the image {array.shape[1]}x{array.shape[0]}"
                )
    return names, arrays, paths, mask_arrays


def _copies(arrays: Sequence[np.ndarray], names: Sequence[str]) -> dict[int, str]:
    """Images that are pixel for pixel another, earlier one (a photo copied twice into the folder): index -> reason.
    Two photos from one spot have no parallax, and a copy registers at its original's pose while pulling the focal
    length (seen: 384-931 px over passes)."""
    first: dict[tuple, int] = {}
    copies = {}
    for view, array in enumerate(arrays):
        key = (array.shape, hashlib.sha1(np.ascontiguousarray(array).data).hexdigest())
        if key in first:
            copies[view] = f"the same pixels as {names[first[key]]} (a copy: no parallax)"
        else:
            first[key] = view
    return copies


def _bundle_adjuster(tracks, pixels, options: IncrementalOptions, fixed_focal: bool, execution: Execution):
    """The ``adjust(model, window, free_intrinsics, final)`` callback of :class:`Incremental`: bundle adjustment of
    the model. ``window`` None: global, every pose free but the first registered image's (the gauge; the scale is held
    by the distance to the farthest camera, see :class:`~.bundle.Fixed`); else local: the poses of ``window`` and
    the points they see are free, the other poses that see those points hold them in place. ``final``: the cost
    tolerance :data:`FINAL_COST_TOLERANCE`, else :data:`GROWTH_COST_TOLERANCE`."""
    from .bundle import INTRINSIC_NAMES, BundleProblem, Fixed, bundle_adjust

    def adjust(model: Model, window, free_intrinsics: tuple[str, ...], final: bool = False) -> None:
        rows = np.flatnonzero(model.observation_mask(tracks))
        if window is not None:
            seen = np.unique(tracks.track[rows[np.isin(tracks.image[rows], window)]])
            rows = rows[np.isin(tracks.track[rows], seen)]
        if len(rows) == 0:
            return
        views = np.flatnonzero(model.registered)
        fixed = [model.order[0]] if window is None else [v for v in views if v not in window]
        point_ids = np.unique(tracks.track[rows])
        view_slot = np.full(len(model.registered), -1)
        view_slot[views] = np.arange(len(views))
        point_slot = np.full(tracks.count, -1)
        point_slot[point_ids] = np.arange(len(point_ids))
        held = tuple(name for name in INTRINSIC_NAMES if name not in free_intrinsics or (fixed_focal and name == "f"))
        problem = BundleProblem(
            poses=model.poses[views],
            intrinsics=model.intrinsics,
            points=model.points[point_ids],
            pose_index=view_slot[tracks.image[rows]].astype(np.int32),
            intrinsic_index=model.group[tracks.image[rows]].astype(np.int32),
            point_index=point_slot[tracks.track[rows]].astype(np.int32),
            pixels=pixels[rows],
        )
        result = bundle_adjust(
            problem,
            loss="huber",
            loss_scale=options.loss_scale,
            fix=Fixed(poses=tuple(int(view_slot[v]) for v in fixed), intrinsics=held),
            max_iterations=50 if window is None else 20,
            cost_tolerance=FINAL_COST_TOLERANCE if final else GROWTH_COST_TOLERANCE,
            backend=execution.backend,
            device=execution.device,
        )
        model.poses[views] = result.poses
        model.intrinsics[:] = result.intrinsics
        model.points[point_ids] = result.points

    return adjust


def _camera_prior(sizes, focal, exif_focals, log) -> tuple[np.ndarray, np.ndarray, str, bool]:
    """Intrinsics (C, 5) of one camera per image size, each image's group (V,), the focal source, whether the focal
    is held fixed; ``exif_focals``: per image the EXIF focal in pixels or None."""
    distinct = sorted(set(sizes), key=sizes.index)
    group = np.array([distinct.index(s) for s in sizes])
    intrinsics, sources = [], []
    for index, (width, height) in enumerate(distinct):
        members = np.flatnonzero(group == index)
        exif = [exif_focals[m] for m in members if exif_focals[m]]
        if focal is not None:
            f, source = float(focal), f"given ({focal:g} px"
        elif exif:
            f, source = float(np.median(exif)), f"exif ({np.median(exif):.1f} px"
        else:
            f = FOCAL_PRIOR * max(width, height)
            source = f"prior {FOCAL_PRIOR} x longer side ({f:.1f} px"
        intrinsics.append([f, (width - 1) / 2, (height - 1) / 2, 0.0, 0.0])
        sources.append(source)
        plan = "held fixed" if focal is not None else "to be refined by bundle adjustment"
        log(f"camera {index} ({width}x{height}, {len(members)} images): focal {source}, {plan})")
    if len(distinct) > 1:
        log(f"images of {len(distinct)} sizes: one camera per size")
    return np.array(intrinsics), group, sources, focal is not None


def _self_calibrate_focals(intrinsics, group, sources, exif_focals, sizes, tracks, keypoints, verified, log):
    """``focal="self"``: each camera without EXIF focals gets the focal of :func:`self_calibrated_focal` in
    ``intrinsics`` (in place) where the triplets agree on one, else keeps its prior (said). The new sources, and per
    camera what self-calibration found (for ``choices``: the outcome, the reason, each triplet's estimate)."""
    pixels = np.array([keypoints[v][f] for v, f in zip(tracks.image, tracks.feature, strict=True)]).reshape(-1, 2)
    sources, found_by_camera = list(sources), []
    for index in range(len(intrinsics)):
        members = np.flatnonzero(group == index)
        if exif_focals is not None and any(exif_focals[m] for m in members):
            log(f"camera {index}: EXIF focal kept (self-calibration is for images without one)")
            found_by_camera.append({"camera": index, "used": False, "reason": "EXIF focal kept"})
            continue
        started = time.perf_counter()
        found = self_calibrated_focal(tracks, pixels, verified, members, sizes[members[0]])
        took = f"{time.perf_counter() - started:.1f} s"
        found_by_camera.append(
            {
                "camera": index,
                "used": found.focal is not None,
                "reason": found.reason,
                "estimates_px": {
                    "-".join(map(str, triplet)): round(value, 1) if isinstance(value, float) else value
                    for triplet, value in found.estimates.items()
                },
            }
        )
        if found.focal is None:
            kept = f"the {sources[index]}) is kept"
            log(f"camera {index}: no focal from self-calibration ({found.reason}; {took}); {kept}")
            continue
        intrinsics[index, 0] = found.focal
        sources[index] = f"self-calibration of image triplets ({found.reason}"
        log(f"camera {index}: focal {found.focal:.1f} px from self-calibration ({found.reason}; {took})")
    return sources, found_by_camera


def _focal_outcome(sources: list[str], fixed_focal: bool, model: Model) -> str:
    """Each camera's focal source (from :func:`_camera_prior`) closed with what became of it: held fixed, refined
    by bundle adjustment, or kept at the prior because too few of the camera's images were registered."""
    described = []
    for group, source in enumerate(sources):
        registered = int(np.count_nonzero(model.registered & (model.group == group)))
        if fixed_focal:
            outcome = "held fixed"
        elif int(model.registered.sum()) >= MIN_VIEWS_FOR_INTRINSICS and registered:
            outcome = "refined by bundle adjustment"
        else:
            outcome = f"not refined: {int(model.registered.sum())} images registered, {MIN_VIEWS_FOR_INTRINSICS} needed"
        described.append(f"{source}, {outcome})")
    return "; ".join(described)


def sfm(
    images,
    *,
    focal: float | Literal["self"] | None = None,
    masks=None,
    order: Order = "unordered",
    options: IncrementalOptions | None = None,
    allow_truncated: bool = False,
    densify: bool = False,
    client=None,
    execution: Execution = DEFAULT_EXECUTION,
) -> Reconstruction:
    """Cameras and sparse points from uncalibrated photographs (structure from motion).

    Args:
        images: a folder of images, a list of image paths, or a list of (H, W, 3) uint8 RGB arrays.
        focal: the focal length in pixels of every image (held fixed); None: EXIF, else a prior, refined; "self":
            for images without EXIF, the focal of a self-calibration of their image triplets where the triplets
            agree on one (:mod:`ibmgpu.structure_from_motion.self_calibrated_focal`), else the prior (said), refined.
        masks: a folder of masks (same names) or a list of (H, W) bool; features are taken on the object only.
        order: how the images were taken: "ring" (a closed loop in order), "video" (a sequence), "unordered".
        options: :class:`IncrementalOptions`.
        allow_truncated: decode truncated image files (with a warning) instead of refusing them.
        densify: add quasi-dense points by matching propagation between registered neighbours
            (:func:`ibmgpu.structure_from_motion.densify.densify`: for low-texture objects; cameras unchanged).
        client: a ``distributed.Client``: features per image and matching per pair run on its workers, which read
            the images (and masks) from their paths (:mod:`ibmgpu.structure_from_motion.distributed`; the same
            result); None: in this process.
        execution: backend, device, progress bars and the log of the choices.

    Returns:
        The :class:`Reconstruction`; images that could not be registered have ``cameras[i] = None`` and a reason
        in ``unregistered``.

    Raises:
        InputError: fewer than two images, unreadable or inconsistent input, or no pair of images that overlaps.
    """
    log = execution.log
    if order not in ("ring", "video", "unordered"):
        raise InputError(f"order must be one of ring, video, unordered, got {order!r}")
    names, arrays, paths, mask_arrays = _load(images, masks, allow_truncated)
    sizes = [(a.shape[1], a.shape[0]) for a in arrays]
    exif = [None if p is None else exif_focal_pixels(p, *size) for p, size in zip(paths, sizes, strict=True)]
    copies = _copies(arrays, names)

    started = time.perf_counter()
    if client is not None:
        from .distributed import features_and_matches

        if paths[0] is None or (masks is not None and not isinstance(masks, str | Path)):
            raise InputError(
                "a distributed run reads the images (and masks) from shared storage: give a folder or image paths "
                "(and a masks folder), not arrays"
            )
        pixels, colours, matches, contrast, plan = features_and_matches(
            client, paths, sizes, mask_paths=None if masks is None else mask_files(masks, names), order=order,
            allow_truncated=allow_truncated, execution=execution,
        )  # fmt: skip
        counts = [len(p) for p in pixels]
        pairs = list(matches)
        where = f" on {len(client.scheduler_info()['workers'])} Dask workers"
    else:
        progress = bar(execution.progress, "features", "image", len(arrays))
        features, contrast = extract_features(arrays, mask_arrays, progress=progress.update if progress else None)
        if progress:
            progress.close()
        counts = [len(f) for f in features]
        plan = plan_pairs([f.descriptors for f in features], order=order)
        usable = np.array([c >= MIN_FEATURES and v not in copies for v, c in enumerate(counts)])
        pairs = [(i, j) for i, j in plan.pairs if usable[i] and usable[j]]
        matches = {}
        progress = bar(execution.progress, "matching", "pair", len(pairs))
        for i, j in pairs:
            matches[i, j] = match_pair(
                features[i].descriptors, features[j].descriptors, backend=execution.backend, device=execution.device
            )
            if progress:
                progress.update()
        if progress:
            progress.close()
        pixels, colours, where = [f.pixels for f in features], [f.colors for f in features], ""
    log(
        f"features: SIFT contrast threshold {contrast} (chosen from the images), "
        f"{int(np.median(counts))} per image (median)"
    )
    log(f"pairs: {plan.scheme}; {len(pairs)} pairs to match")
    putative = sum(len(found) for found in matches.values())
    log(
        f"matching: {putative} putative matches over {len(pairs)} pairs{where}; features and matching "
        f"{time.perf_counter() - started:.1f} s"
    )
    result = reconstruct_from_matches(
        pixels,
        matches,
        sizes,
        names=names,
        colors=colours,
        focal=focal,
        exif_focals=exif,
        options=options,
        execution=execution,
        choices={"order": order, "contrast_threshold": contrast, "pairs": plan.scheme},
        left_out=copies,
    )
    if densify:
        from .densify import densify as add_quasi_dense_points
        from .densify import neighbour_pairs

        pairs = neighbour_pairs(result)
        progress = bar(execution.progress, "densify", "pair", len(pairs))
        try:
            result = add_quasi_dense_points(
                result, arrays, pairs=pairs, execution=execution, progress=progress.update if progress else None
            )
        except InputError as error:  # the sparse model stands: said, not lost
            log(f"warning: no quasi-dense points added ({error}); the sparse reconstruction is kept")
        if progress:
            progress.close()
    return result


def reconstruct_from_matches(
    keypoints: Sequence[np.ndarray],
    matches: dict[tuple[int, int], np.ndarray],
    image_sizes: Sequence[tuple[int, int]],
    *,
    names: Sequence[str] | None = None,
    colors: Sequence[np.ndarray] | None = None,
    focal: float | Literal["self"] | None = None,
    exif_focals: Sequence[float | None] | None = None,
    options: IncrementalOptions | None = None,
    execution: Execution = DEFAULT_EXECUTION,
    choices: dict | None = None,
    left_out: dict[int, str] | None = None,
) -> Reconstruction:
    """Structure from motion from matched keypoints on: verification, tracks, incremental reconstruction.

    Args:
        keypoints: V (K_i, 2) float64 keypoint pixels (pixel centres at integer coordinates).
        matches: (i, j) with i < j -> (M, 2) int keypoint indices (into i, into j), putative (outliers allowed).
        image_sizes: V (width, height).
        names, colors: image names (default image0000.png, ...) and V (K_i, 3) uint8 keypoint colours (default grey).
        focal, exif_focals, options, execution: as for :func:`sfm`.
        choices: automatic choices made before (stored with the result).
        left_out: image index -> why it takes no part (e.g. a copy of another image): unregistered with that reason.
    """
    log = execution.log
    options = options or IncrementalOptions()
    self_calibrating = isinstance(focal, str) and focal == "self"
    if self_calibrating:
        focal = None
    elif focal is not None:
        focal = check_number(focal, "focal", at_least=1, at_most=1e6, unit='(pixels, or "self")')
    n_views = len(keypoints)
    if n_views < 2:
        raise InputError(f"structure from motion needs at least 2 images, got {n_views}")
    if len(image_sizes) != n_views:
        raise InputError(f"image_sizes has {len(image_sizes)} entries for {n_views} images")
    names = list(names) if names is not None else [f"image{v:04d}.png" for v in range(n_views)]
    if colors is None:
        colors = [np.full((len(k), 3), 128, np.uint8) for k in keypoints]
    sizes = [(int(w), int(h)) for w, h in image_sizes]
    intrinsics, group, focal_sources, fixed_focal = _camera_prior(
        sizes, focal, exif_focals if exif_focals is not None else [None] * n_views, log
    )
    choices = dict(choices or {})
    counts = [len(k) for k in keypoints]
    unregistered: dict[str, str] = {}
    usable = np.array([c >= MIN_FEATURES for c in counts])
    for v in np.flatnonzero(~usable):
        unregistered[names[v]] = f"only {counts[v]} features (at least {MIN_FEATURES} needed)"
        log(f"warning: {names[v]} has only {counts[v]} features; it is left out")
    for v, reason in (left_out or {}).items():
        if usable[v]:
            usable[v] = False
            unregistered[names[v]] = reason
            log(f"warning: {names[v]} is left out: {reason}")
    if usable.sum() < 2:
        few = [f"{names[v]} ({counts[v]})" for v in np.flatnonzero(np.array(counts) < MIN_FEATURES)]
        raise InputError(
            f"{int(usable.sum())} of {n_views} images can take part (at least 2 needed): "
            + (f"too few features (at least {MIN_FEATURES}) in {', '.join(few[:8])}{' ...' if len(few) > 8 else ''}; "
               "SIFT finds no corners in flat, blurred or overexposed images" if few else "")
            + ("; " if few and left_out else "")
            + ("; ".join(f"{names[v]}: {reason}" for v, reason in (left_out or {}).items()) if left_out else "")
        )  # fmt: skip

    diagonal = max(float(np.hypot(w, h)) for w, h in sizes)
    threshold = max(VERIFY_THRESHOLD, VERIFY_THRESHOLD * diagonal / 1000)
    choices["verification_threshold_px"] = round(threshold, 3)
    verified = []
    started = time.perf_counter()
    progress = bar(execution.progress, "verification", "pair", len(matches))
    for (i, j), found in sorted(matches.items()):
        if usable[i] and usable[j]:
            found = np.asarray(found, np.int64).reshape(-1, 2)
            pair = verify_pair(
                i,
                j,
                keypoints[i],
                keypoints[j],
                found,
                threshold=threshold,
                min_inliers=MIN_PAIR_INLIERS,
                backend=execution.backend,
                device=execution.device,
            )
            if pair is not None:
                verified.append(pair)
        if progress:
            progress.update()
    if progress:
        progress.close()
    log(
        f"verified pairs: {len(verified)} of {len(matches)} "
        f"(F RANSAC at {threshold:.2f} px, >= {MIN_PAIR_INLIERS} inliers); {time.perf_counter() - started:.1f} s"
    )
    if not verified:
        putative = max((len(found) for found in matches.values()), default=0)
        raise InputError(
            f"no two images overlap: no pair has {MIN_PAIR_INLIERS} matches that agree on one epipolar geometry "
            f"(the most putative matches of a pair: {putative}; features per image: {min(counts)}-{max(counts)}). "
            "Photos of one object from different viewpoints are needed: identical photos, or ones taken from one "
            "spot, have no parallax"
        )
    linked = np.zeros(n_views, bool)
    for pair in verified:
        linked[[pair.i, pair.j]] = True
    for v in np.flatnonzero(usable & ~linked):
        unregistered[names[v]] = "no verified matches with any other image (no overlap)"
        log(f"warning: {names[v]} shares no verified matches with any other image; it is left out")

    tracks = build_tracks(verified, counts)
    log(f"tracks: {tracks.count} (seen in 2 or more images)")
    if self_calibrating:
        focal_sources, choices["focal_self_calibration"] = _self_calibrate_focals(
            intrinsics, group, focal_sources, exif_focals, sizes, tracks, keypoints, verified, log
        )
    choices["focal_prior_px"] = [round(float(f), 3) for f in intrinsics[:, 0]]
    mapper = Incremental(
        keypoints,
        tracks,
        verified,
        intrinsics,
        group,
        options,
        adjust=None,
        log=log,
        verify_threshold=threshold,
        image_sizes=sizes,
    )
    mapper.adjust = _bundle_adjuster(tracks, mapper.pixels, options, fixed_focal, execution)
    available = usable & linked
    model, stopped = None, None  # the best complete pass; (start intrinsics, images) of the largest stopped one
    for attempt in range(1, MAX_FOCAL_RESTARTS + 2):
        may_restart = not fixed_focal and attempt <= MAX_FOCAL_RESTARTS
        found = _registration_pass(mapper, available, attempt, may_restart, execution)
        if found is None:
            break
        prior, refined = mapper.initial_intrinsics[:, 0], found.intrinsics[:, 0]
        if found.stopped:
            if stopped is None or found.registered.sum() > stopped[1]:
                stopped = (mapper.initial_intrinsics.copy(), int(found.registered.sum()))
        else:
            if model is None or found.registered.sum() >= model.registered.sum():
                model = found
            change = np.max(np.abs(refined / prior - 1))
            if not may_restart or change <= FOCAL_RESTART_CHANGE:
                break
        # a focal prior far off (a narrow lens: 3300 px for 640 px images) bends the first views' geometry; the
        # model refines it, and a new pass from the refined focal registers what the first could not
        log(
            f"focal refined from {', '.join(f'{f:.1f}' for f in prior)} to {', '.join(f'{f:.1f}' for f in refined)} "
            f"px ({found.registered.sum()} images registered): restarting the reconstruction from it"
        )
        mapper.initial_intrinsics = mapper.initial_intrinsics.copy()
        mapper.initial_intrinsics[:, 0] = refined  # the focal length only: the rest is refined again at the end
        mapper.failed_seeds.clear()
    if stopped is not None and (model is None or model.registered.sum() < stopped[1]):
        # rare: the passes from the refined focal registered fewer images than a stopped one had; that one again,
        # to its end
        log(f"the passes after the one stopped at {stopped[1]} images registered fewer: that pass again, complete")
        mapper.initial_intrinsics = stopped[0]
        mapper.failed_seeds.clear()
        found = _registration_pass(mapper, available, attempt + 1, False, execution)
        if found is not None and (model is None or found.registered.sum() >= model.registered.sum()):
            model = found
    if model is None:
        raise InputError("no pair of images qualifies as the initial pair (too few matches or too little parallax)")
    for v in np.flatnonzero(available & ~model.registered):
        unregistered[names[v]] = "could not be registered (too few 2D-3D matches with the model)"
        log(f"warning: {names[v]} could not be registered")
    choices["focal_px"] = [round(float(f), 3) for f in model.intrinsics[:, 0]]
    choices["radial_distortion"] = "estimated (k1, k2)" if mapper.distortion_kept else "none (did not lower the error)"
    focal_source = _focal_outcome(focal_sources, fixed_focal, model)
    return _result(names, sizes, keypoints, colors, tracks, mapper.pixels, model, unregistered, focal_source, choices)


def _registration_pass(
    mapper: Incremental, available: np.ndarray, attempt: int, may_restart: bool, execution: Execution
) -> Model | None:
    """One pass of the incremental reconstruction from ``mapper.initial_intrinsics``. With ``may_restart`` the pass
    stops early (the model comes back ``stopped``, not finished) once its focal length has moved by more than
    :data:`FOCAL_RESTART_CHANGE` from the pass's start and two successive global adjustments agree on it within
    :data:`FOCAL_SETTLED`, with :data:`SETTLED_MIN_VIEWS` images registered: the rest of the pass would only be
    redone from that focal."""
    start = mapper.initial_intrinsics[:, 0].copy()
    previous: list[np.ndarray] = []

    def settled(model: Model) -> bool:
        focal = model.intrinsics[:, 0].copy()
        steady = bool(previous) and np.max(np.abs(focal / previous[-1] - 1)) <= FOCAL_SETTLED
        previous.append(focal)
        moved = np.max(np.abs(focal / start - 1)) > FOCAL_RESTART_CHANGE
        return steady and moved and int(model.registered.sum()) >= SETTLED_MIN_VIEWS

    mapper.stop_pass = settled if may_restart else None
    started = time.perf_counter()
    progress = bar(execution.progress, f"registration (pass {attempt})", "image", int(available.sum()))
    found = mapper.run(available, progress.update if progress else None)
    if progress:
        progress.close()
    mapper.stop_pass = None
    if found is not None:
        how = (
            f"stopped at {int(found.registered.sum())} images registered, its focal settled"
            if found.stopped
            else f"{int(found.registered.sum())} images registered"
        )
        execution.log(f"pass {attempt}: {how}; {time.perf_counter() - started:.1f} s")
    return found


def _result(
    names, sizes, keypoints, colors, tracks, pixels, model: Model, unregistered, focal_source, choices
) -> Reconstruction:
    rows = np.flatnonzero(model.observation_mask(tracks))
    point_ids = np.unique(tracks.track[rows])
    slot = np.full(tracks.count, -1)
    slot[point_ids] = np.arange(len(point_ids))
    observations = Observations(
        slot[tracks.track[rows]].astype(np.int64), tracks.image[rows], tracks.feature[rows], pixels[rows]
    )
    colours = np.zeros((len(point_ids), 3))
    np.add.at(
        colours,
        observations.point,
        np.array(
            [colors[v][f] for v, f in zip(observations.image, observations.feature, strict=True)], np.float64
        ).reshape(-1, 3),
    )
    colours /= np.maximum(np.bincount(observations.point, minlength=len(point_ids)), 1)[:, None]
    cameras, distortion = [], np.zeros((len(names), 2))
    errors = np.full(len(names), np.nan)
    for v, (width, height) in enumerate(sizes):
        if not model.registered[v]:
            cameras.append(None)
            continue
        intr = model.intrinsics[model.group[v]]
        K = np.array([[intr[0], 0, intr[1]], [0, intr[0], intr[2]], [0, 0, 1.0]])
        cameras.append(Camera(K, rotation_matrix(model.poses[v, :3]), model.poses[v, 3:], width, height))
        distortion[v] = intr[3:5]
        mine = observations.image == v
        if mine.any():
            projected, _ = project(model.poses[v], intr, model.points[point_ids[observations.point[mine]]])
            errors[v] = float(np.mean(np.linalg.norm(projected - observations.pixel[mine], axis=1)))
    return Reconstruction(
        names,
        sizes,
        cameras,
        distortion,
        list(keypoints),
        model.points[point_ids].copy(),
        np.clip(np.rint(colours), 0, 255).astype(np.uint8),
        observations,
        errors,
        unregistered,
        focal_source,
        choices,
    )


__all__ = ["reconstruct_from_matches", "sfm"]
