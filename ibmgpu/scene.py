"""Scenes: cameras + images (+ masks), and ``load_scene`` which detects the folder's format by its content."""

from __future__ import annotations

import operator
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .camera import Camera
from .errors import InputError, SceneFormatError
from .io._common import SceneRecord
from .io.calibration_json import FILE_NAME as CALIBRATION_FILE
from .io.calibration_json import is_calibration_file, read_calibration
from .io.colmap import find_colmap_model, read_colmap, scene_root
from .io.images import LazyImages, check_complete, image_size, read_mask, read_rgb
from .io.middlebury import read_middlebury
from .io.nerf import read_nerf
from .io.oxford import read_projection_mat, read_viff_xml

MASK_FOLDER = "masks"


@dataclass
class Scene:
    """A calibrated multi-view scene.

    Attributes:
        cameras: V cameras (pinhole, OpenCV convention, image size set).
        images: V images, each (H, W, 3) uint8 RGB, decoded lazily (see :class:`LazyImages`).
        masks: V masks, each (H, W) bool (True = object), or None when the scene has none.
        names: V image names (relative to the image folder).
        root: the scene folder.
        format: "middlebury", "oxford-xml", "oxford-mat", "colmap", "nerf" or "ibmgpu-cameras".
        notes: choices made while loading that the user should see (how images were paired with cameras, a
            silhouette list found, truncated files used), one sentence each.
        silhouette_views: indices into the views (ascending) that the scene lists as giving good silhouettes
            (Middlebury ``*_good_silhouette_images.txt``), or None when it lists none.
    """

    cameras: list[Camera]
    images: LazyImages
    masks: LazyImages | None
    names: list[str]
    root: Path
    format: str
    notes: list[str] = field(default_factory=list)
    silhouette_views: list[int] | None = None

    def __len__(self) -> int:
        return len(self.cameras)

    def subset(self, views: Sequence[int]) -> Scene:
        """The scene restricted to the given view indices (order kept as given); ``silhouette_views`` follows,
        renumbered, without the views left out."""
        try:
            views = [operator.index(view) for view in views]
        except TypeError:
            raise InputError(f"views must be integer view indices, got {views!r}") from None
        seen: dict[int, int] = {}
        for view in views:
            if not -len(self) <= view < len(self):
                raise InputError(f"view {view} does not exist: the scene has views 0..{len(self) - 1}")
            if view % len(self) in seen:
                raise InputError(
                    f"views {seen[view % len(self)]} and {view} are the same view ({self.names[view]}): "
                    "list each view once"
                )
            seen[view % len(self)] = view
        silhouette_views = None
        if self.silhouette_views is not None:
            listed = set(self.silhouette_views)
            silhouette_views = [new for new, view in enumerate(views) if view % len(self) in listed]
        return Scene(
            [self.cameras[v] for v in views],
            self.images.subset(views),
            None if self.masks is None else self.masks.subset(views),
            [self.names[v] for v in views],
            self.root,
            self.format,
            list(self.notes),
            silhouette_views,
        )

    def downscaled(self, max_side: int) -> tuple[Scene, str | None]:
        """The scene with every view whose longer side exceeds ``max_side`` pixels resized so that it is
        ``max_side`` (colours area-averaged, masks nearest; still decoded on access), each camera scaled with its
        image (pixel centres kept at integers, :func:`ibmgpu.render.scaled_camera`); and a line saying what was
        done (None: no view was larger)."""
        from .io.images import Resized
        from .render import scaled_camera
        from .views import check_number

        max_side = check_number(max_side, "max_image_size", at_least=16, whole=True, unit="pixels")
        cameras, transforms, scales = [], [], []
        for camera in self.cameras:
            width, height = camera.image_size
            if max(width, height) <= max_side:
                cameras.append(camera)
                transforms.append(None)
                continue
            scale = max_side / max(width, height)
            cameras.append(scaled_camera(camera, scale))
            transforms.append(Resized(cameras[-1].image_size))
            scales.append(scale)
        if not scales:
            return self, None
        scene = Scene(
            cameras,
            self.images.then(transforms),
            None if self.masks is None else self.masks.then(transforms),
            list(self.names),
            self.root,
            self.format,
            list(self.notes),
            self.silhouette_views,
        )
        first = next(c for c, t in zip(cameras, transforms, strict=True) if t is not None).image_size
        line = (
            f"{len(scales)} of {len(self)} views downscaled to a longer side of {max_side} px (x{min(scales):.3g}"
            + (f" to x{max(scales):.3g}" if max(scales) > min(scales) else "")
            + f", e.g. {first[0]}x{first[1]}), their cameras with them"
        )
        return scene, line

    def __repr__(self) -> str:
        size = self.cameras[0].image_size if self.cameras else None
        masks = "with masks" if self.masks is not None else "no masks"
        return f"Scene({self.format}, {len(self)} views, {size}, {masks}, root={self.root})"


