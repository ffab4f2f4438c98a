"""Plane-sweep stereo reference, float64: warping through plane homographies, per-pixel terms, box sums, costs.

The computation is defined by the reference's three steps below; the operation all three backends provide
(module ``sweep``, same name and arguments) is ``sweep_winner``, the steps applied to every plane and reduced:

- Images are grey float32 (H, W); pixel centres at integers. A homography (3, 3) maps a reference pixel
  ``(u, v, 1)`` to a source pixel (up to scale) for one plane.
- ``plane_terms`` samples each source bilinearly at the mapped position (valid when it falls within
  ``[0, W - 1] x [0, H - 1]`` and in front) and writes per-pixel terms for the cost: "ssd" ``[(x - y)^2, valid]``,
  "sad" ``[|x - y|, valid]``, "ncc" ``[y, y^2, x y, valid]``, x the reference, y the warped source; invalid pixels
  hold zeros, and so do the pixels off the reference's mask ``ref_mask`` (H, W) float32 0 / 1 when one is given:
  a window is then the masked pixels in it only (the reference's own window sums below are of ``[m x, m x^2, m]``),
  so the background beside an outline does not vote for the depth that aligns the outlines. Shape (S, T, H, W).
- ``box_sums`` adds each (H, W) image over the w x w window around every pixel, clipped at the image border, with
  running sums: the cost per pixel does not depend on w.
- ``plane_cost`` turns the window sums into one cost per pixel: a source counts at a pixel only when its whole
  (clipped, masked) window is valid and holds a pixel; a source's cost is the per-window mean squared or absolute
  difference ("ssd", "sad") or ``1 - NCC`` with zero-mean normalised cross-correlation ("ncc"; pixels whose
  reference window is flat, variance < ``SWEEP_FLAT`` grey levels^2, get no NCC). The sources fall in two sides
  of the reference (``source_sides`` (S,) 0 / 1; None: all on side 0); the pixel's cost is the lower of the two
  sides' mean costs over their counting sources (Kang, Szeliski & Chai 2001's temporal selection: what one side
  cannot see near an occluding contour, the other can). No counting source: +inf.
- ``sweep_winner`` is the operation the backends provide: the three steps above for every plane of ``homographies``
  (D, S, 3, 3), in order, each plane's cost (H, W) folded at once into a winner-take-all reduction by
  ``winner_update``, so the (D, H, W) volume is only stored when ``keep_volume``; keyword ``ref_mask`` (H, W) float32
  0 / 1 or None (every pixel), as in ``plane_terms`` (``contract.reference_images`` forms the reference's images
  whose window sums every backend reads). Returns the reduction ``state``
  (``N_STATE``, H, W) float32 (rows ``BEST, LOWER, UPPER, LEFT, RIGHT``: the best cost, the costs of the planes
  before and after the best, the best cost left and right off the best's neighbourhood; then two running minima),
  ``index``
  (H, W) int32 (the best plane, the first one on ties; 0 where every plane is +inf) and the volume or None.

The NumPy reference keeps the steps apart; the compiled backends fuse them and keep every array on the device
between planes. They take one more keyword, ``windows``, the way they form the window sums: "running" (terms with
the column running sums, then row running sums: the cost per pixel does not depend on w — what a CPU wants),
"direct" (one thread per (plane, pixel) adds its w x w window's samples itself and writes the cost: w^2 samples
per source, no scratch traffic, every thread independent — what a GPU wants), or "auto" (direct on CUDA,
running on the CPU; ``uses_direct_windows``). Either way the costs go through the same reduction. The cost codes,
``SWEEP_FLAT``, the state's rows and the window methods are in ``kernels/contract.py``.
"""

import numpy as np

from ..contract import (
    BEST,
    LEFT,
    LOWER,
    N_STATE,
    NCC,
    PREFIX,
    PREVIOUS,
    RIGHT,
    SAD,
    SSD,
    SWEEP_FLAT,
    TERMS,
    UPPER,
    checked_sides,
    reference_images,
    uses_direct_windows,
)


