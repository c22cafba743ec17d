"""The README's tables are generated from benchmarks/results/*.json (benchmarks/readme_tables.py):
they must be what the JSON gives, byte for byte."""

from __future__ import annotations

import difflib
import importlib.util
import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("readme_tables", ROOT / "benchmarks" / "readme_tables.py")
assert _spec is not None and _spec.loader is not None
readme_tables = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(readme_tables)

README = (ROOT / "README.md").read_text()


def test_the_readme_tables_are_the_json():
    wanted = readme_tables.render(README, readme_tables.load_results())
    diff = "".join(difflib.unified_diff(README.splitlines(True), wanted.splitlines(True), "README.md", "generated"))
    assert wanted == README, f"run python benchmarks/readme_tables.py\n{diff[:4000]}"


def test_every_table_has_its_place_in_the_readme():
    """A table whose benchmark has written results must be in the README. One whose results
    file does not exist yet (the benchmark not run) can wait for it: its function raises
    TableError for the missing file the moment its markers are added."""
    lines = {line.strip() for line in README.splitlines()}
    results = readme_tables.load_results()
    missing = []
    for name, fn in readme_tables.TABLES.items():
        if f"<!-- table:{name} -->" in lines:
            continue
        try:
            fn(results)
        except KeyError:
            continue  # its results file is not there yet
        missing.append(name)
    assert not missing, f"registered in benchmarks/readme_tables.py, with results, but not in README.md: {missing}"


def test_a_changed_result_changes_the_readme(tmp_path):
    """The block is computed from the JSON: a new wall time shows up, the rest stays."""
    results = tmp_path / "results"
    shutil.copytree(ROOT / "benchmarks" / "results", results)
    path = results / "calibration.json"
    data = json.loads(path.read_text())
    data["results"][0]["wall_s"] = 12.345
    path.write_text(json.dumps(data))
    readme = tmp_path / "README.md"
    readme.write_text(README)

    assert readme_tables.main(["--check", "--readme", str(readme), "--results", str(results)]) == 1
    assert readme.read_text() == README  # --check writes nothing
    assert readme_tables.main(["--readme", str(readme), "--results", str(results)]) == 0
    changed = [
        (old, new) for old, new in zip(README.splitlines(), readme.read_text().splitlines(), strict=True) if old != new
    ]
    assert len(changed) == 1
    old, new = changed[0]
    assert new.startswith("  | compact | 1 | 209 |") and "| 12.3 |" in new and "| 12.3 |" not in old
    assert readme_tables.main(["--check", "--readme", str(readme), "--results", str(results)]) == 0


def test_a_block_inside_a_list_item_keeps_its_indent():
    readme = "- item\n\n  <!-- table:calibration -->\n  stale\n  <!-- /table -->\nafter\n"
    out = readme_tables.render(readme, readme_tables.load_results())
    body = out.splitlines()[3:-2]
    assert body[0].startswith("  | preset | averages |")
    assert all(line == "" or line.startswith("  ") for line in body)
    assert "stale" not in out and out.endswith("  <!-- /table -->\nafter\n")


@pytest.mark.parametrize(
    ("readme", "message"),
    [
        ("<!-- table:calibration -->\nno end\n", "never closed"),
        ("text\n<!-- /table -->\n", "without an opening marker"),
        ("<!-- table:calibration -->\n<!-- table:pywfs -->\n<!-- /table -->\n", "opens inside"),
        ("<!-- table:no_such_table -->\n<!-- /table -->\n", "no table 'no_such_table'"),
    ],
)
def test_broken_markers_are_named(readme, message):
    with pytest.raises(readme_tables.TableError, match=message):
        readme_tables.render(readme, readme_tables.load_results())


def test_a_missing_results_file_is_named():
    with pytest.raises(readme_tables.TableError, match="'calibration' missing"):
        readme_tables.render("<!-- table:calibration -->\n<!-- /table -->\n", {})


def test_markers_quoted_in_prose_are_not_blocks():
    readme = "Blocks sit between `<!-- table:NAME -->` and `<!-- /table -->` lines.\n"
    assert readme_tables.render(readme, {}) == readme