_READERS = {  # format -> reader of its camera file
    "middlebury": read_middlebury,
    "colmap": lambda path: read_colmap(path.parent),
    "nerf": read_nerf,
    "ibmgpu-cameras": read_calibration,
    "oxford-mat": read_projection_mat,
    "oxford-xml": read_viff_xml,
}
_UNKNOWN_LAYOUT = (
    "unknown scene layout: expected a Middlebury *_par.txt, a COLMAP text model (cameras.txt + images.txt, "
    "also under sparse/0), a NeRF transforms.json, Oxford VGG cameras (viff.xml or a .mat with a cell 'P'), "
    "or an ibmgpu cameras.json"
)


def _format_of_file(path: Path) -> str:
    """The format of a camera file the caller named, by its name (and, for a .json, its content)."""
    if path.name in ("cameras.txt", "images.txt"):
        return "colmap"
    if is_calibration_file(path):
        return "ibmgpu-cameras"
    for suffix, name in (("_par.txt", "middlebury"), (".xml", "oxford-xml"), (".mat", "oxford-mat")):
        if path.name.endswith(suffix):
            return name
    if path.name.endswith(".json"):
        return "nerf"
    raise SceneFormatError(
        "unknown camera file type (expected *_par.txt, cameras.txt / images.txt, transforms.json, cameras.json, "
        "viff.xml or *.mat)",
        path,
    )


def _camera_files(folder: Path) -> list[tuple[str, Path]]:
    """(format, camera file) of every camera file found in ``folder``, in the order of preference: Middlebury,
    COLMAP, NeRF, ibmgpu cameras.json, an Oxford .mat (float64), then viff.xml (5 significant digits)."""
    try:
        with os.scandir(folder):  # glob() and is_file() read an unlistable folder as an empty one
            pass
    except OSError as error:
        raise SceneFormatError(
            f"cannot read the scene folder ({error.strerror}): check its permissions", folder
        ) from None
    found: list[tuple[str, Path]] = []
    par_files = sorted(folder.glob("*_par.txt"))
    if len(par_files) > 1:
        raise SceneFormatError(
            f"several Middlebury camera files ({', '.join(p.name for p in par_files)}); pass camera_file=", folder
        )
    found += [("middlebury", path) for path in par_files]
    model = find_colmap_model(folder)
    if model is not None:
        found.append(("colmap", model / "images.txt"))
    if (folder / "transforms.json").is_file():
        found.append(("nerf", folder / "transforms.json"))
    if (folder / CALIBRATION_FILE).is_file() and is_calibration_file(folder / CALIBRATION_FILE):
        found.append(("ibmgpu-cameras", folder / CALIBRATION_FILE))
    mats = sorted(folder.glob("*.mat"))
    if len(mats) == 1:
        found.append(("oxford-mat", mats[0]))
    if (folder / "viff.xml").is_file():
        found.append(("oxford-xml", folder / "viff.xml"))
    return found


def has_camera_files(folder: str | Path) -> bool:
    """Whether ``folder`` holds a camera file of a format :func:`load_scene` reads (a folder without one is photos)."""
    folder = Path(folder)
    return folder.is_dir() and bool(_camera_files(folder))


def _how_to_pick(folder: Path, others: list[tuple[str, Path]]) -> str:
    choices = " or ".join(f"camera_file={path.relative_to(folder).as_posix()!r}" for _, path in others)
    return f"to use another, pass {choices} to load_scene (or that file's path as the scene)"


def _detect(folder: Path, camera_file: str | None) -> tuple[str, SceneRecord]:
    if camera_file is not None:
        path = folder / camera_file
        if not path.is_file():
            raise SceneFormatError("camera file not found", path)
        format_name = _format_of_file(path)
        if format_name == "colmap" and find_colmap_model(path.parent) != path.parent:
            raise SceneFormatError("a COLMAP model needs cameras.txt and images.txt side by side", path)
        return format_name, _READERS[format_name](path)
    found = _camera_files(folder)
    if not found:
        message = _UNKNOWN_LAYOUT
        if (folder / CALIBRATION_FILE).is_file():  # found but not ours: say why
            try:
                read_calibration(folder / CALIBRATION_FILE)
            except SceneFormatError as error:
                message += f" ({CALIBRATION_FILE} here is not one: {error})"
        raise SceneFormatError(message, folder)
    (format_name, path), others = found[0], found[1:]
    try:
        record = _READERS[format_name](path)
    except SceneFormatError as error:
        if not others:
            raise
        hint = f"; other camera files are here ({', '.join(p.name for _, p in others)}): {_how_to_pick(folder, others)}"
        raised = SceneFormatError(str(error) + hint)
        raised.path, raised.line = error.path, error.line
        raise raised from None
    if others:
        listing = ", ".join(f"{p.relative_to(folder).as_posix()} ({name})" for name, p in others)
        record.notes.append(
            f"several camera files: used {path.relative_to(folder).as_posix()} ({format_name}), not {listing}; "
            + _how_to_pick(folder, others)
        )
    return format_name, record


