"""The README's commands stay true: CI runs its test command verbatim; its Python example runs."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_test_command() -> None:
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    commands = re.findall(r"^python3 -m venv .*$", readme, flags=re.M)
    assert len(commands) == 2, commands
    test_cmd = next(c for c in commands if "pytest" in c)
    assert test_cmd in ci.splitlines()
    lint = re.findall(r"^\.venv/bin/ruff check .*$", readme, flags=re.M)
    assert len(lint) == 1 and "mypy src" in lint[0] and "format --check" in lint[0], lint
    assert lint[0] in ci.splitlines()


def test_readme_python_example_runs_verbatim(orchard: dict[str, Path], tmp_path: Path) -> None:
    import os
    import shutil
    import subprocess
    import sys

    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert len(blocks) == 1
    shutil.copyfile(orchard["gpkg"], tmp_path / "map.gpkg")
    shutil.copytree(orchard["repeat"], tmp_path / "repeat")
    out = subprocess.run(
        [sys.executable, "-c", blocks[0]],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env=os.environ.copy(),
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    best_tree, probability = out.stdout.split("\n")[-2].split()
    assert 0 <= int(best_tree) and 0.0 < float(probability) <= 1.0
