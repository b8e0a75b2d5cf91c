"""The registration report: every scan and edge in the HTML, numbers equal to the pipeline's, images
embedded, per-scan residuals checked against an independent computation, and a PDF."""

from __future__ import annotations

import base64
import json
import re
from html.parser import HTMLParser

import numpy as np
import pytest

from engine.app.pipeline import Pipeline
from engine.core.errors import ExportError
from engine.core.geometry import invert, make_transform, so3_exp, transform_points
from engine.core.graph import Edge
from engine.export.report import (
    OVERLAP_FACTOR,
    collect_report,
    fmt,
    html_text,
    pct,
    plane_axes,
    pose_graph_figure,
    write_report,
)
from engine.stages.base import StageResult, StageStatus

STAGES = ["pairwise", "spanning_tree", "rotation_averaging", "translation_reestimation", "translation_averaging"]


class _Tables(HTMLParser):
    """Rows (lists of cell texts) of every ``<table id=...>``."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self._table: str | None = None
        self._row: list[str] | None = None
        self._cell: list[str] | None = None
        self.imgs: list[dict[str, str]] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._table = a.get("id")
            if self._table:
                self.tables[self._table] = []
        elif tag == "tr" and self._table:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []
        elif tag == "img":
            self.imgs.append(a)

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None and self._table:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def _edge(pipe: Pipeline, src: str, dst: str, rng: np.random.Generator, **kw) -> Edge:
    gt = pipe.graph.poses()
    T = invert(gt[dst]) @ gt[src]
    T = make_transform(so3_exp(rng.normal(scale=0.002, size=3)), rng.normal(scale=0.003, size=3)) @ T
    sp = pipe.working[src].fine[rng.choice(len(pipe.working[src].fine), 150, replace=False)]
    tp = transform_points(T, sp) + rng.normal(scale=0.004, size=sp.shape)
    metrics = {"overlap": float(rng.uniform(0.2, 0.8)), "inlier_rmse": float(rng.uniform(0.005, 0.02)),
               "inlier_count": 150, "inlier_threshold": 0.05}
    return Edge(src, dst, T, method="classical-fpfh-sc2-icp", source_points=sp, target_points=tp, metrics=metrics,
                **kw)


@pytest.fixture(scope="module")
def pipe(tmp_path_factory):
    from engine.synthetic import make_dataset

    ds = make_dataset(kind="room", n_scans=4, seed=3, points_per_scan=4000)
    p = Pipeline(ds.scans, work_dir=tmp_path_factory.mktemp("work"))
    p.graph.set_poses({n: np.asarray(T, dtype=np.float64) for n, T in ds.gt_world_from_scan.items()})
    p.prepare()
    rng = np.random.default_rng(0)
    n = list(p.info)
    p.graph.add_edge(_edge(p, n[1], n[0], rng))
    p.graph.add_edge(_edge(p, n[2], n[1], rng))
    p.graph.add_edge(_edge(p, n[3], n[2], rng))
    e = p.graph.add_edge(_edge(p, n[2], n[0], rng))
    e.enabled = False  # switched off by the user
    p.graph.add_edge(_edge(p, n[3], n[0], rng, accepted=False, reason="feature support 12 < 30 & <dubious>"))
    for k, e in enumerate(p.graph.edges):
        e.weight = [1.0, 0.93, 0.41, 0.77, 1.0][k]
    p.graph.record_residuals("rotation_averaging")
    p.graph.record_residuals("translation_averaging")
    for k, s in enumerate(STAGES):
        p.results[s] = StageResult(stage=s, seconds=0.5 + k, summary={"accepted": 4, "median_residual": 0.0123 * k})
        p.status[s] = StageStatus.DONE
    return p


@pytest.fixture(scope="module")
def report(pipe, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    paths = write_report(pipe, out)
    text = paths[0].read_text(encoding="utf-8")
    parser = _Tables()
    parser.feed(text)
    data = json.loads(re.search(r'id="report-data">(.*?)</script>', text, re.S).group(1).replace("<\\/", "</"))
    return paths, text, parser, data


def test_files(report, pipe):
    paths, _, _, _ = report
    assert [p.name for p in paths] == ["report.html", "report.pdf"]
    pdf = paths[1].read_bytes()
    assert pdf.startswith(b"%PDF")
    assert len(re.findall(rb"/Type\s*/Page[^s]", pdf)) >= 6


def test_every_scan_and_every_edge_is_in_the_html(report, pipe):
    _, text, parser, _ = report
    for name in pipe.info:
        assert html_text(name) in text
    rows = parser.tables["edges"]
    assert rows[0][:3] == ["source", "target", "method"]
    got = {(r[0], r[1]): r for r in rows[1:]}
    assert set(got) == {e.key for e in pipe.graph.edges}
    states = {k: r[7] for k, r in got.items()}
    assert sorted(states.values()) == ["disabled", "enabled", "enabled", "enabled", "rejected"]
    assert [r[0] for r in parser.tables["scans"][1:]] == list(pipe.info)
    assert [r[0] for r in parser.tables["stages"][1:]] == STAGES
    assert "feature support 12 &lt; 30 &amp; &lt;dubious&gt;" in text  # escaped, not markup


def test_edge_numbers_match_the_pipeline(report, pipe):
    _, _, parser, data = report
    rows = {(r[0], r[1]): r for r in parser.tables["edges"][1:]}
    by_key = {(e["source"], e["target"]): e for e in data["edges"]}
    for e in pipe.graph.edges:
        d = by_key[e.key]
        assert d["overlap"] == e.metrics["overlap"]
        assert d["pairwise_rmse"] == e.metrics["inlier_rmse"]
        assert d["weight"] == e.weight
        assert d["state"] == ("enabled" if e.enabled else "rejected" if not e.accepted else "disabled")
        r = rows[e.key]
        assert r[3] == pct(e.metrics["overlap"])
        assert r[4] == fmt(e.metrics["inlier_rmse"])
        assert r[6] == fmt(e.weight, 3)
        if e.accepted:  # RMSE under the global poses: the last stage's residuals
            res = e.residuals["translation_averaging"]
            assert d["rmse"] == res["inlier_rmse"] and d["rmse_stage"] == "translation_averaging"
            assert r[5] == fmt(res["inlier_rmse"])
        else:
            assert d["rmse"] is None and r[5] == "–"
        assert r[8] == e.reason


def test_stage_numbers_match_the_pipeline(report, pipe):
    _, text, parser, data = report
    for row, s in zip(parser.tables["stages"][1:], STAGES, strict=True):
        res = pipe.results[s]
        assert row[1] == "done"
        assert row[2] == fmt(res.seconds, 3)
        assert fmt(res.summary["median_residual"]) in row[3]
    assert [d["seconds"] for d in data["stages"]] == [pipe.results[s].seconds for s in STAGES]
    assert data["total_seconds"] == pytest.approx(sum(pipe.results[s].seconds for s in STAGES))
    assert data["counts"] == {"scans": 4, "included": 4, "edges": 5, "accepted": 4, "enabled": 3}


def test_per_scan_residuals_match_an_independent_computation(report, pipe):
    from scipy.spatial import cKDTree

    _, _, parser, data = report
    thr = OVERLAP_FACTOR * pipe.resolution.fine_voxel
    assert data["overlap_threshold"] == pytest.approx(thr)
    world = {n: transform_points(pipe.graph.pose(n), pipe.working[n].fine) for n in pipe.info}
    normals = {n: pipe.working[n].fine_normals @ pipe.graph.pose(n)[:3, :3].T for n in pipe.info}
    rows = {r[0]: r for r in parser.tables["scans"][1:]}
    for s in data["scans"]:
        a = s["name"]
        others = [b for b in pipe.info if b != a]
        P = np.concatenate([world[b] for b in others])
        N = np.concatenate([normals[b] for b in others])
        d, idx = cKDTree(P).query(world[a])
        ov = d <= thr
        plane = np.abs(((world[a] - P[idx]) * N[idx]).sum(axis=1))[ov]
        r = s["residuals"]
        assert r["points"] == len(world[a]) and r["overlap_points"] == int(ov.sum()) > 0
        assert r["p2p_median"] == pytest.approx(np.median(d[ov]), rel=1e-12)
        assert r["p2p_p90"] == pytest.approx(np.percentile(d[ov], 90), rel=1e-12)
        assert r["p2plane_median"] == pytest.approx(np.median(plane), rel=1e-9)
        assert r["p2plane_p90"] == pytest.approx(np.percentile(plane, 90), rel=1e-9)
        assert r["p2plane_rms"] == pytest.approx(np.sqrt(np.mean(plane**2)), rel=1e-9)
        owners = np.searchsorted(np.cumsum([len(world[b]) for b in others]), idx[ov], side="right")
        assert r["nearest_scan"] == others[int(np.argmax(np.bincount(owners, minlength=len(others))))]
        row = rows[a]
        assert row[1] == fmt(pipe.info[a].num_points)
        assert row[3] == pct(r["overlap_fraction"])
        assert row[4] == fmt(r["p2p_median"]) and row[6] == fmt(r["p2plane_median"])
        # ground-truth poses: the residuals are at the noise level, far below the overlap threshold
        assert r["p2plane_median"] < 0.25 * thr


def test_images_are_embedded_and_nothing_is_external(report):
    _, text, parser, _ = report
    srcs = [i["src"] for i in parser.imgs]
    assert len(srcs) == 2
    for src in srcs:
        assert src.startswith("data:image/png;base64,")
        png = base64.b64decode(src.split(",", 1)[1])
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert not re.search(r'(src|href)="(https?:|//|file:)', text)
    assert "<link" not in text and "<script src" not in text


def test_config_and_versions(report, pipe):
    import numpy

    _, text, parser, data = report
    assert data["config_yaml"] == pipe.config.to_yaml()
    assert html_text(pipe.config.to_yaml().splitlines()[0]) in text
    versions = dict((r[0], r[1]) for r in parser.tables["versions"])
    assert versions["numpy"] == numpy.__version__
    for k in ("wednesday", "python", "scipy", "open3d", "torch", "gtsam"):
        assert k in versions


def test_pose_graph_line_styles(report, pipe):
    _, _, _, data = report
    fig = pose_graph_figure(data)
    ax = fig.axes[0]
    styles = [ln.get_linestyle() for ln in ax.get_lines()]
    assert styles.count("-") == 3 and styles.count("--") == 1 and styles.count(":") == 1
    assert len(fig.axes) == 2  # the RMSE colour bar


def test_report_of_a_pipeline_that_has_not_run(tmp_path):
    """Nothing run, no working copies: still a report (residuals from the scans under their poses)."""
    from engine.synthetic import make_dataset

    ds = make_dataset(kind="room", n_scans=3, seed=1, points_per_scan=3000)
    p = Pipeline(ds.scans, work_dir=tmp_path / "w")
    p.graph.set_poses({n: np.asarray(T, dtype=np.float64) for n, T in ds.gt_world_from_scan.items()})
    paths = write_report(p, tmp_path / "r", pdf=False)
    assert [x.name for x in paths] == ["report.html"]
    text = paths[0].read_text()
    parser = _Tables()
    parser.feed(text)
    assert [r[1] for r in parser.tables["stages"][1:]] == ["pending"] * 5
    data = collect_report(p)
    assert all(s["residuals"]["overlap_points"] > 0 for s in data["scans"])
    assert data["edges"] == [] and data["final_stage"] is None


def test_unwritable_report_folder_raises_export_error(pipe, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ExportError) as info:
        write_report(pipe, blocker / "sub", pdf=False)
    assert info.value.path == blocker / "sub" / "report.html"


def test_plane_axes():
    rng = np.random.default_rng(1)
    flat = np.c_[rng.uniform(-50, 50, (10, 2)), rng.normal(scale=0.1, size=10)] + [500000, 5000000, 100]
    ax = plane_axes(flat)
    assert np.abs(ax[:, 2]).max() < 0.01  # a horizontal layout is a plan view
    assert np.cross(ax[0], ax[1])[2] > 0.99  # seen from above
    wall = np.c_[rng.uniform(-5, 5, 8), np.zeros(8), rng.uniform(0, 3, 8)]
    ax = plane_axes(wall)
    assert abs(abs(np.cross(ax[0], ax[1])[1]) - 1) < 1e-9
    line = np.c_[np.arange(5.0), np.zeros(5), np.zeros(5)]
    ax = plane_axes(line)
    np.testing.assert_allclose(np.abs(ax[0]), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(np.cross(ax[0], ax[1]), [0, 0, 1], atol=1e-12)
    for pts in (np.zeros((1, 3)), np.zeros((0, 3))):
        ax = plane_axes(pts)
        np.testing.assert_allclose(ax @ ax.T, np.eye(2), atol=1e-12)


def test_format_helpers():
    assert fmt(None) == "–" and fmt(float("nan")) == "–" and fmt(3) == "3" and fmt(0.0123456) == "0.01235"
    assert fmt(True) == "yes" and pct(0.5) == "50.0%" and pct(None) == "–"
    assert fmt({"a": 1, "b": 0.5}) == "a: 1, b: 0.5"
