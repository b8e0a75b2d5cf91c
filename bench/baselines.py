"""Baselines run side by side with Wednesday in the benchmarks (not part of the product)."""

from __future__ import annotations

import time

import numpy as np

from engine.pipeline import Pipeline


def open3d_multiway(pipeline: Pipeline, initial: dict[str, np.ndarray], reference: str) -> tuple[dict[str, np.ndarray], float]:
    """The standard Open3D multiway recipe on the pipeline's pairwise input.

    Pose graph over the enabled pairwise edges (information matrices from the fine working copies),
    edges of the initial spanning tree certain ("odometry"), all others uncertain ("loop closures"),
    ``global_optimization`` with Levenberg-Marquardt and the line process (edge pruning threshold 0.25,
    as in the Open3D multiway tutorial). Returns the poses and the wall time.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    names = pipeline.graph.included_names()
    idx = {n: i for i, n in enumerate(names)}
    tree = set(pipeline.results["spanning_tree"].tree_edges) if "spanning_tree" in pipeline.results else set()
    fine = pipeline.resolution.fine_voxel * 2.0
    clouds = {}
    for n in names:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pipeline.working[n].fine))
        pc.normals = o3d.utility.Vector3dVector(pipeline.working[n].fine_normals)
        clouds[n] = pc
    pg = reg.PoseGraph()
    for n in names:
        pg.nodes.append(reg.PoseGraphNode(initial[n]))
    for e in pipeline.graph.enabled_edges():
        info = reg.get_information_matrix_from_point_clouds(
            clouds[e.source], clouds[e.target], fine, e.target_from_source
        )
        pg.edges.append(
            reg.PoseGraphEdge(idx[e.source], idx[e.target], e.target_from_source, info, uncertain=e.key not in tree)
        )
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=fine, edge_prune_threshold=0.25, preference_loop_closure=1.0,
        reference_node=idx[reference],
    )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(
            pg, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), option
        )
    poses = {n: np.asarray(pg.nodes[idx[n]].pose).copy() for n in names}
    return poses, time.perf_counter() - t0
