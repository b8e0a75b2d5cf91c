"""The model and the utilities every layer uses.

* :mod:`engine.core.errors`: the typed exceptions (every one names its file, scan, edge or setting);
* :mod:`engine.core.geometry`: rigid transforms, rotations, validation;
* :mod:`engine.core.scan`: a scan (points, normals, colours, its ``world_from_scan`` prior);
* :mod:`engine.core.graph`: the pose graph (nodes, edges disabled by a flag, never deleted);
* :mod:`engine.core.units`: length units and their conversions;
* :mod:`engine.core.config`: the pydantic configs of every stage (saved next to every result);
* :mod:`engine.core.fileio`: atomic writes and the reading of handed-in text files;
* :mod:`engine.core.o3dutil`: open3d, on one thread so that runs are bit-identical;
* :mod:`engine.core.progress`: progress reporting and cancellation;
* :mod:`engine.core.executor`: the pool that runs independent tasks (pair registrations).

Nothing here imports another layer.
"""
