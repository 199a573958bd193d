"""docs/architecture.md names every module of the tree (its path within its package, or its file name in
its folder's row), so that a module added or moved without its line fails here."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
FOLDERS = ("models", "training", "service", "sim", "cli", "clients/python", "examples/so101", "bench")


def documented_names(text: str) -> set[str]:
    """Every `...py` a backticked span of the document names, whole and by its file name."""
    spans = re.findall(r"`([^`]+)`", text)
    paths = {p.strip() for span in spans for p in re.split(r"[,\s]+", span) if p.endswith(".py")}
    return paths | {p.rsplit("/", 1)[-1] for p in paths}


def modules(folder: str) -> list[str]:
    root = REPO / folder
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*.py")
                  if p.name != "__init__.py" and ".egg-info" not in p.as_posix())


def test_every_module_has_its_line_in_the_architecture_doc():
    names = documented_names((REPO / "docs" / "architecture.md").read_text())
    missing = [f"{folder}/{m}" for folder in FOLDERS for m in modules(folder)
               if m not in names and m.rsplit("/", 1)[-1] not in names]
    assert missing == [], f"docs/architecture.md does not name: {missing}"


def test_the_check_sees_a_missing_module():
    assert "lm_runtime.py" in documented_names("| `lm_runtime.py` | the runtime |")
    assert "queue.py" not in documented_names("| `engine.py` | the queue |")
