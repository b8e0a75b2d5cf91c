"""open3d, as the engine uses it: on one thread.

open3d runs its loops on oneTBB, whose parallel sums (ICP's normal equations, among others) add the
partial sums in an order that changes from run to run, so the same pair gave poses differing in the last
bits. On one thread the order is fixed and the poses are the same in every run. The engine runs pairs in
parallel across worker processes instead (``pairwise.workers``), which is where its parallelism pays off.
"""

from __future__ import annotations

from types import ModuleType


def open3d() -> ModuleType:
    """The ``open3d`` module, limited to one thread (process-wide; set again on every call, which is cheap,
    so that nothing else in the process can have raised it in between)."""
    import open3d as o3d

    o3d.utility.set_max_threads(1)
    return o3d
