"""Synthetic multi-scan datasets with known ground-truth poses.

Modules: :mod:`~engine.synthetic.mesh` (meshes, primitives), :mod:`~engine.synthetic.scenes` (the scene
kinds), :mod:`~engine.synthetic.sensors` (the virtual sensors), :mod:`~engine.synthetic.dataset` (datasets
and their files) and :mod:`~engine.synthetic.posegraph` (pose-graph problems). Everything public is
re-exported here.

Three scene kinds are generated as triangle meshes (:class:`SceneMesh`):

* ``"room"``: an indoor room (optionally L-shaped, with a partition wall, a door, windows) furnished
  with tables, shelves, cabinets, chairs, sofas, bins, columns, plants and clutter;
* ``"object"``: an object-scale closed surface (a sphere deformed by random low-frequency waves,
  bumps, dents and knobs), scanned like on a turntable;
* ``"site"``: an outdoor construction site (gently rolling ground, buildings, a building under
  construction, containers, walls, poles, material piles, trees, vehicles) at ~100 m scale.

Virtual sensors ray cast the mesh with ``open3d.t.geometry.RaycastingScene``:

* :func:`scan_terrestrial`: a 360 degree terrestrial laser scanner (range noise along the ray,
  incidence/reflectivity-dependent intensity, dropouts at grazing angles and for weak returns,
  mixed pixels at depth discontinuities and flying points);
* :func:`scan_rgbd`: a pinhole depth camera with a Kinect-like depth-dependent noise
  ``sigma(z) = a + b (z - z0)^2``, disparity quantisation, missing pixels at grazing angles and
  depth edges, shaded colour.

Points are returned in the sensor's frame (or, with ``random_frame=True``, in an arbitrary rigid
transform of it) together with the ground-truth pose ``world_from_scan`` (``p_world = world_from_scan
@ p_scan``, the project convention of :mod:`engine.core.geometry`).

:func:`make_dataset` places sensors so that the overlap graph is connected, with partial overlaps
between each scan and the scan it was placed from, and returns a :class:`SyntheticDataset`;
:func:`save_dataset` writes it as binary PLY files plus ``gt_world_from_scan.json``.
:func:`make_pose_graph_problem` generates pose-graph-level problems (poses, noisy and outlier edges,
optional correspondences) to test the global stages without point clouds.
"""

from engine.synthetic.dataset import SyntheticDataset, make_dataset, save_dataset, scan_name, write_ply
from engine.synthetic.mesh import GT_CONVENTION, DatasetKind, OverlapMode, SceneMesh, SensorKind
from engine.synthetic.posegraph import PoseGraphProblem, SyntheticEdge, make_pose_graph_problem
from engine.synthetic.scenes import make_object_scene, make_room_scene, make_site_scene
from engine.synthetic.sensors import SensorScan, scan_rgbd, scan_terrestrial

__all__ = [
    "DatasetKind",
    "GT_CONVENTION",
    "OverlapMode",
    "PoseGraphProblem",
    "SceneMesh",
    "SensorKind",
    "SensorScan",
    "SyntheticDataset",
    "SyntheticEdge",
    "make_dataset",
    "make_object_scene",
    "make_pose_graph_problem",
    "make_room_scene",
    "make_site_scene",
    "save_dataset",
    "scan_name",
    "scan_rgbd",
    "scan_terrestrial",
    "write_ply",
]
