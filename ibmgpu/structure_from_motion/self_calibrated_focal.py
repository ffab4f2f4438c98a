"""A focal length for structure from motion without EXIF: self-calibration of image triplets (``focal="self"``).

For each of the image triplets that share the most tracks (every pair of the three verified), the trifocal
tensor by RANSAC (:func:`ibmgpu.ransac_trifocal`) gives three projective cameras (:func:`ibmgpu.cameras_from_trifocal`),
and the absolute dual quadric with one focal length (:func:`ibmgpu.focal_from_self_calibration`) gives the
focal. The estimate is the median over the triplets that gave one, accepted only when they agree (their
spread, the interquartile range over the median, at most :data:`MAX_SPREAD`), when at least :data:`MIN_ESTIMATES`
triplets gave one, and when it lies in :data:`FOCAL_RANGE` times the longer side; otherwise the caller keeps its
prior and says why. A triplet's focal is only as good as its baseline: three views 45 degrees apart give it to a
few per cent, three 22 degrees apart (a 16-view ring's neighbours) can be off by a factor of 3 (measured, README),
so the agreement test is what makes the estimate safe to use; bundle adjustment refines it either way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse

from ..errors import InputError
from ..selfcalibration import focal_from_self_calibration
from ..trifocal import cameras_from_trifocal, ransac_trifocal
from .tracks import Tracks, VerifiedPair

MAX_TRIPLETS = 6  # triplets tried, those sharing the most tracks first
MIN_SHARED_TRACKS = 30  # tracks a triplet must share (RANSAC of the tensor draws 7 at a time)
MIN_ESTIMATES = 3  # triplets that must give a focal for the median to count
MAX_SPREAD = 0.15  # interquartile range / median of the triplets' focals above which they disagree
FOCAL_RANGE = (0.2, 20.0)  # accepted focal / longer image side (a 136 to 3 degree field of view)
TRIFOCAL_THRESHOLD = 3.0  # pixels, RANSAC's (the default of ransac_trifocal: twice the temple's 90th percentile)
# RANSAC's draws per triplet: its tracks passed the pairs' F tests, so most are inliers (half of them: 880 draws of 7
# at 99.9 %)
TRIFOCAL_DRAWS = 1000


@dataclass
class SelfCalibratedFocal:
    """focal: the accepted focal (pixels) or None; estimates: each triplet's focal (pixels) or its error, by triplet;
    reason: why the focal was accepted or not (one line)."""

    focal: float | None
    estimates: dict[tuple[int, int, int], float | str]
    reason: str


def shared_triplets(
    tracks: Tracks, pairs: list[VerifiedPair], views: np.ndarray
) -> list[tuple[tuple[int, int, int], int]]:
    """Triplets (i < j < k) of ``views`` whose three pairs are all verified, with the number of tracks all three
    observe, most first (at least :data:`MIN_SHARED_TRACKS`): per verified pair, its common tracks times the
    track-image incidence matrix."""
    members = np.asarray(views, np.int64)
    n_images = int(max(tracks.image.max(initial=0), members.max(initial=0))) + 1
    incidence = scipy.sparse.csc_matrix(
        (np.ones(len(tracks.track)), (tracks.track, tracks.image)), shape=(tracks.count, n_images)
    )
    linked = {(p.i, p.j) for p in pairs if p.i in members and p.j in members}
    found = []
    for i, j in sorted(linked):
        common = incidence[:, i].multiply(incidence[:, j])
        shared = np.asarray((common.T @ incidence).todense()).ravel()
        for k in members[members > j]:
            if shared[k] >= MIN_SHARED_TRACKS and (i, k) in linked and (j, k) in linked:
                found.append(((int(i), int(j), int(k)), int(shared[k])))
    return sorted(found, key=lambda item: (-item[1], item[0]))


def triplet_pixels(tracks: Tracks, pixels: np.ndarray, triplet: tuple[int, int, int]) -> list[np.ndarray]:
    """(N, 2) pixels in each image of ``triplet`` of the N tracks all three observe (``pixels``: per observation)."""
    common = None
    for image in triplet:
        ids = tracks.track[tracks.image == image]
        common = ids if common is None else np.intersect1d(common, ids)
    rows = []
    for image in triplet:
        where = np.flatnonzero(tracks.image == image)
        order = np.argsort(tracks.track[where])
        chosen = where[order][np.searchsorted(tracks.track[where][order], common)]
        rows.append(pixels[chosen])
    return rows


def self_calibrated_focal(
    tracks: Tracks, pixels: np.ndarray, pairs: list[VerifiedPair], views: np.ndarray, image_size: tuple[int, int]
) -> SelfCalibratedFocal:
    """One camera's focal length from its images ``views`` by self-calibration of its best-connected triplets.

    Args:
        tracks: the tracks; pixels: (O, 2) keypoint pixels of each observation of ``tracks`` (undistorted as far
            as known); pairs: the verified pairs; views: the images of one camera (one size); image_size: theirs.
    """
    width, height = image_size
    estimates: dict[tuple[int, int, int], float | str] = {}
    triplets = shared_triplets(tracks, pairs, views)
    for triplet, _ in triplets[:MAX_TRIPLETS]:
        x1, x2, x3 = triplet_pixels(tracks, pixels, triplet)
        try:
            fit = ransac_trifocal(x1, x2, x3, threshold=TRIFOCAL_THRESHOLD, max_iterations=TRIFOCAL_DRAWS)
            cameras = np.stack(cameras_from_trifocal(fit.tensor))
            estimates[triplet] = focal_from_self_calibration(cameras, (width, height))
        except InputError as error:
            estimates[triplet] = str(error).split(":")[0]
    focals = np.array([f for f in estimates.values() if isinstance(f, float)])
    longer = max(width, height)
    if len(focals) < MIN_ESTIMATES:
        return SelfCalibratedFocal(
            None,
            estimates,
            f"{len(focals)} of {len(estimates)} triplets gave a focal ({len(triplets)} share {MIN_SHARED_TRACKS}+ "
            f"tracks), {MIN_ESTIMATES} needed",
        )
    median = float(np.median(focals))
    quartiles = np.percentile(focals, [25, 75])
    spread = float((quartiles[1] - quartiles[0]) / median)
    described = f"median {median:.1f} px of {len(focals)} triplets, quartiles {quartiles[0]:.0f}-{quartiles[1]:.0f}"
    if spread > MAX_SPREAD:
        return SelfCalibratedFocal(
            None, estimates, f"{described}: the triplets disagree (spread {spread:.2f} > {MAX_SPREAD:g})"
        )
    low, high = FOCAL_RANGE
    if not low * longer <= median <= high * longer:
        return SelfCalibratedFocal(
            None, estimates, f"{described}: outside {low:g}-{high:g} x the longer side ({longer} px)"
        )
    return SelfCalibratedFocal(median, estimates, f"{described}, spread {spread:.2f}")


__all__ = ["SelfCalibratedFocal", "self_calibrated_focal", "shared_triplets"]
