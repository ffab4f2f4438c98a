"""Silhouettes from images: threshold + morphology, chroma key, and statistical background subtraction.

Each method maps an (H, W, 3) uint8 RGB image to an (H, W) bool mask (True = object). Holes of a silhouette carve
tunnels into a hull while extra object pixels only loosen it, so every method errs towards the object: the
Middlebury recipe dilates more than it erodes, and chroma key fills holes enclosed by the object.

- :func:`threshold_silhouette`: brightness above a threshold, then dilation and erosion (the Middlebury recipe:
  0.19, dilate 10 px, erode 7 px).
- :func:`chroma_key`: the pixel's chromaticity far from the key colour's (e.g. a blue turntable); too-dark pixels
  are background.
- :class:`BackgroundModel`: per-pixel mean and spread from frames of the empty scene; a pixel is object when its
  colour departs from the background's in chromaticity, or is much darker or brighter than any shading of it
  (Horprasert, Harwood & Davis 1999: brightness and chromaticity distortion). Thresholds come from a target
  detection rate on the background frames themselves.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from .errors import InputError
from .views import as_array, check_choice, check_flag, check_number, check_numbers

Method = Literal["threshold", "chroma", "background"]
METHODS = ("threshold", "chroma", "background")


def _check_image(image: np.ndarray, what: str = "image") -> np.ndarray:
    image = as_array(image, what)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"{what} must be (H, W, 3) uint8 RGB, got {image.dtype} {image.shape}")
    if 0 in image.shape:
        raise InputError(f"{what} is empty ({image.shape[1]}x{image.shape[0]} pixels)")
    return image


def _check_key(key) -> np.ndarray:
    """(3,) float64: a chroma key colour (r, g, b), each 0..255 and not black, or InputError."""
    meaning = "an (r, g, b) colour with values 0..255, not black"
    key = np.array(check_numbers(key, "the key", 3, meaning))
    if np.any(key < 0) or np.any(key > 255) or key.sum() <= 0:
        raise InputError(f"the key must be {meaning}, got {tuple(key.tolist())}")
    return key


def _check_radius(value, name: str) -> int:
    return check_number(value, name, at_least=0, at_most=1000, whole=True, unit="pixels")


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """The mask with every background region not connected to the image border turned to object."""
    padded = np.pad(mask.astype(np.uint8), 1)
    flood = padded.copy()
    cv2.floodFill(flood, None, (0, 0), 2)
    return ((flood != 2) | (padded == 1))[1:-1, 1:-1]


def threshold_silhouette(
    image: np.ndarray,
    *,
    threshold: float = 0.19,
    dilate: int = 10,
    erode: int = 7,
    channel: Literal["max", "gray"] = "max",
) -> np.ndarray:
    """Object where brightness > ``threshold`` (0..1), then dilation by ``dilate`` px and erosion by ``erode`` px.

    ``channel="max"`` takes the brightest channel (a coloured object on black counts fully); "gray" the luma.
    """
    image = _check_image(image)
    check_number(threshold, "threshold", at_least=0, below=1)
    dilate, erode = _check_radius(dilate, "dilate"), _check_radius(erode, "erode")
    check_choice(channel, "channel", ("max", "gray"))
    if channel == "max":
        brightness = image.max(axis=2)
    else:
        brightness = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    mask = (brightness > threshold * 255).astype(np.uint8)
    if dilate:
        mask = cv2.dilate(mask, _disk(dilate))
    if erode:
        mask = cv2.erode(mask, _disk(erode), borderType=cv2.BORDER_REPLICATE)
    return mask.astype(bool)


def chromaticity(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 ``rgb / (r + g + b)`` (zero for black pixels)."""
    rgb = image.astype(np.float32)
    total = rgb.sum(axis=2, keepdims=True)
    return np.divide(rgb, total, out=np.zeros_like(rgb), where=total > 0)


def estimate_key_color(image: np.ndarray, *, border: int = 8, min_brightness: float = 0.15) -> np.ndarray:
    """The median colour of the image's border strips, skipping pixels darker than ``min_brightness`` (frames)."""
    image = _check_image(image)
    check_number(border, "border", at_least=1, whole=True, unit="pixels")
    check_number(min_brightness, "min_brightness", at_least=0, at_most=1)
    strips = np.concatenate(
        [
            image[:border].reshape(-1, 3),
            image[-border:].reshape(-1, 3),
            image[:, :border].reshape(-1, 3),
            image[:, -border:].reshape(-1, 3),
        ]
    )
    bright = strips[strips.max(axis=1) > min_brightness * 255]
    if len(bright) == 0:
        raise InputError("cannot estimate the key colour: the image border is dark; pass key=(r, g, b)")
    return np.median(bright, axis=0)


