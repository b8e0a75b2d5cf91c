"""Packaging and layout contracts: the engine stays headless, the CLI entry points work, the sample ships.

* no engine module imports (or even tries to import) Qt, VTK, pyvista or ``wednesday_gui``;
* no ``print(`` in engine library code (only ``engine/cli/main.py`` talks to the terminal);
* ``wednesday --version`` reports open3d / torch / gtsam and exits 0;
* ``wednesday dump-config`` output loads back into an equal ``PipelineConfig``;
* ``assets/sample`` holds the demo scans with their licence.
"""

from __future__ import annotations

import ast
import json
import pkgutil
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import engine

REPO = Path(__file__).resolve().parents[1]
ENGINE_DIR = Path(engine.__file__).resolve().parent
SAMPLE = REPO / "assets" / "sample"
FORBIDDEN = {
    "PySide6",
    "shiboken6",
    "PyQt5",
    "PyQt6",
    "PySide2",
    "qtpy",
    "pyvistaqt",
    "pyvista",
    "vtk",
    "vtkmodules",
    "wednesday_gui",
}


def engine_modules() -> list[str]:
    names = ["engine"]
    for info in pkgutil.walk_packages([str(ENGINE_DIR)], prefix="engine."):
        if info.name.rsplit(".", 1)[-1] != "__main__":
            names.append(info.name)
    return sorted(names)


def wednesday_cmd() -> list[str]:
    """The installed ``wednesday`` console script next to this interpreter, else ``python -m engine.cli``."""
    exe = shutil.which("wednesday", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "engine.cli"]


def run(args: list[str], timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=REPO)


def test_engine_modules_are_found():
    mods = engine_modules()
    for expected in ("engine.app.pipeline", "engine.cli.main", "engine.io", "engine.io.pcd", "engine.core.config"):
        assert expected in mods


def test_engine_never_imports_gui_libraries():
    """Import every engine module in a fresh interpreter; no GUI library may be loaded or even looked up."""
    code = f"""
import importlib, json, sys
FORBIDDEN = {sorted(FORBIDDEN)!r}
attempts = []

class Recorder:
    # records every attempt to import a forbidden top-level package, also those inside try/except
    @staticmethod
    def find_spec(name, path=None, target=None):
        if name.split('.')[0] in FORBIDDEN:
            attempts.append(name)
        return None

sys.meta_path.insert(0, Recorder)
failed = {{}}
for name in {engine_modules()!r}:
    try:
        importlib.import_module(name)
    except Exception as exc:
        failed[name] = f"{{type(exc).__name__}}: {{exc}}"
loaded = sorted(m for m in sys.modules if m.split('.')[0] in FORBIDDEN)
print(json.dumps({{"failed": failed, "loaded": loaded, "attempts": sorted(set(attempts))}}))
"""
    proc = run([sys.executable, "-c", code])
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["failed"] == {}, f"engine modules that do not import: {report['failed']}"
    assert report["loaded"] == [], f"engine imports GUI libraries: {report['loaded']}"
    assert report["attempts"] == [], f"engine tries to import GUI libraries: {report['attempts']}"


def _print_calls(path: Path) -> list[int]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    return [
        node.lineno
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print"
    ]


def test_no_print_in_engine_library_code():
    offenders = {}
    files = sorted(ENGINE_DIR.rglob("*.py"))
    assert files
    for f in files:
        if f == ENGINE_DIR / "cli.py":
            continue
        lines = _print_calls(f)
        if lines:
            offenders[str(f.relative_to(REPO))] = lines
    assert offenders == {}, f"print() in engine library code (use logging): {offenders}"


def test_version_reports_native_libraries():
    proc = run([*wednesday_cmd(), "--version"])
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert f"wednesday {engine.__version__}" in out
    for lib in ("open3d", "torch", "gtsam"):
        assert re.search(rf"\b{lib}\b[^,)]*: ok", out), f"{lib} not reported as loadable: {out!r}"


def test_dump_config_round_trips():
    from engine.core.config import PipelineConfig

    proc = run([*wednesday_cmd(), "dump-config"], timeout=120)
    assert proc.returncode == 0, proc.stderr
    data = yaml.safe_load(proc.stdout)
    assert isinstance(data, dict)
    cfg = PipelineConfig.from_dict(data)
    assert cfg == PipelineConfig()
    assert cfg.to_yaml() == proc.stdout


def test_dump_config_of_a_saved_config(tmp_path):
    from engine.core.config import PipelineConfig

    path = tmp_path / "c.yaml"
    path.write_text("seed: 7\nskip: [translation_reestimation]\n")
    proc = run([*wednesday_cmd(), "dump-config", "--config", str(path)], timeout=120)
    assert proc.returncode == 0, proc.stderr
    cfg = PipelineConfig.from_dict(yaml.safe_load(proc.stdout))
    assert cfg.seed == 7 and cfg.skip == ["translation_reestimation"]


def test_sample_ships_with_licence():
    assert SAMPLE.is_dir()
    scans = sorted(SAMPLE.glob("capture000*.pcd"))
    assert [p.name for p in scans] == [f"capture000{i}.pcd" for i in range(1, 6)]
    licence = (SAMPLE / "LICENSE.PCL-data.txt").read_text()
    assert "Point Cloud Library" in licence and "Redistribution" in licence
    readme = (SAMPLE / "README.md").read_text()
    assert "BSD" in readme and "5c26bdd0591ba150b91858b5c9fe5e91cb39ae86" in readme
    total = sum(p.stat().st_size for p in SAMPLE.iterdir() if p.is_file())
    assert total < 3_000_000, f"assets/sample is {total} bytes"
    assert (REPO / "assets" / "make_sample.py").is_file()


def test_sample_reads_as_five_scans():
    from engine.io import read_folder

    result = read_folder(SAMPLE)
    assert result.errors == []
    assert sorted(s.name for s in result.scans) == [f"capture000{i}.pcd" for i in range(1, 6)]
    for s in result.scans:
        assert 20_000 <= s.num_points <= 45_000
        assert s.metadata.get("dropped_invalid_points", 0) == 0


@pytest.mark.parametrize("name", ["README.md", "mkdocs.yml", "docs/development.md"])
def test_top_level_docs_exist(name):
    assert (REPO / name).is_file()