def plane_terms(ref, sources, homographies, cost, ref_mask=None, *, device="cpu"):
    """Per-pixel cost terms (S, T, H, W) float32 of each source warped onto the reference for one plane, zero off
    the reference's mask ``ref_mask`` (H, W) float32 0 / 1 (None: every pixel)."""
    height, width = ref.shape
    n_sources, source_height, source_width = sources.shape
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    terms = np.zeros((n_sources, TERMS[cost], height, width), np.float32)
    x = ref.astype(np.float64).ravel()
    for s in range(n_sources):
        h = homographies[s] @ pixels
        in_front = h[2] > 0
        safe = np.where(in_front, h[2], 1.0)
        su, sv = h[0] / safe, h[1] / safe
        valid = in_front & (su >= 0) & (su <= source_width - 1) & (sv >= 0) & (sv <= source_height - 1)
        if ref_mask is not None:
            valid &= np.asarray(ref_mask).ravel() > 0
        su, sv = np.where(valid, su, 0.0), np.where(valid, sv, 0.0)
        u0 = np.minimum(np.floor(su).astype(np.int64), source_width - 2)
        v0 = np.minimum(np.floor(sv).astype(np.int64), source_height - 2)
        fu, fv = su - u0, sv - v0
        image = sources[s].astype(np.float64)
        y = (1 - fv) * ((1 - fu) * image[v0, u0] + fu * image[v0, u0 + 1]) + fv * (
            (1 - fu) * image[v0 + 1, u0] + fu * image[v0 + 1, u0 + 1]
        )
        if cost == SSD:
            rows = [(x - y) ** 2]
        elif cost == SAD:
            rows = [np.abs(x - y)]
        else:
            rows = [y, y * y, x * y]
        for t, row in enumerate([*rows, np.ones_like(x)]):
            terms[s, t] = np.where(valid, row, 0.0).reshape(height, width)
    return terms


def box_sums(images, window, *, device="cpu"):
    """Sums (N, H, W) float32 of images (N, H, W) over the clipped w x w window around each pixel."""
    radius = window // 2
    n, height, width = images.shape
    padded = np.zeros((n, height + 1, width + 1))
    padded[:, 1:, 1:] = np.cumsum(np.cumsum(images.astype(np.float64), axis=1), axis=2)
    r0 = np.clip(np.arange(height) - radius, 0, height)
    r1 = np.clip(np.arange(height) + radius + 1, 0, height)
    c0 = np.clip(np.arange(width) - radius, 0, width)
    c1 = np.clip(np.arange(width) + radius + 1, 0, width)
    total = padded[:, r1][:, :, c1] - padded[:, r0][:, :, c1] - padded[:, r1][:, :, c0] + padded[:, r0][:, :, c0]
    return total.astype(np.float32)


