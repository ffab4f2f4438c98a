"""ibmgpu: image-based 3D modeling as data-parallel kernels (Warp, Taichi) with float64 NumPy references.

``import ibmgpu`` is cheap: Warp and Taichi start only when a kernel first needs them (see ``ibmgpu.backends``).
"""

from . import silhouettes, structured_light
from .backends import available as available_backends
from .calibration import calibrate_from_points, calibrate_planar, calibrate_stereo
from .camera import Camera
from .errors import BackendUnavailableError, InputError, MemoryBudgetError, SceneFormatError
from .geometry import ransac, recover_pose, rectify_pair, triangulate_points
from .graphcut import GraphCutOptions, GraphCutResult, volumetric_graph_cut
from .grid import Volume, VoxelGrid, common_view_box, silhouette_box
from .levelset import LevelSetOptions, LevelSetResult, volumetric_level_set
from .memory import memory_budget, set_memory_budget
from .mesh import occupancy_to_mesh, save_mesh, save_points, scalar_to_mesh
from .photo import CarvingReport, ConsistencyOptions, space_carving, voxel_coloring
from .pipeline import reconstruct as reconstruct
from .poisson import OrientedPoints, oriented_points, poisson_mesh
from .projection import project_points
from .propagation import Propagation, PropagationOptions, propagate, seed_matches, triangulate_matches
from .raster import render_depth_and_faces, silhouette_iou_of_mesh, visible_vertex_colours
from .scene import Scene, load_scene
from .segment import SegmentOptions, segment_image, segment_views
from .selfcalibration import SelfCalibration, focal_from_self_calibration, self_calibrate
from .stereo import DepthMap, FusedPoints, fuse_depth_maps, plane_sweep
from .structure_from_motion.factorization import Factorization, factorization
from .structure_from_motion.pipeline import sfm
from .structure_from_motion.reconstruction import Reconstruction
from .structured_light import PatternSpec
from .trifocal import (
    TrifocalRansacResult,
    cameras_from_trifocal,
    estimate_trifocal,
    ransac_trifocal,
    transfer_points,
    trifocal_from_cameras,
)
from .tsdf import TSDFOptions, TSDFResult, fuse_tsdf
from .visual_hull import HullOptions, OctreeHull, visual_hull, visual_hull_octree

__version__ = "0.1.0"

__all__ = [
    "BackendUnavailableError",
    "InputError",
    "Camera",
    "MemoryBudgetError",
    "Scene",
    "SceneFormatError",
    "Volume",
    "VoxelGrid",
    "available_backends",
    "common_view_box",
    "load_scene",
    "memory_budget",
    "occupancy_to_mesh",
    "project_points",
    "save_mesh",
    "save_points",
    "scalar_to_mesh",
    "set_memory_budget",
    "silhouette_box",
    "HullOptions",
    "OctreeHull",
    "visual_hull",
    "visual_hull_octree",
    "CarvingReport",
    "ConsistencyOptions",
    "space_carving",
    "voxel_coloring",
    "silhouettes",
    "DepthMap",
    "FusedPoints",
    "fuse_depth_maps",
    "plane_sweep",
    "GraphCutOptions",
    "GraphCutResult",
    "volumetric_graph_cut",
    "LevelSetOptions",
    "LevelSetResult",
    "volumetric_level_set",
    "render_depth_and_faces",
    "silhouette_iou_of_mesh",
    "visible_vertex_colours",
    "TSDFOptions",
    "TSDFResult",
    "fuse_tsdf",
    "OrientedPoints",
    "oriented_points",
    "poisson_mesh",
    "calibrate_from_points",
    "calibrate_planar",
    "calibrate_stereo",
    "ransac",
    "rectify_pair",
    "recover_pose",
    "triangulate_points",
    "Factorization",
    "Reconstruction",
    "factorization",
    "sfm",
    "SegmentOptions",
    "segment_image",
    "segment_views",
    "SelfCalibration",
    "focal_from_self_calibration",
    "self_calibrate",
    "TrifocalRansacResult",
    "cameras_from_trifocal",
    "estimate_trifocal",
    "ransac_trifocal",
    "transfer_points",
    "trifocal_from_cameras",
    "Propagation",
    "PropagationOptions",
    "propagate",
    "seed_matches",
    "triangulate_matches",
    "PatternSpec",
    "structured_light",
]