def chroma_key(
    image: np.ndarray,
    *,
    key=None,
    threshold: float = 0.12,
    min_brightness: float = 0.15,
    open_radius: int = 2,
    fill: bool = True,
    min_area: float = 0.002,
) -> np.ndarray:
    """Object where the pixel's chromaticity is farther than ``threshold`` from the key colour's.

    Args:
        image: (H, W, 3) uint8 RGB. key: the background colour (r, g, b) 0..255; default: estimated from the border
            (:func:`estimate_key_color`).
        threshold: Euclidean distance in chromaticity ``rgb / (r + g + b)`` (0..~1.2).
        min_brightness: pixels whose brightest channel is below this (0..1) are background (black frames).
        open_radius: opening (px) that removes speckle; fill: fill holes enclosed by the object.
        min_area: drop connected components smaller than this fraction of the image.
    """
    image = _check_image(image)
    check_number(threshold, "threshold (a chromaticity distance)", above=0)
    check_number(min_brightness, "min_brightness", at_least=0, at_most=1)
    open_radius = _check_radius(open_radius, "open_radius")
    check_flag(fill, "fill")
    check_number(min_area, "min_area (a fraction of the image)", at_least=0, at_most=1)
    key = estimate_key_color(image) if key is None else _check_key(key)
    key_chroma = (key / key.sum()).astype(np.float32)
    distance = np.linalg.norm(chromaticity(image) - key_chroma, axis=2)
    mask = (distance > threshold) & (image.max(axis=2) >= min_brightness * 255)
    mask = mask.astype(np.uint8)
    if open_radius:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(open_radius))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= min_area * mask.size)
    keep = keep[keep != 0]
    mask = np.isin(labels, keep)
    return fill_holes(mask) if fill else mask


