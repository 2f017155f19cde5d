"""The Python example of docs/comparison.md, run as written, docs/design.md's worked example of
adding a model, applied as written, and every file of the tree that README.md and docs/*.md cite,
there."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

DOC = Path(__file__).parent.parent / "docs" / "comparison.md"


def test_the_comparison_pages_python_example_runs(tmp_path, monkeypatch, capsys):
    (code,) = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.DOTALL)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(DOC), "exec"), {})
    lines = capsys.readouterr().out.splitlines()
    pattern = r"relMSE \d+\.\d{3} \(floor \d+\.\d{3}\), energy \d+\.\d{2}"
    assert [line.split(":")[0] for line in lines[:2]] == ["shadow", "ivrom"]
    assert all(re.search(pattern, line) for line in lines[:2]), lines
    report = tmp_path / "results" / "hollow-python" / "report.html"
    assert lines[2] == str(Path("results/hollow-python/report.html"))
    assert "<table>" in report.read_text()


ROOT = Path(__file__).parent.parent
DESIGN = ROOT / "docs" / "design.md"


def test_the_design_pages_model_example_is_the_whole_diff(tmp_path):
    """docs/design.md §10's diff, applied to a copy of the package, adds a model that renders,
    is listed, and whose setting its record checks: nothing else need be edited."""

    section = DESIGN.read_text().split("## §10 Adding a model", 1)[1]
    (diff,) = re.findall(r"```diff\n(.*?)```", section, flags=re.DOTALL)
    package = Path(__file__).parent.parent / "ivrom"
    shutil.copytree(package, tmp_path / "ivrom", ignore=shutil.ignore_patterns("__pycache__"))
    (tmp_path / "model.diff").write_text(diff)
    subprocess.run(["git", "apply", "model.diff"], cwd=tmp_path, check=True)
    code = (
        "import numpy as np\n"
        "from ivrom import load_scene, render\n"
        "from ivrom.errors import InputError\n"
        "from ivrom.models import MODELS, INDIRECT_MODELS\n"
        "scene = load_scene('spheres', ['camera.width=12', 'camera.height=12',\n"
        "                   'ivrom.engine=\"numpy\"', 'ivrom.ambient_level=0.5'])\n"
        "r = render(scene, 'ambient')\n"
        # A light field needs nothing of the fused engine: it composites the same image.
        "f = render(scene.with_overrides(['ivrom.engine=\"fused\"']), 'ambient')\n"
        "same = bool(np.abs(f.image - r.image).max() <= 2e-6 * r.image.max())\n"
        "try:\n"
        "    load_scene('spheres', ['ivrom.ambient_level=2'])\n"
        "except InputError as e:\n"
        "    message = str(e)\n"
        "print(MODELS[-1], 'ambient' in INDIRECT_MODELS, r.image.max() > 0, not r.direct.any(),\n"
        "      same)\n"
        "print(message)\n"
        # The comparison gains its row, and the schema file (which names no rows) still holds.
        "from experiments.comparison.compare import ALL_ROW_NAMES\n"
        "from experiments.comparison.metrics_schema import metrics_schema, schema_text\n"
        "from importlib import resources\n"
        "schema = metrics_schema()['properties']['rows']['items']['properties']\n"
        "file = (resources.files('experiments') / 'schemas' / 'metrics.schema.json').read_text()\n"
        "print(ALL_ROW_NAMES[-1], 'ambient' in schema['name']['enum'], file == schema_text())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        # The patched package first; experiments/ from the tree.
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])},
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.splitlines() == [
        "ambient True True True True",
        "scene: ivrom.ambient_level must be in [0, 1]",
        "ambient True True",
    ], out.stdout


# -- the pages cite files that exist -------------------------------------------------------------
#: The tree's folders whose files the pages cite, and the kinds of file they cite there.
CITED = r"(?:ivrom|reference|experiments|tests|docs)/[\w./-]*?\.(?:py|md|toml|json)"
#: A path in backticks (from the repository's root) or a link's target (from the page's folder).
_IN_BACKTICKS = re.compile(rf"`[^`\n]*?\b({CITED})(?![\w/])[^`\n]*`")
_LINK = re.compile(r"\]\(([^)\s#]+)")


def cited_paths(page: Path, root: Path = ROOT) -> list[tuple[str, Path]]:
    """``(as written, path)`` of each file of the tree at ``root`` that ``page`` cites: in
    backticks (read from ``root``) or as a link (read from the page's folder)."""
    text = page.read_text()
    out = [(m.group(1), root / m.group(1)) for m in _IN_BACKTICKS.finditer(text)]
    for m in _LINK.finditer(text):
        target = (page.parent / m.group(1)).resolve()
        if target.is_relative_to(root) and re.fullmatch(CITED, str(target.relative_to(root))):
            out.append((m.group(1), target))
    return out


def _pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_every_file_the_pages_cite_exists():
    # A module moved or renamed leaves no stale citation in the README or the docs.
    missing = [
        f"{page.relative_to(ROOT)}: {written}"
        for page in _pages()
        for written, path in cited_paths(page)
        if not path.is_file()
    ]
    assert not missing, missing


def test_the_citation_check_sees_a_stale_path(tmp_path):
    # A check on the checker: both forms are found, a missing file is told apart from one that
    # exists, and paths outside the cited folders (results/, a URL) are left alone.
    for existing in ("ivrom/cli.py", "docs/design.md"):
        (tmp_path / existing).parent.mkdir(exist_ok=True)
        (tmp_path / existing).write_text("")
    page = tmp_path / "docs" / "page.md"
    page.write_text(
        "see `experiments/no_such_module.py` and `ivrom/cli.py:main`, "
        "[the design](../docs/design.md#s8), [gone](../tests/test_gone.py), "
        "`results/x/metrics.json` and [a site](https://example.org/a.py)\n"
    )
    found = {written: path.is_file() for written, path in cited_paths(page, tmp_path.resolve())}
    assert found == {
        "experiments/no_such_module.py": False,
        "ivrom/cli.py": True,
        "../docs/design.md": True,
        "../tests/test_gone.py": False,
    }
