"""docs/results.md is what `python -m bench.results_doc` builds from bench/results now (`make results`
after a bench writes a result), the build follows its inputs, and it names no machine's folders."""

from __future__ import annotations

import json
import shutil

import pytest

from bench import results_doc
from bench.results import RESULTS


@pytest.fixture
def results(tmp_path):
    """A copy of bench/results to change (its .md and .json files: all the build reads)."""
    copy = tmp_path / "results"
    copy.mkdir()
    for path in RESULTS.iterdir():
        if path.suffix in (".md", ".json"):
            shutil.copy(path, copy)
    return copy


def test_docs_results_md_is_what_the_command_builds_now():
    assert results_doc.DOC.read_text() == results_doc.build(RESULTS), (
        "docs/results.md is stale: run `make results` (python -m bench.results_doc)")


def test_a_changed_result_changes_the_document_and_check_says_it_is_stale(results, tmp_path, monkeypatch, capsys):
    doc = tmp_path / "results.md"
    monkeypatch.setattr(results_doc, "RESULTS", results)
    monkeypatch.setattr(results_doc, "DOC", doc)
    assert results_doc.main([]) == 0 and results_doc.main(["--check"]) == 0
    md = results / "verify_stage.md"
    md.write_text(md.read_text() + "\nA line the bench added.\n")
    assert "A line the bench added." in results_doc.build(results)
    assert results_doc.main(["--check"]) == 1
    assert "stale" in capsys.readouterr().out
    assert "A line the bench added." not in doc.read_text()  # --check writes nothing


def test_every_result_is_in_the_document_in_its_group(results):
    (results / "brand_new_bench.json").write_text(json.dumps({"rows": [{"a": 1.23456, "b": "x"}]}))
    text = results_doc.build(results)
    for path in results.iterdir():
        assert f"bench/results/{path.name}" in text, path.name
    other = text.split(f"## {results_doc.OTHER}\n", 1)[1]
    assert "brand_new_bench.json" in other and "| 1.235 | x |" in other
    assert text.index("## Service latency and load") < text.index("## Cup and Fork steering") < text.index(
        "## SO-101") < text.index("## Verifier")


def test_machine_paths_are_shortened(results):
    (results / "service-tiny-0.json").write_text(json.dumps({"bundle": "/home/someone/cache/bench-tiny-bundle"}))
    (results / "load.md").write_text("# Load\n\nbundle /work/someone/cache/tiny, logs in /tmp/forewarn-x/a.log\n")
    text = results_doc.build(results)
    assert "bundle .../bench-tiny-bundle" in text and "logs in .../a.log" in text
    assert not results_doc.MACHINE_PATH.search(text)
    assert not results_doc.MACHINE_PATH.search(results_doc.build(RESULTS))
    assert results_doc.neutral("GET /steer of bundles/cup at http://host/work/x") == (
        "GET /steer of bundles/cup at http://host/work/x", False)