@dataclass(frozen=True)
class BackgroundModel:
    """Per-pixel background statistics (Horprasert et al. 1999).

    Attributes:
        mean: (H, W, 3) float32 expected colour E. spread: (H, W, 3) float32 per-channel standard deviation s.
        brightness_spread: (H, W) float32 RMS of the brightness distortion alpha - 1 over the frames (a).
        chroma_spread: (H, W) float32 RMS of the chromaticity distortion (b).
        thresholds: (tau_cd, tau_low, tau_high): normalised chromaticity distortion above tau_cd, or normalised
            brightness distortion below tau_low / above tau_high, is object.
    """

    mean: np.ndarray
    spread: np.ndarray
    brightness_spread: np.ndarray
    chroma_spread: np.ndarray
    thresholds: tuple[float, float, float]

    @staticmethod
    def _distortions(frames: np.ndarray, mean: np.ndarray, spread: np.ndarray):
        """Brightness distortion alpha and chromaticity distortion CD of (N, H, W, 3) frames."""
        x = frames.astype(np.float32) / spread
        e = mean / spread
        alpha = (x * e).sum(-1) / np.maximum((e * e).sum(-1), 1e-12)
        cd = np.linalg.norm(x - alpha[..., None] * e, axis=-1)
        return alpha, cd

    @classmethod
    def fit(
        cls,
        frames: Sequence[np.ndarray],
        *,
        detection_rate: float = 0.999,
        min_spread: float = 2.0,
        shadow_ratio: float = 0.5,
    ) -> BackgroundModel:
        """Learn the model from N >= 2 frames of the empty scene.

        Args:
            detection_rate: fraction of held-out background-frame pixels the thresholds must call background
                (with 4 or more frames, statistics come from the even frames and the thresholds from the odd).
            min_spread: floor on the per-channel standard deviation (grey levels): noise-free frames stay stable.
            shadow_ratio: pixels down to this fraction of the background brightness count as shaded background
                (the lower brightness threshold is the lower of the detection-rate quantile and this).
        """
        if isinstance(frames, np.ndarray) and frames.ndim == 3:
            raise InputError("BackgroundModel.fit needs a list of background frames, got one image")
        if isinstance(frames, str | bytes) or not hasattr(frames, "__len__"):
            raise InputError(f"BackgroundModel.fit needs a list of background frames, got {type(frames).__name__}")
        if len(frames) < 2:
            raise InputError(f"BackgroundModel.fit needs at least 2 background frames, got {len(frames)}")
        check_number(detection_rate, "detection_rate", above=0.5, below=1)
        check_number(min_spread, "min_spread", above=0, unit="grey levels")
        check_number(shadow_ratio, "shadow_ratio", above=0, below=1)
        checked = [_check_image(frame, f"background frame {index}") for index, frame in enumerate(frames)]
        for index, frame in enumerate(checked):
            if frame.shape != checked[0].shape:
                raise InputError(
                    f"background frame {index} is {_size(frame)}, frame 0 {_size(checked[0])}: all frames of the "
                    "empty scene must have one size (that of the views)"
                )
        stack = np.stack(checked).astype(np.float32)
        statistics = cls._statistics(stack, min_spread)
        # thresholds from frames the statistics did not see (even frames fit, odd frames test): in-sample
        # distortions are smaller than those of new images, which would flag too much background
        held_out = stack[1::2] if len(stack) >= 4 else stack
        fitted = cls._statistics(stack[::2], min_spread) if len(stack) >= 4 else statistics
        normalised_alpha, normalised_cd = cls._normalised(held_out, *fitted)
        tau_cd = float(np.quantile(normalised_cd, detection_rate))
        tail = (1 - detection_rate) / 2
        tau_low = float(np.quantile(normalised_alpha, tail))
        tau_high = float(np.quantile(normalised_alpha, 1 - tail))
        shadow = float(((shadow_ratio - 1) / statistics[2]).min())  # alpha = shadow_ratio, normalised
        return cls(*statistics, (tau_cd, min(tau_low, shadow), tau_high))

    @classmethod
    def _statistics(cls, stack: np.ndarray, min_spread: float):
        mean = stack.mean(axis=0)
        spread = np.maximum(stack.std(axis=0), min_spread)
        alpha, cd = cls._distortions(stack, mean, spread)
        brightness_spread = np.maximum(np.sqrt(((alpha - 1) ** 2).mean(0)), 1e-3)
        chroma_spread = np.maximum(np.sqrt((cd**2).mean(0)), 1e-3)
        return mean, spread, brightness_spread, chroma_spread

    @classmethod
    def _normalised(cls, frames, mean, spread, brightness_spread, chroma_spread):
        alpha, cd = cls._distortions(frames, mean, spread)
        return (alpha - 1) / brightness_spread, cd / chroma_spread

    def classify(self, image: np.ndarray) -> np.ndarray:
        """(H, W) bool object mask of an image of the same scene."""
        image = _check_image(image)
        if image.shape != self.mean.shape:
            raise InputError(
                f"image is {_size(image)} but the background model is {_size(self.mean)}: the frames of the empty "
                "scene must match the views (same camera, same size)"
            )
        normalised_alpha, normalised_cd = self._normalised(
            image[None], self.mean, self.spread, self.brightness_spread, self.chroma_spread
        )
        normalised_alpha, normalised_cd = normalised_alpha[0], normalised_cd[0]
        tau_cd, tau_low, tau_high = self.thresholds
        return (normalised_cd > tau_cd) | (normalised_alpha < tau_low) | (normalised_alpha > tau_high)


def _size(image: np.ndarray) -> str:
    """``"640x480"``: an image's width x height."""
    return f"{image.shape[1]}x{image.shape[0]}"


def compute_silhouettes(images: Sequence[np.ndarray], method: Method, *, background=None, **options) -> list:
    """Masks for every image by ``method``: "threshold", "chroma" or "background" (needs ``background`` frames
    or a fitted :class:`BackgroundModel`). ``options`` go to the method."""
    if not isinstance(method, str) or method not in METHODS:
        raise InputError(f"unknown silhouette method {method!r}; choose from {', '.join(METHODS)}")
    function = {"threshold": threshold_silhouette, "chroma": chroma_key, "background": BackgroundModel.fit}[method]
    allowed = [name for name, p in inspect.signature(function).parameters.items() if p.kind == p.KEYWORD_ONLY]
    unknown = [name for name in options if name not in allowed]
    if unknown:
        raise InputError(
            f"silhouette method {method!r} has no option {unknown[0]!r}; its options: {', '.join(allowed)}"
        )
    if method == "threshold":
        return [threshold_silhouette(image, **options) for image in images]
    if method == "chroma":
        return [chroma_key(image, **options) for image in images]
    if method == "background":
        if background is None:
            raise InputError("method 'background' needs background frames (background=[...]) or a BackgroundModel")
        model = background if isinstance(background, BackgroundModel) else BackgroundModel.fit(background, **options)
        return [model.classify(image) for image in images]