def _mask_paths(folder: Path, record: SceneRecord, image_root: Path) -> list[Path] | None:
    mask_dir = folder / MASK_FOLDER
    if not mask_dir.is_dir():
        return None
    paths = []
    for name, image_path, camera in zip(record.names, record.image_paths, record.cameras, strict=True):
        # an image outside the scene folder (an absolute name) has its mask under its file name alone
        relative = image_path.relative_to(image_root) if image_path.is_relative_to(image_root) else image_path.name
        candidates = [mask_dir / relative, (mask_dir / relative).with_suffix(".png")]
        path = next((c for c in candidates if c.is_file()), None)
        if path is None:
            raise SceneFormatError(
                f"no mask for image {name}: every image needs one in {MASK_FOLDER}/ (same name, or the same stem "
                f"with .png); remove the folder to use silhouettes from a method instead",
                candidates[0],
            )
        if image_size(path) != camera.image_size:
            width, height = image_size(path)
            raise SceneFormatError(
                f"mask is {width}x{height} but its image {name} is {camera.width}x{camera.height}", path
            )
        paths.append(path)
    return paths


def _check_files_complete(paths: Sequence[Path], allow_truncated: bool) -> list[str]:
    """Notes on the truncated files among ``paths`` (allowed), or a SceneFormatError for the first one."""
    truncated = [path.name for path in paths if check_complete(path, allow_truncated=allow_truncated)]
    if not truncated:
        return []
    shown = ", ".join(truncated[:5]) + (f" and {len(truncated) - 5} more" if len(truncated) > 5 else "")
    return [f"{len(truncated)} truncated image file(s) used as they are (allow_truncated=True): {shown}"]


def load_scene(path: str | Path, *, camera_file: str | None = None, allow_truncated: bool = False) -> Scene:
    """Load a calibrated scene folder, detecting its format by content.

    Args:
        path: the scene folder (or a camera file inside it).
        camera_file: pick one camera file in the folder (a path relative to it) when several formats are present
            (e.g. ``"viff.xml"`` next to ``dino_Ps.mat``, ``"transforms.json"`` next to a ``*_par.txt``, or
            ``"sparse/0/images.txt"`` for a COLMAP model). By default the first found of Middlebury, COLMAP, NeRF,
            cameras.json, ``.mat``, ``viff.xml`` is used (a ``.mat`` wins over ``viff.xml`` for its precision), and
            a note in :attr:`Scene.notes` names the files left unused.
        allow_truncated: use truncated PNG / JPEG files (decoded as far as they go, with a warning) instead of
            refusing them.

    Returns:
        A :class:`Scene`; images (and masks from an optional ``masks/`` folder: same names, non-zero = object)
        load lazily; every file's existence, size and completeness is checked now, and its size again at decode.

    Raises:
        SceneFormatError: an unknown layout or any malformed, missing, truncated or wrongly sized file, naming it
            (and the line).
    """
    if not isinstance(path, str | bytes | os.PathLike):
        raise InputError(f"path must be a scene folder or camera file (a str or pathlib.Path), got {path!r}")
    if camera_file is not None and not isinstance(camera_file, str | bytes | os.PathLike):
        raise InputError(f"camera_file must be a file name in the scene folder (a str) or None, got {camera_file!r}")
    from .views import check_flag

    allow_truncated = check_flag(allow_truncated, "allow_truncated")
    folder = Path(os.fsdecode(path))  # bytes paths too
    camera_file = None if camera_file is None else os.fsdecode(camera_file)
    if folder.is_file():
        folder, camera_file = folder.parent, folder.name
        if camera_file in ("cameras.txt", "images.txt") and scene_root(folder) != folder:  # sparse/0/images.txt
            folder, camera_file = scene_root(folder), (folder / camera_file).relative_to(scene_root(folder))
    if not folder.is_dir():
        raise SceneFormatError("scene folder not found", folder)
    format_name, record = _detect(folder, None if camera_file is None else str(camera_file))
    image_root = folder / "images" if format_name == "colmap" else folder
    masks = _mask_paths(folder, record, image_root)
    notes = list(record.notes)
    notes += _check_files_complete(record.image_paths + (masks or []), allow_truncated)
    sizes = [camera.image_size for camera in record.cameras]
    images = LazyImages(
        record.image_paths, read_rgb, record.image_transforms or None, sizes=sizes, allow_truncated=allow_truncated
    )
    mask_images = None
    if masks is not None:
        mask_images = LazyImages(
            masks, read_mask, record.mask_transforms or None, sizes=sizes, allow_truncated=allow_truncated
        )
    return Scene(record.cameras, images, mask_images, record.names, folder, format_name, notes, record.silhouette_views)
