"""What an edit of edges writes to a large project: the whole graph table against only the edited edges.

A synthetic pose graph (default 1,000 scans, about 10,000 edges, each with the metrics and the per-stage
residuals a real run records) is written to a new project. Then, in the same run, side by side, the
project's record of one edit of ``--edited`` edges:

* ``save_graph``: the whole graph table rewritten (what an edit of several edges did before);
* ``save_edges``: the edited edges and the nodes' inclusion flags (what it does now).

Prints the best of ``--repeat`` times of each, their ratio, and whether the two leave the same graph state in
the project, and writes them to bench/results/edits.md and .json (edits-<scans>x<edges>x<edited>x<repeat>.md/.json
for other arguments).

    python bench/bench_edits.py [--scans 1000] [--edges 10000] [--edited 20] [--repeat 5]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import results_path, setup_logging, table, write_results  # noqa: E402


def make_graph(n_scans: int, n_edges: int, seed: int = 0):  # type: ignore[no-untyped-def]  # noqa: ANN201
    from engine.core.graph import Edge, PoseGraph

    rng = np.random.default_rng(seed)
    names = [f"scan_{i:05d}" for i in range(n_scans)]
    g = PoseGraph(names)
    stages = ("spanning_tree", "rotation_averaging", "translation_reestimation", "translation_averaging")
    for _ in range(n_edges):
        a, b = rng.choice(n_scans, 2, replace=False)
        if g.has_edge(names[a], names[b]) or g.has_edge(names[b], names[a]):
            continue
        g.add_edge(Edge(
            names[a], names[b], np.eye(4), method="classical",
            metrics={"overlap": float(rng.uniform(0.1, 0.9)), "inliers": int(rng.integers(50, 5000)),
                     "fit_rmse": float(rng.uniform(0.005, 0.05)), "score": float(rng.uniform(0.05, 0.6))},
            residuals={s: {"rotation_deg": float(rng.uniform(0, 2)), "translation": float(rng.uniform(0, 0.1)),
                           "inlier_rmse": float(rng.uniform(0.005, 0.05))} for s in stages},
        ))
    return g


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=1000)
    ap.add_argument("--edges", type=int, default=10_000)
    ap.add_argument("--edited", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    setup_logging()
    from engine.app.project import Project

    g = make_graph(args.scans, args.edges)
    edited = list(g.edges)[: args.edited]
    rows, states = [], []
    with tempfile.TemporaryDirectory() as d:
        for label, write in (
            ("whole graph table (before)", lambda p: p.save_graph(g)),
            ("edited edges + node flags (now)", lambda p: p.save_edges(edited, g)),
        ):
            p = Project.create(Path(d) / f"{len(rows)}.wedproj")
            p.save_graph(g)
            for e in edited:  # the edit itself
                e.enabled, e.user_set, e.disabled_reason = False, True, "disabled by the user"
            best = float("inf")
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                write(p)
                best = min(best, time.perf_counter() - t0)
            states.append(p.graph_state())
            p.close()
            for e in edited:
                e.enabled, e.user_set, e.disabled_reason = True, False, ""
            rows.append({"what": label, "s": best})
    (na, ea), (nb, eb) = states
    same = ea == eb and na.keys() == nb.keys() and all(
        na[n][1] == nb[n][1] and np.array_equal(na[n][0], nb[n][0]) for n in na)
    ratio = rows[1]["s"] / rows[0]["s"]
    report = (
        f"# What an edit of edges writes to a large project\n\n"
        f"{args.scans} scans, {len(g.edges)} edges, an edit of {len(edited)} edges, best of {args.repeat}\n\n"
        f"```\n{table(rows, [('what', 'what is written', ''), ('s', 'seconds', '.4f')])}\n```\n\n"
        f"ratio (now / before): {ratio:.4f}; the same graph state in the project: {'yes' if same else 'NO'}\n"
    )
    print(report)
    params = (args.scans, args.edges, args.edited, args.repeat)
    write_results(results_path("edits", None if params == (1000, 10_000, 20, 5) else "x".join(map(str, params))),
                  report, {"scans": args.scans, "edges": len(g.edges), "edited": len(edited), "repeat": args.repeat,
                           "rows": rows, "ratio": ratio, "same_graph_state": same})
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
