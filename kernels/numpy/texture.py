"""Texture baking reference, float64: the colour of each texel of an atlas, sampled in the view chosen for it.

Contract (module ``texture``, same names and arguments in every backend):

- ``texel_colours(P, images, points, views, gains)``: ``P`` (V, 3, 4) camera projections ``pixel ~ P [X; 1]`` (third
  row: the depth along the camera's axis); ``images`` (V, H, W, 3) uint8 RGB; ``points`` (T, 3) the texels'
  world points (on the surface); ``views`` (T,) int32 the view each texel is taken from (valid: the host checks);
  ``gains`` (V, 3, 2): per view and channel the gain (``[..., TEXTURE_GAIN]``) and offset (``[..., TEXTURE_OFFSET]``,
  levels) of the seam levelling. Returns (T, 3) colours (float64 here, float32 in the compiled backends), levels
  in [0, 255]: ``clip(gain * sample + offset, 0, 255)`` per channel, where ``sample`` is the bilinear sample of the
  texel's view at the point's projection (u, v) = (h0 / h2, h1 / h2), h = P [X; 1], with pixel centres at integer
  coordinates (pixel (row, col) at (u, v) = (col, row)) and (u, v) first clamped to [0, W - 1] x [0, H - 1] (the
  border replicated). A point at depth h2 <= ``RASTER_NEAR`` has no projection: its colour is 0.
"""

from __future__ import annotations

import numpy as np

from ..contract import RASTER_NEAR, TEXTURE_GAIN, TEXTURE_OFFSET


def bilinear(images, views, u, v) -> np.ndarray:
    """(T, 3) float64 bilinear samples of ``images[views]`` at (u, v), already clamped into the image."""
    _, height, width, _ = images.shape
    col0 = np.minimum(np.floor(u).astype(np.int64), width - 1)
    row0 = np.minimum(np.floor(v).astype(np.int64), height - 1)
    fx, fy = (u - col0)[:, None], (v - row0)[:, None]
    col1, row1 = np.minimum(col0 + 1, width - 1), np.minimum(row0 + 1, height - 1)
    top = (1 - fx) * images[views, row0, col0] + fx * images[views, row0, col1]
    bottom = (1 - fx) * images[views, row1, col0] + fx * images[views, row1, col1]
    return (1 - fy) * top + fy * bottom


def texel_colours(P, images, points, views, gains, *, device="cpu"):
    P, gains = np.asarray(P, np.float64), np.asarray(gains, np.float64)
    points, views = np.asarray(points, np.float64), np.asarray(views, np.int64)
    _, height, width, _ = images.shape
    h = np.einsum("tij,tj->ti", P[views, :, :3], points) + P[views, :, 3]
    in_front = h[:, 2] > RASTER_NEAR
    depth = np.where(in_front, h[:, 2], 1.0)
    u = np.clip(np.where(in_front, h[:, 0] / depth, 0.0), 0, width - 1)
    v = np.clip(np.where(in_front, h[:, 1] / depth, 0.0), 0, height - 1)
    sample = bilinear(np.asarray(images, np.float64), views, u, v)
    colour = np.clip(gains[views, :, TEXTURE_GAIN] * sample + gains[views, :, TEXTURE_OFFSET], 0.0, 255.0)
    return np.where(in_front[:, None], colour, 0.0)