# A backdrop is "dark" when this share of the border's pixels is below the threshold method's level, and "one
# colour" when the border's chromaticities stay within CHROMA_SPREAD of their median and that median is at least
# CHROMA_SATURATION away from grey (1/3, 1/3, 1/3) (a grey or white backdrop cannot be keyed by chromaticity).
DARK_BORDER_SHARE = 0.8
CHROMA_SPREAD = 0.04
CHROMA_SATURATION = 0.06
# A mask with less object than this share of the image, or more than FULL_SHARE, carries no silhouette; one that
# covers more than BORDER_SHARE of the image border has taken the backdrop for object.
EMPTY_SHARE, FULL_SHARE, BORDER_SHARE = 1e-4, 0.98, 0.5


def border_pixels(image: np.ndarray, border: int = 8) -> np.ndarray:
    """(N, 3) uint8: the pixels of the image's four border strips ``border`` px wide."""
    image = _check_image(image)
    return np.concatenate(
        [image[:border].reshape(-1, 3), image[-border:].reshape(-1, 3)]
        + [image[border:-border, :border].reshape(-1, 3), image[border:-border, -border:].reshape(-1, 3)]
    )


def choose_method(images: Sequence[np.ndarray], *, level: float = 0.19) -> tuple[str, str]:
    """Pick the silhouette method that fits the backdrop seen on the images' borders.

    Dark borders (``DARK_BORDER_SHARE`` of their pixels below ``level``, the threshold method's brightness) mean a
    black backdrop: "threshold". Borders of one saturated colour mean a coloured backdrop: "chroma". Anything
    else cannot be separated without a model of the empty scene.

    Args:
        images: a few (H, W, 3) uint8 RGB views (the median view's statistics decide).

    Returns:
        (method, reason): the method and the evidence, for the user and the manifest.

    Raises:
        InputError: the backdrop is neither dark nor one colour (give masks or background frames).
    """
    dark, spread, saturation = [], [], []
    for image in images:
        pixels = border_pixels(image)
        dark.append(float(np.mean(pixels.max(axis=1) < level * 255)))
        bright = pixels[pixels.max(axis=1) >= level * 255]
        if len(bright) < 16:
            spread.append(np.inf)
            saturation.append(0.0)
            continue
        chroma = chromaticity(bright[None])[0]
        median = np.median(chroma, axis=0)
        spread.append(float(np.median(np.linalg.norm(chroma - median, axis=1))))
        saturation.append(float(np.linalg.norm(median - 1 / 3)))
    dark_share, chroma_spread, chroma_saturation = (float(np.median(x)) for x in (dark, spread, saturation))
    if dark_share >= DARK_BORDER_SHARE:
        return "threshold", f"{dark_share:.0%} of the image borders are darker than {level:g} (a dark backdrop)"
    if chroma_spread <= CHROMA_SPREAD and chroma_saturation >= CHROMA_SATURATION:
        return "chroma", (
            f"the image borders are one colour (chromaticity spread {chroma_spread:.3f}, "
            f"{chroma_saturation:.3f} from grey: a coloured backdrop)"
        )
    raise InputError(
        f"cannot choose a silhouette method: the image borders are neither dark ({dark_share:.0%} dark) nor one "
        f"saturated colour (chromaticity spread {chroma_spread:.3f}, {chroma_saturation:.3f} from grey); give "
        "masks in a masks/ folder, or frames of the empty scene (--silhouettes background --background DIR)"
    )


