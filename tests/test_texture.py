"""Texture mapping: the baking kernel's parity and its bilinear convention, the labelling (alpha-expansion against
exhaustive search, every face from a view that sees it), seam levelling against a known gain, a held-out view
rendered from the textured mesh against the photograph (better than per-vertex colours), the output files, and bad
input."""

import itertools

import numpy as np
import pytest
import trimesh
from skimage.metrics import structural_similarity

from ibmgpu import Camera, backends, memory
from ibmgpu.camera import look_at
from ibmgpu.errors import InputError, MemoryBudgetError
from ibmgpu.outputs import WriteError
from ibmgpu.raster import visible_vertex_colours
from ibmgpu.synthetic import make_scene
from ibmgpu.texture import (
    TextureOptions,
    alpha_expansion,
    labelling_energy,
    render_textured,
    render_vertex_coloured,
    sample_atlas,
    save_textured_mesh,
    texture_mesh,
)

HELD_OUT = 0


def bake_inputs(rng, n_views=3, height=40, width=50, n_texels=4000):
    images = rng.integers(0, 256, (n_views, height, width, 3), dtype=np.uint8)
    K = np.array([[60.0, 0, 25], [0, 60.0, 20], [0, 0, 1]])
    P = np.stack([K @ np.hstack([np.eye(3), [[0.1 * v], [0.0], [3.0]]]) for v in range(n_views)])
    points = rng.normal(size=(n_texels, 3)) * 0.8  # some project outside the image: clamped
    points[:10, 2] = -4.0  # behind the cameras: colour 0
    views = rng.integers(0, n_views, n_texels).astype(np.int32)
    gains = np.stack([np.stack([rng.uniform(0.7, 1.3, 3), rng.uniform(-20, 20, 3)], axis=1) for _ in range(n_views)])
    return P, images, points, views, gains


def test_texel_colours_parity(backend_device, rng):
    backend, device = backend_device
    inputs = bake_inputs(rng)
    reference = backends.resolve("texel_colours", "numpy", "cpu")(*inputs)
    found = backends.resolve("texel_colours", backend, device)(*inputs)
    worst = float(np.abs(found - reference).max())
    print(f"texel_colours {backend} on {device}: worst error {worst:.3g} levels over {len(found)} texels")
    assert worst < 1e-3, f"{backend} on {device}: worst error {worst} levels"
    assert np.all(reference[:10] == 0) and np.all(found[:10] == 0)


def test_reference_samples_bilinearly_at_pixel_centres():
    """An image linear in (col, row) is reproduced exactly by a bilinear sample at any projection inside it, and a
    projection on a pixel centre reads that pixel."""
    height, width = 20, 30
    rows, cols = np.mgrid[0:height, 0:width]
    image = np.stack([cols * 4, rows * 6, 200 - cols * 2 - rows * 3], axis=-1).astype(np.uint8)[None]
    P = np.hstack([np.eye(3), np.zeros((3, 1))])[None]  # (u, v) = (X / Z, Y / Z)
    uv = np.random.default_rng(1).uniform([0, 0], [width - 1, height - 1], (500, 2))
    uv[:3] = [[3, 4], [0, 0], [width - 1, height - 1]]
    points = np.column_stack([uv * 2.0, np.full(len(uv), 2.0)])
    gains = np.array([[[1.0, 0.0]] * 3])
    colours = backends.resolve("texel_colours", "numpy", "cpu")(P, image, points, np.zeros(len(uv), np.int32), gains)
    expected = np.stack([uv[:, 0] * 4, uv[:, 1] * 6, 200 - uv[:, 0] * 2 - uv[:, 1] * 3], axis=1)
    np.testing.assert_allclose(colours, expected, atol=1e-9)
    np.testing.assert_array_equal(colours[0], image[0, 4, 3])