def plane_cost(boxed_terms, ref_sums, cost, source_sides=None, *, device="cpu"):
    """One plane's cost (H, W) float32 from the window sums of its terms (S, T, H, W) and the reference's window
    sums ``ref_sums`` (3, H, W) = [sum m x, sum m x^2, sum m], m the mask (1 without one: the window's pixel
    count); ``source_sides`` (S,) 0 / 1 (None: all 0) says which side of the reference each source lies on."""
    boxed = boxed_terms.astype(np.float64)
    sum_x, sum_xx, count = (ref_sums[i].astype(np.float64) for i in range(3))
    full = (boxed[:, -1] >= count - 0.5) & (count > 0.5)  # the whole (clipped, masked) window is valid there
    count = np.where(count > 0.5, count, 1.0)  # a window with no masked pixel: no cost (``full`` is False)
    if cost != NCC:
        per_source = boxed[:, 0] / count
    else:
        sum_y, sum_yy, sum_xy = boxed[:, 0], boxed[:, 1], boxed[:, 2]
        var_x = sum_xx - sum_x * sum_x / count
        var_y = sum_yy - sum_y * sum_y / count
        covariance = sum_xy - sum_x * sum_y / count
        textured = (var_x > SWEEP_FLAT * count) & (var_y > SWEEP_FLAT * count)
        ncc = covariance / np.sqrt(np.where(textured, var_x * var_y, 1.0))
        per_source = 1.0 - ncc
        full &= textured
    sides = checked_sides(source_sides, len(boxed))
    best = np.full(count.shape, np.inf)
    for side in (0, 1):  # the mean over each side's counting sources; the lower side wins
        mine = full & (sides == side)[:, None, None]
        counting = mine.sum(axis=0)
        total = np.where(mine, per_source, 0.0).sum(axis=0)
        best = np.minimum(best, np.where(counting > 0, total / np.maximum(counting, 1), np.inf))
    return best.astype(np.float32)


def new_winner_state(height, width):
    """(N_STATE, H, W) float32 state (all +inf) and (H, W) int32 winner index for ``winner_update``."""
    return np.full((N_STATE, height, width), np.inf, np.float32), np.zeros((height, width), np.int32)


def winner_update(state, index, cost, plane):
    """Fold plane number ``plane`` (its costs (H, W)) into the reduction, in place.

    ``LEFT`` is the minimum over planes <= best - 2 (taken when the winner last changed), ``RIGHT`` over planes
    >= best + 2 (since); ``PREFIX`` is the minimum over planes <= plane - 2 and ``PREVIOUS`` the last plane's cost.
    """
    better = cost < state[BEST]
    state[UPPER] = np.where(~better & (index + 1 == plane), cost, state[UPPER])
    state[RIGHT] = np.where(~better & (plane >= index + 2), np.minimum(state[RIGHT], cost), state[RIGHT])
    state[LEFT] = np.where(better, state[PREFIX], state[LEFT])
    state[LOWER] = np.where(better, state[PREVIOUS], state[LOWER])
    state[UPPER] = np.where(better, np.inf, state[UPPER])
    state[RIGHT] = np.where(better, np.inf, state[RIGHT])
    index[...] = np.where(better, plane, index)
    state[BEST] = np.where(better, cost, state[BEST])
    state[PREFIX] = np.minimum(state[PREFIX], state[PREVIOUS])
    state[PREVIOUS] = cost


def sweep_winner(
    ref,
    sources,
    homographies,
    cost,
    window,
    chunk=1,
    keep_volume=False,
    *,
    ref_mask=None,
    source_sides=None,
    windows="auto",
    device="cpu",
):
    """Winner-take-all over the planes of ``homographies`` (D, S, 3, 3): (state, index, volume or None); windows
    of the masked pixels only when ``ref_mask`` (H, W) float32 0 / 1 is given.

    ``chunk`` planes are processed together by the compiled backends (their scratch memory is about
    ``contract.sweep_scratch_bytes``); the reference takes one plane at a time whatever it is, and has one way of
    forming the window sums whatever ``windows`` says (it is checked, not used).
    """
    uses_direct_windows(windows, device)
    height, width = ref.shape
    n_planes = homographies.shape[0]
    ref = ref.astype(np.float32)
    ref_sums = box_sums(reference_images(ref, ref_mask), window)
    state, index = new_winner_state(height, width)
    volume = np.empty((n_planes, height, width), np.float32) if keep_volume else None
    for plane in range(n_planes):
        terms = plane_terms(ref, sources, homographies[plane], cost, ref_mask)
        boxed = box_sums(terms.reshape(-1, height, width), window).reshape(terms.shape)
        costs = plane_cost(boxed, ref_sums, cost, source_sides)
        winner_update(state, index, costs, plane)
        if volume is not None:
            volume[plane] = costs
    return state, index, volume
