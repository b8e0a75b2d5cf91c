"""Files a user hands in that are not what they should be give a typed error naming the file: a config
that is not UTF-8 text or nested too deeply, and transforms with absurd translations."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from engine.core.config import PipelineConfig
from engine.core.errors import ConfigError, InvalidTransformError
from engine.core.geometry import MAX_TRANSLATION, validate_transform


@pytest.mark.parametrize(
    ("content", "said"),
    [
        (b"\x00\xff\xfe\n", "byte 0xff at offset 1 is not UTF-8"),
        (b"pairwise:\n  workers: 1\nunits: m\n\xe9\n", "byte 0xe9 at offset 32 is not UTF-8"),
        (b"[" * 100_000, "nested too deeply"),
    ],
)
def test_a_config_that_is_not_yaml_text_is_a_config_error(tmp_path: Path, content: bytes, said: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_bytes(content)
    with pytest.raises(ConfigError) as info:
        PipelineConfig.load(path)
    assert str(path) in str(info.value) and said in str(info.value), str(info.value)


def test_a_config_with_a_byte_order_mark_loads(tmp_path: Path) -> None:
    path = tmp_path / "bom.yaml"
    path.write_bytes("\ufeffseed: 7\n".encode())
    assert PipelineConfig.load(path).seed == 7


@pytest.mark.parametrize("command", [["dump-config"], ["align", "SCANS", "--out", "OUT", "-q"]])
def test_the_commands_name_a_config_that_is_not_utf8(tmp_path: Path, command: list[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"\x00\xff\xfe\n")
    (tmp_path / "scans").mkdir()
    args = [str(tmp_path / "scans") if a == "SCANS" else str(tmp_path / "out") if a == "OUT" else a for a in command]
    r = subprocess.run([sys.executable, "-m", "engine.cli", *args, "--config", str(bad)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    assert f"invalid configuration in {bad}: not a text file" in r.stderr


def _pose(t: object) -> list[list[object]]:
    return [[1.0, 0.0, 0.0, t], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


@pytest.mark.parametrize(
    ("t", "said"),
    [(1e300, "translation component 1e+300 is not below 1e+15"), (-2e15, "translation component 2e+15"),
     (10**400, "a number is too large"), (float("inf"), "NaN or inf")],
)
def test_absurd_translations_are_refused_naming_the_transform(t: object, said: str) -> None:
    with pytest.raises(InvalidTransformError) as info:
        validate_transform(_pose(t), "poses.json: scan 'a'")
    assert "poses.json: scan 'a'" in str(info.value) and said in str(info.value), str(info.value)


def test_large_real_coordinates_are_accepted() -> None:
    # Earth-centred coordinates in millimetres are about 6.4e9; the bound leaves a margin of 1e5 over them
    for t in (6.4e9, -6.4e12, 0.99 * MAX_TRANSLATION):
        T = validate_transform(_pose(t))
        assert T[0, 3] == t
    assert np.isfinite(np.linalg.norm(validate_transform(_pose(0.99 * MAX_TRANSLATION))[:3, 3]) ** 2)


def test_whether_a_run_finished_is_asked_of_any_poses_file_without_a_traceback(tmp_path: Path) -> None:
    """`wednesday export` asks first; a poses.json nested too deeply gave a RecursionError there (the reader
    of the poses names the file)."""
    from engine.app.outputs import alignment_unfinished

    for content in (b"[" * 100_000 + b"]" * 100_000, b"\xff\xfe", b"[1, 2]", b'{"complete": false}'):
        (tmp_path / "poses.json").write_bytes(content)
        assert alignment_unfinished(tmp_path) == ("the run did not finish" if b"complete" in content else None)


def test_a_damaged_graph_json_is_named_as_a_results_file(tmp_path: Path) -> None:
    """Not "invalid configuration in …/graph.json": it is a results file."""
    from engine.core.errors import UsageError
    from engine.export.results import load_results_graph

    eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    (tmp_path / "poses.json").write_text(json.dumps({"world_from_scan": {"a": eye, "b": eye}}))
    (tmp_path / "graph.json").write_bytes(b"{\"edges\": [")
    with pytest.raises(UsageError, match="graph.json: not a readable results file: not JSON") as info:
        load_results_graph(tmp_path)
    assert "invalid configuration" not in str(info.value)
    with pytest.raises(UsageError, match="no poses.json: not a results folder"):
        load_results_graph(tmp_path / "nowhere")
