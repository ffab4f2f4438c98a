"""Textured models of the real rings: the plane-sweep depth maps fused into a TSDF (closed by the silhouettes'
hull), textured from every view but one, rendered into the held-out view beside its photograph; PSNR and SSIM inside
the photograph's silhouette against the same mesh with visibility-aware per-vertex colours (issue 16's real-data
check). Writes ``docs/results/NAME_tsdf_textured.png`` (photo | textured | per-vertex) and prints the figures.
Usage: ``python perf/real_textured.py [NAME ...] [--resolution 128] [--held-out 5]`` (NAME in ../shared/data;
default the two rings; the README also shows oxford_dinosaur).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from skimage.metrics import structural_similarity

import ibmgpu
from ibmgpu.pipelines import scene_stereo
from ibmgpu.raster import visible_vertex_colours
from ibmgpu.render import save_png
from ibmgpu.silhouettes import SilhouetteOptions
from ibmgpu.texture import TextureOptions, render_textured, render_vertex_coloured, texture_mesh
from ibmgpu.tsdf import TSDFOptions

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
PICTURES = Path(__file__).resolve().parents[1] / "docs" / "results"


def scores(image: np.ndarray, truth: np.ndarray, inside: np.ndarray) -> tuple[float, float]:
    """PSNR (dB) and mean SSIM of ``image`` against ``truth`` over the pixels ``inside`` (H, W) bool."""
    error = (image.astype(np.float64) - truth)[inside]
    psnr = 10 * np.log10(255.0**2 / max(float(np.mean(error**2)), 1e-12))
    _, ssim = structural_similarity(truth, image, channel_axis=2, data_range=255, full=True)
    return psnr, float(ssim.mean(axis=2)[inside].mean())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=["templeSparseRing", "dinoSparseRing"])
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--held-out", type=int, default=5, help="the view left out of the texturing")
    args = parser.parse_args(argv)
    PICTURES.mkdir(parents=True, exist_ok=True)
    for name in args.names:
        scene = ibmgpu.load_scene(DATA / name)
        started = time.perf_counter()
        run = scene_stereo(scene, silhouettes=SilhouetteOptions(), tsdf=TSDFOptions(), resolution=args.resolution)
        mesh = run.tsdf.to_mesh()
        swept = time.perf_counter() - started
        kept = [v for v in range(len(scene)) if v != args.held_out]
        cameras, images = [scene.cameras[v] for v in kept], [run.images[v] for v in kept]
        started = time.perf_counter()
        textured = texture_mesh(mesh, cameras, images, TextureOptions(drop_degenerate=True))  # as the CLI does
        seconds = time.perf_counter() - started
        camera, photo = scene.cameras[args.held_out], np.asarray(run.images[args.held_out])
        ours, covered = render_textured(textured.mesh, textured.uv, textured.atlas, camera)
        colours = visible_vertex_colours(mesh, cameras, images)
        theirs, _ = render_vertex_coloured(mesh, colours, camera)
        inside = covered & np.any(photo > 0, axis=2)
        psnr, ssim = scores(ours, photo, inside)
        vertex_psnr, vertex_ssim = scores(theirs, photo, inside)
        path = PICTURES / f"{name}_tsdf_textured.png"
        save_png(np.hstack([photo, ours, theirs]), path)
        print(
            f"{name}: TSDF mesh {len(mesh.faces)} faces (watertight {mesh.is_watertight}), sweeps + fusion "
            f"{swept:.0f} s, "
            f"texturing {seconds:.1f} s (atlas {textured.atlas.shape[0]}x{textured.atlas.shape[1]}); held-out view "
            f"{args.held_out}: textured {psnr:.2f} dB / SSIM {ssim:.3f}, per-vertex {vertex_psnr:.2f} dB / "
            f"{vertex_ssim:.3f} (over {int(inside.sum())} pixels); wrote {path}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
