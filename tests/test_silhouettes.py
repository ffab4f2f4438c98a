"""Silhouette methods on synthetic images with known masks."""

import numpy as np
import pytest

from ibmgpu.silhouettes import BackgroundModel, chroma_key, compute_silhouettes, fill_holes, threshold_silhouette
from ibmgpu.synthetic import make_scene


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_threshold_recovers_an_object_on_black_conservatively():
    scene = make_scene("torus", 3, width=96, height=72, noise=4.0)
    for image, truth in zip(scene.images, scene.masks, strict=True):
        plain = threshold_silhouette(image, threshold=0.1, dilate=0, erode=0)
        assert iou(plain, truth) > 0.95
        recipe = threshold_silhouette(image, threshold=0.1)  # dilate 10, erode 7: a net growth
        assert np.all(recipe[truth & plain]) and recipe.sum() >= plain.sum()


def test_chroma_key_on_a_blue_background():
    scene = make_scene("dented_box", 3, width=96, height=72, background=(40, 60, 200), noise=3.0)
    for image, truth in zip(scene.images, scene.masks, strict=True):
        mask = chroma_key(image, open_radius=1)
        assert iou(mask, truth) > 0.9
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        chroma_key(np.zeros((4, 4), np.uint8))


def test_fill_holes_keeps_border_background():
    mask = np.zeros((9, 9), bool)
    mask[2:7, 2:7] = True
    mask[4, 4] = False
    filled = fill_holes(mask)
    assert filled[4, 4] and not filled[0, 0] and filled.sum() == 25


def test_background_model_detects_object_and_ignores_shadows():
    rng = np.random.default_rng(3)
    height, width = 48, 64
    backdrop = np.zeros((height, width, 3))
    backdrop[..., 0] = np.linspace(60, 200, width)[None]
    backdrop[..., 1] = np.linspace(180, 90, height)[:, None]
    backdrop[..., 2] = 120
    frames = [np.clip(backdrop + rng.normal(0, 3, backdrop.shape), 0, 255).astype(np.uint8) for _ in range(12)]
    model = BackgroundModel.fit(frames, detection_rate=0.999)
    image = backdrop.copy()
    truth = np.zeros((height, width), bool)
    truth[10:30, 20:40] = True
    image[truth] = [200, 40, 220]  # an object of another colour
    shadow = np.zeros_like(truth)
    shadow[35:45, 5:60] = True
    image[shadow] *= 0.7  # a shadow: darker, same chromaticity
    image = np.clip(image + rng.normal(0, 3, image.shape), 0, 255).astype(np.uint8)
    mask = model.classify(image)
    assert mask[truth].mean() > 0.99
    assert mask[shadow].mean() < 0.05
    assert mask[~truth & ~shadow].mean() < 0.01
    # the dispatcher fits the same model (same frames, same defaults): the same mask
    np.testing.assert_array_equal(compute_silhouettes([image], "background", background=frames)[0], mask)
    with pytest.raises(ValueError, match="at least 2 background frames"):
        BackgroundModel.fit(frames[:1])
    with pytest.raises(ValueError, match="needs background frames"):
        compute_silhouettes([image], "background")
    with pytest.raises(ValueError, match="unknown silhouette method"):
        compute_silhouettes([image], "magic")
