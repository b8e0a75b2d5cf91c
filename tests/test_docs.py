"""The documentation: the MkDocs site builds with ``--strict``, and the examples of the README and the site run.

An example is a ```` ```python ```` block whose first line is ``# example: NAME``: a complete script, run in a
temporary folder that links the repository's ``assets/``. A ``# writes: PATH ...`` line names files (relative
to that folder) that the script must have written.
"""

from __future__ import annotations

import html
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
EXAMPLE = re.compile(r"^```python\n(# example: ([\w-]+)\n.*?)^```", re.MULTILINE | re.DOTALL)


def _examples() -> list[tuple[str, str, str]]:
    """``(name, page, code)`` of every example block."""
    return [(m.group(2), p.name, m.group(1)) for p in PAGES for m in EXAMPLE.finditer(p.read_text())]


def _text(page: Path) -> str:
    """The text of a built page, without its tags."""
    return html.unescape(re.sub(r"<[^>]+>", "", page.read_text()))


def test_docs_build_strict(tmp_path: Path) -> None:
    site = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
                          cwd=REPO, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert proc.returncode == 0, proc.stderr
    cli = _text(site / "cli" / "index.html")
    for expected in ("wednesday align", "--largest-component", "wednesday edit undo", "wednesday train odin"):
        assert expected in cli, expected
    pipeline = _text(site / "pipeline" / "index.html")
    for expected in ("translation_averaging.truncation_factor", "pairwise.classical.polish", "stages"):
        assert expected in pipeline, expected
    api = _text(site / "api" / "index.html")
    for expected in ("def align(", "def evaluate(", "Alignment.save", "Returns"):
        assert expected in api, expected
    assert "-reference -->" not in cli + pipeline + api  # every placeholder was replaced


def test_examples_are_found() -> None:
    examples = _examples()
    names = [name for name, _, _ in examples]
    assert len(names) == len(set(names)), names
    assert "readme" in names and len(names) >= 3, names
    for name, page, code in examples:
        assert 'if __name__ == "__main__":' in code, f"{page}: example {name} needs the __main__ guard"


@pytest.mark.slow
@pytest.mark.parametrize(("name", "page", "code"), _examples(), ids=[e[0] for e in _examples()])
def test_docs_examples_run(name: str, page: str, code: str, tmp_path: Path) -> None:
    (tmp_path / "assets").symlink_to(REPO / "assets", target_is_directory=True)
    (tmp_path / "tmp").mkdir()
    script = tmp_path / f"{name}.py"
    script.write_text(code)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
           "TMPDIR": str(tmp_path / "tmp")}
    proc = subprocess.run([sys.executable, script.name], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600, env=env)
    assert proc.returncode == 0, f"{page}: example {name} failed\n{proc.stdout}\n{proc.stderr}"
    writes = [w for line in code.splitlines() if line.startswith("# writes:") for w in line.split(":", 1)[1].split()]
    missing = [w for w in writes if not (tmp_path / w).is_file()]
    assert not missing, f"{page}: example {name} did not write {missing}"
