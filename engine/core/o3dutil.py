"""open3d, as the engine uses it: on one thread.

open3d runs its loops on oneTBB, whose parallel sums (ICP's normal equations, among others) add the
partial sums in an order that changes from run to run, so the same pair gave poses differing in the last
bits. On one thread the order is fixed and the poses are the same in every run. The engine runs pairs in
parallel across worker processes instead (``pairwise.workers``), which is where its parallelism pays off.

``WEDNESDAY_OPEN3D_THREADS`` sets another limit (0: open3d's own default, all cores); runs are then no
longer bit-identical. ``bench/bench_threads.py`` compares the two.
"""

from __future__ import annotations

import os
from types import ModuleType

ENV = "WEDNESDAY_OPEN3D_THREADS"


def threads() -> int:
    """The thread limit for open3d: ``$WEDNESDAY_OPEN3D_THREADS`` (0 = no limit), else 1."""
    try:
        return max(0, int(os.environ.get(ENV, "1")))
    except ValueError:
        return 1


_applied: int | None = None  # the limit set in this process (worker processes start without one)


def open3d() -> ModuleType:
    """The ``open3d`` module, limited to :func:`threads` (process-wide; set when it differs from the limit
    set last, so the calls on the registration's hot path cost an environment lookup)."""
    import open3d as o3d

    global _applied
    n = threads()
    if n != _applied:
        o3d.utility.set_max_threads(n)
        _applied = n
    return o3d