def check_plausible(masks: Sequence[np.ndarray], method: str, names: Sequence[str] | None = None) -> None:
    """Refuse silhouettes that cannot be right: in more than half of the views empty, the whole frame, or covering
    more than ``BORDER_SHARE`` of the image border (the backdrop taken for object; an object may leave the frame
    in some views, not in most).

    Args:
        masks: (H, W) masks, non-zero = object. method: what made them: a silhouette method, or "masks" (the scene's
            masks/ folder), which changes the advice (the files, not a method's level, are to fix).

    Raises:
        InputError: naming the source, the views and the alternatives.
    """
    from_files = method == "masks"
    problems = []
    for view, mask in enumerate(masks):
        mask = as_array(mask, f"mask {view}") != 0
        if mask.ndim != 2 or mask.size == 0:
            raise InputError(f"mask {view} has shape {mask.shape}: masks are (H, W) images")
        share = float(np.count_nonzero(mask)) / mask.size
        edge = np.concatenate([mask[0], mask[-1], mask[1:-1, 0], mask[1:-1, -1]]).mean()
        if share < EMPTY_SHARE:
            problems.append((view, "empty"))
        elif share > FULL_SHARE or edge > BORDER_SHARE:
            problems.append((view, "object over the whole frame" if from_files else "the backdrop taken for object"))
    if 2 * len(problems) > len(masks):
        label = [names[v] if names is not None else str(v) for v, _ in problems[:5]]
        views = f"{len(problems)} of {len(masks)} views ({', '.join(label)}{', ...' if len(problems) > 5 else ''})"
        kinds = " or ".join(sorted({kind for _, kind in problems}))
        if from_files:
            raise InputError(
                f"the masks/ folder's files of {views} are {kinds}: a mask file marks the object with non-zero "
                "values and the background with 0 (a file white or opaque everywhere marks the whole frame); fix the "
                "mask files, or compute silhouettes instead (--silhouettes auto, threshold or chroma)"
            )
        others = ", ".join(m for m in ("auto", "threshold", "chroma") if m != method)
        raise InputError(
            f"the {method!r} silhouettes of {views} are {kinds}: this method does not fit these images; "
            f"try --silhouettes {others}, adjust the method's level, or give masks"
        )


@dataclass(frozen=True)
class SilhouetteOptions:
    """Where a pass gets its silhouettes.

    Attributes:
        method: "auto" (the scene's masks/ when present, else the method the image borders call for:
            :func:`choose_method`), "masks" (the scene's, required), "threshold", "chroma", "background" (needs
            ``background``), or "none" (no silhouettes: passes that can start from the whole box do).
        level: the threshold method's brightness level (0..1; Middlebury's recipe 0.19).
        dilate, erode: the threshold method's morphology, pixels (dilation first).
        key: the chroma key's background colour (r, g, b) 0..255; None: estimated from each image's border.
        key_distance: chromaticity distance from the key beyond which a pixel is object (0..~1.2).
        background: folder of frames of the empty scene (method "background").
    """

    method: Literal["auto", "masks", "threshold", "chroma", "background", "none"] = "auto"
    level: float = 0.19
    dilate: int = 10
    erode: int = 7
    key: tuple[float, float, float] | None = None
    key_distance: float = 0.12
    background: str | None = None

    def validate(self) -> None:
        check_choice(self.method, "the silhouette method", ("auto", "masks", "none", *METHODS))
        check_number(self.level, "the silhouette level", at_least=0, below=1)
        _check_radius(self.dilate, "dilate")
        _check_radius(self.erode, "erode")
        if self.key is not None:
            _check_key(self.key)
        check_number(self.key_distance, "the key distance", above=0, below=1.5)
        if self.background is not None and not isinstance(self.background, str | os.PathLike):
            raise InputError(f"background must be a folder (a path), got {type(self.background).__name__}")
        if self.method == "background" and self.background is None:
            raise InputError("silhouettes by 'background' need a folder of empty-scene frames (--background DIR)")

    def padding(self, method: str) -> int:
        """Pixels by which ``method``'s silhouettes reach beyond the object's outline: the threshold method's
        dilation less its erosion (a conservative mask, for the hull); 0 for the others."""
        return max(self.dilate - self.erode, 0) if method == "threshold" else 0

    def method_arguments(self, method: str) -> dict:
        """Keyword arguments of :func:`compute_silhouettes` for ``method`` ("threshold" or "chroma")."""
        if method == "threshold":
            return {"threshold": self.level, "dilate": self.dilate, "erode": self.erode}
        if method == "chroma":
            return {"key": self.key, "threshold": self.key_distance}
        return {}