def test_alpha_expansion_against_exhaustive_search():
    """On small random Potts problems the expansion's energy is within the factor 2 Boykov et al. prove of the
    optimum found by enumerating every labelling, and never above the start."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        n_faces, n_labels = 7, 3
        data = rng.uniform(0, 1, (n_faces, n_labels))
        data[rng.uniform(size=data.shape) < 0.2] = 1e9
        data[np.arange(n_faces), rng.integers(0, n_labels, n_faces)] = rng.uniform(0, 1, n_faces)  # each feasible
        pairs = np.array([(i, j) for i in range(n_faces) for j in range(i + 1, n_faces) if rng.uniform() < 0.4])
        pairs = pairs.reshape(-1, 2)
        weights = rng.uniform(0, 0.8, len(pairs))
        start = np.argmin(data, axis=1)
        found = alpha_expansion(data, pairs, weights, start)
        best = min(
            labelling_energy(data, pairs, weights, np.array(labels))
            for labels in itertools.product(range(n_labels), repeat=n_faces)
        )
        energy = labelling_energy(data, pairs, weights, found)
        assert energy <= labelling_energy(data, pairs, weights, start) + 1e-12
        assert energy <= 2 * best + 1e-9, (energy, best)


@pytest.fixture(scope="module")
def sphere_scene():
    """A textured sphere seen by 12 views (160x120) and an icosphere of 642 vertices on it (vertices ~3 px apart
    in the images, coarser than the texture's detail: the case a texture atlas is for)."""
    scene = make_scene("sphere", 12, width=160, height=120, radius=2.0)
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    return scene, mesh


def held_out_scores(scene, image, covered):
    """PSNR (dB) and mean SSIM of ``image`` against the held-out photograph inside its mask (and the coverage)."""
    truth = scene.images[HELD_OUT]
    inside = scene.masks[HELD_OUT] & covered
    error = image[inside].astype(np.float64) - truth[inside]
    psnr = 10 * np.log10(255.0**2 / np.mean(error**2))
    _, ssim_map = structural_similarity(truth, image, channel_axis=2, data_range=255, full=True)
    return psnr, float(ssim_map.mean(axis=2)[inside].mean())


def texture_from_others(scene, mesh, images=None, **options):
    views = [v for v in range(len(scene.cameras)) if v != HELD_OUT]
    images = scene.images if images is None else images
    cameras = [scene.cameras[v] for v in views]
    return texture_mesh(mesh, cameras, [images[v] for v in views], TextureOptions(**options), backend="numpy"), views


def test_held_out_view_textured_beats_vertex_colours(sphere_scene):
    scene, mesh = sphere_scene
    textured, views = texture_from_others(scene, mesh)
    image, covered = render_textured(textured.mesh, textured.uv, textured.atlas, scene.cameras[HELD_OUT])
    cameras = [scene.cameras[v] for v in views]
    colours = visible_vertex_colours(mesh, cameras, [scene.images[v] for v in views], backend="numpy")
    flat, flat_covered = render_vertex_coloured(mesh, colours, scene.cameras[HELD_OUT])
    np.testing.assert_array_equal(covered, flat_covered)
    psnr, ssim = held_out_scores(scene, image, covered)
    psnr_flat, ssim_flat = held_out_scores(scene, flat, covered)
    print(f"held-out view: textured PSNR {psnr:.2f} dB SSIM {ssim:.4f}; per-vertex {psnr_flat:.2f} dB {ssim_flat:.4f}")
    print(textured.report)
    assert psnr > psnr_flat + 1.0 and ssim > ssim_flat
    assert psnr > 38.0


def test_every_face_gets_a_view_that_sees_it(sphere_scene):
    scene, mesh = sphere_scene
    from ibmgpu.raster import render_depth_and_faces
    from ibmgpu.texture import face_view_quality

    textured, views = texture_from_others(scene, mesh)
    cameras = [scene.cameras[v] for v in views]
    pixels, _ = face_view_quality(mesh, cameras, render_depth_and_faces(cameras, mesh, backend="numpy"))
    seen = pixels.max(axis=0) > 0
    assert seen.mean() > 0.5
    assert np.all(pixels[textured.labels[seen], np.flatnonzero(seen)] > 0)
    start, end = textured.report["energy_start_end"]
    assert end < start  # the smoothness term merged labels


def test_seam_levelling_undoes_a_darkened_view(sphere_scene):
    """One view's photograph darkened by 0.6: its fitted gain comes out near 1 / 0.6 against the anchor, and the
    held-out view rendered from the levelled texture is closer to the photograph than without levelling."""
    scene, mesh = sphere_scene
    plain, views = texture_from_others(scene, mesh)
    np.testing.assert_allclose(plain.gains[:, :, 0], 1.0, atol=0.05)  # one exposure in every view: nothing to level
    counts = np.bincount(plain.labels, minlength=len(views))
    darkened = int(np.argsort(counts)[-2])  # a view that textures many faces, not the anchor (the most)
    images = scene.images.copy()
    images[views[darkened]] = np.round(images[views[darkened]] * 0.6).astype(np.uint8)
    scores = {}
    for level in (True, False):
        textured, _ = texture_from_others(scene, mesh, images, level_seams=level)
        image, covered = render_textured(textured.mesh, textured.uv, textured.atlas, scene.cameras[HELD_OUT])
        scores[level] = held_out_scores(scene, image, covered)[0]
        if level:
            assert textured.report["anchor_view"] != darkened
            mid_grey = textured.gains[darkened, :, 0] * 0.6 * 128 + textured.gains[darkened, :, 1]
            print("levelled mid-grey of the darkened view:", mid_grey, "gains", textured.gains[darkened])
            np.testing.assert_allclose(mid_grey, 128, atol=128 * 0.12)
    print(f"held-out PSNR with a darkened view: levelled {scores[True]:.2f} dB, not levelled {scores[False]:.2f} dB")
    assert scores[True] > scores[False] + 0.5


def test_local_offsets_close_a_seam_and_fade_away_from_it():
    """A strip of 2 x 20 squares (80 triangles), the left half from view 0, the right from view 1, which sees every
    seam vertex 24 levels brighter: the offsets close the seam (the two sides within 1 level there, each moving
    about half way), and each patch, with one seam, moves as a whole (its far end by the same offset)."""
    from ibmgpu.texture import local_offsets, seam_samples

    columns = 21
    vertex = lambda row, col: row * columns + col  # noqa: E731
    faces, labels = [], []
    for col in range(columns - 1):
        faces += [[vertex(0, col), vertex(0, col + 1), vertex(1, col)], [vertex(0, col + 1), vertex(1, col + 1),
                                                                          vertex(1, col)]]  # fmt: skip
        labels += [int(col >= 10)] * 2  # the squares from column 10 on: view 1
    faces, labels = np.array(faces), np.array(labels, np.int32)
    seams = seam_samples(faces, labels)
    colours_a = np.full((len(seams), 3), 100.0)
    colours_b = colours_a + 24.0  # view 1 (b > a in seam_samples) brighter
    corner, offsets = local_offsets(faces, labels, seams, colours_a, colours_b)
    assert len(seams) == 2 and set(seams[:, 0]) == {vertex(0, 10), vertex(1, 10)}
    at = {}
    for f, label in enumerate(labels):
        for k in range(3):
            at[(int(faces[f, k]), int(label))] = corner[f, k]
    left, right = at[(vertex(0, 10), 0)], at[(vertex(0, 10), 1)]
    np.testing.assert_allclose(100 + left - (124 + right), 0, atol=1.0)
    assert np.all(left > 8) and np.all(right < -8)
    # with one seam each, a patch moves as a whole (no gradient, no new seam inside it): its far end within 10 %
    np.testing.assert_allclose(at[(vertex(0, 0), 0)], left, rtol=0.1)
    np.testing.assert_allclose(at[(vertex(1, 20), 1)], right, rtol=0.1)


def small_textured(rng):
    mesh = trimesh.creation.box()
    uv = rng.uniform(0.05, 0.95, (len(mesh.vertices), 2))
    atlas = rng.integers(0, 256, (16, 24, 3), dtype=np.uint8)
    return mesh, uv, atlas


def test_glb_and_obj_round_trip(tmp_path, rng):
    mesh, uv, atlas = small_textured(rng)
    save_textured_mesh(mesh, uv, atlas, tmp_path / "model.glb")
    loaded = trimesh.load(tmp_path / "model.glb", force="mesh")
    np.testing.assert_allclose(loaded.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_allclose(loaded.visual.uv, uv, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(loaded.visual.material.baseColorTexture.convert("RGB")), atlas)
    # trimesh's own reading of the uv convention agrees with ours: quadrants of one colour each, uv inside them
    quadrants = np.zeros((16, 24, 3), np.uint8)
    quadrants[:8, :12], quadrants[:8, 12:], quadrants[8:, :12], quadrants[8:, 12:] = (
        (255, 0, 0),
        (0, 255, 0),
        (0, 0, 255),
        (9, 9, 9),
    )
    inner = rng.uniform(0.1, 0.9, (len(uv), 2)) * 0.5 + 0.5 * rng.integers(0, 2, (len(uv), 2))
    save_textured_mesh(mesh, inner, quadrants, tmp_path / "quadrants.glb")
    loaded = trimesh.load(tmp_path / "quadrants.glb", force="mesh")
    theirs = trimesh.visual.color.uv_to_color(loaded.visual.uv, loaded.visual.material.baseColorTexture)[:, :3]
    np.testing.assert_array_equal(theirs, np.round(sample_atlas(quadrants, inner)).astype(np.uint8))
    written = save_textured_mesh(mesh, uv, atlas, tmp_path / "model.obj")
    assert [p.name for p in written] == ["model.obj", "model.mtl", "model.png"]
    loaded = trimesh.load(tmp_path / "model.obj", force="mesh", process=False)
    np.testing.assert_array_equal(np.asarray(loaded.visual.material.image.convert("RGB")), atlas)
    np.testing.assert_allclose(loaded.visual.uv, uv, atol=1e-6)


def test_sample_atlas_reads_texel_centres(rng):
    atlas = rng.integers(0, 256, (8, 12, 3), dtype=np.uint8)
    rows, cols = rng.integers(0, 8, 50), rng.integers(0, 12, 50)
    uv = np.column_stack([(cols + 0.5) / 12, 1 - (rows + 0.5) / 8])
    np.testing.assert_allclose(sample_atlas(atlas, uv), atlas[rows, cols], atol=1e-9)


def test_failed_obj_write_leaves_nothing(tmp_path, rng):
    mesh, uv, atlas = small_textured(rng)
    (tmp_path / "model.png").mkdir()  # the PNG cannot be written
    with pytest.raises(WriteError):
        save_textured_mesh(mesh, uv, atlas, tmp_path / "model.obj")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.png"]


def test_bad_input(sphere_scene, monkeypatch):
    scene, mesh = sphere_scene
    cameras, images = scene.cameras[:3], list(scene.images[:3])
    with pytest.raises(InputError, match="no faces"):
        texture_mesh((mesh.vertices, np.zeros((0, 3), int)), cameras, images)
    faces = np.vstack([mesh.faces, [[0, 0, 1]]])
    with pytest.raises(InputError, match="1 degenerate"):
        texture_mesh((mesh.vertices, faces), cameras, images)
    with pytest.raises(InputError, match="extension|.glb or .obj"):
        save_textured_mesh(mesh, np.zeros((len(mesh.vertices), 2)), np.zeros((4, 4, 3), np.uint8), "x.ply")
    R, t = look_at(2 * cameras[0].center, 4 * cameras[0].center)  # beyond camera 0, looking away from the sphere
    blind = Camera(cameras[0].K, R, t).with_image_size(*cameras[0].image_size)
    with pytest.raises(InputError, match="view 1 sees no face"):
        texture_mesh(mesh, [cameras[0], blind], images[:2])

    def no_atlas(*args, **kwargs):
        raise AssertionError("the atlas was made before the memory check")

    monkeypatch.setattr("ibmgpu.texture.parametrize", no_atlas)
    memory.set_memory_budget(400 << 20)  # the z-buffers (257 MiB with the reference) fit
    try:
        with pytest.raises(MemoryBudgetError, match="texture atlas"):
            texture_mesh(mesh, cameras, images, TextureOptions(texels_per_pixel=1e4), backend="numpy")
    finally:
        memory.set_memory_budget(None)


def test_hull_verb_writes_a_textured_mesh(tmp_path, capsys):
    from ibmgpu.cli import main

    folder = make_scene("sphere", 8, width=64, height=48).write(tmp_path / "sphere")
    out = tmp_path / "hull.obj"
    assert main(["hull", str(folder), "--resolution", "32", "--texture", "--out", str(out), "--quiet"]) == 0
    assert "faces textured from 8 of 8 views" in capsys.readouterr().out
    loaded = trimesh.load(out, force="mesh", process=False)
    atlas = np.asarray(loaded.visual.material.image.convert("RGB"))
    assert atlas.shape[0] >= 64 and atlas.reshape(-1, 3).std(axis=0).min() > 5  # the photographs' texture
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hull.mtl", "hull.obj", "hull.png", "sphere"]
    assert main(["hull", str(folder), "--resolution", "32", "--texture", "--out", str(tmp_path / "x.ply")]) == 2
    assert ".glb or .obj" in capsys.readouterr().err
    assert not (tmp_path / "x.ply").exists()


@pytest.mark.parametrize(
    "verb",
    [
        ["carve", "--resolution", "24"],
        ["graphcut", "--resolution", "24", "--pair-angle", "50"],
        ["stereo", "--fuse", "tsdf", "--resolution", "24", "--planes", "24"],
    ],
    ids=lambda verb: verb[0],
)
def test_mesh_verbs_write_textured_glb(tmp_path, capsys, verb):
    from ibmgpu.cli import main

    folder = make_scene("sphere", 8, width=48, height=36).write(tmp_path / "sphere")
    out = tmp_path / "model.glb"
    assert main([verb[0], str(folder), *verb[1:], "--texture", "--out", str(out), "--quiet"]) == 0
    assert "faces textured from" in capsys.readouterr().out
    loaded = trimesh.load(out, force="mesh", process=False)
    assert len(loaded.visual.uv) == len(loaded.vertices) and loaded.visual.material.baseColorTexture is not None


def test_sharpness_steers_faces_away_from_a_blurred_view(sphere_scene):
    import cv2

    scene, mesh = sphere_scene
    plain, views = texture_from_others(scene, mesh, sharpness=True)
    counts = np.bincount(plain.labels, minlength=len(views))
    blurred = int(np.argmax(counts))
    images = scene.images.copy()
    images[views[blurred]] = cv2.GaussianBlur(images[views[blurred]], (0, 0), 2.0)
    textured, _ = texture_from_others(scene, mesh, images, sharpness=True)
    after = np.bincount(textured.labels, minlength=len(views))[blurred]
    print(f"faces from the view before and after blurring it: {counts[blurred]} -> {after}")
    assert after < 0.5 * counts[blurred]
