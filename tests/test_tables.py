"""One source for every published number: each table block in README.md and docs/ equals its
``docs/results/<name>.csv`` (and a CSV written from raw results equals what they give), and the
check fails when a single number is edited by hand."""

from __future__ import annotations

import importlib.util
import json
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
SPEC = importlib.util.spec_from_file_location("tables_script", ROOT / "scripts" / "tables.py")
assert SPEC is not None and SPEC.loader is not None
tables = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(tables)


def copy_of_repository(tmp_path: pathlib.Path) -> pathlib.Path:
    """The pages, results and table sources of this repository in a temporary folder (no figures)."""
    shutil.copy(ROOT / "README.md", tmp_path / "README.md")
    shutil.copytree(ROOT / "docs", tmp_path / "docs", ignore=shutil.ignore_patterns("*.png"))
    for raw, spec in tables.SOURCES.values():
        where = spec.split(":")[0]
        if where.endswith(".py"):
            (tmp_path / where).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(ROOT / where, tmp_path / where)
    return tmp_path


def test_every_published_table_matches_its_results_file() -> None:
    result = subprocess.run([sys.executable, "scripts/tables.py", "--check"], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "all match their results" in result.stdout
    blocks = sum(len(tables.BLOCK.findall(page.read_text())) for page in tables.pages(ROOT))
    assert blocks >= 30 and f"{blocks} table blocks checked" in result.stdout


def test_one_number_edited_by_hand_fails_the_check_and_the_generator_restores_it(
    tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = copy_of_repository(tmp_path)
    page = root / "docs" / "reproduce.md"
    text = page.read_text()
    block = tables.BLOCK.search(text, text.index("<!-- table: reproduce_maze -->"))
    assert block is not None and "| 45,336 |" in block[0]
    page.write_text(text.replace(block[0], block[0].replace("| 45,336 |", "| 45,337 |")))

    assert tables.main(["--check", "--root", str(root)]) == 1
    out, err = capsys.readouterr()
    assert err == "docs/reproduce.md: table 'reproduce_maze' differs from docs/results/reproduce_maze.csv\n"
    assert "1 out of date" in out
    assert "45,337" in page.read_text()  # --check changes nothing

    assert tables.main(["--root", str(root)]) == 0
    assert page.read_text() == text
    assert tables.main(["--check", "--root", str(root)]) == 0


def test_a_number_edited_by_hand_in_a_measured_csv_and_its_page_alike_fails_the_check(
    tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A table with raw results is checked against them too: editing its CSV and page together is caught."""
    root = copy_of_repository(tmp_path)
    csv_path, page = root / "docs" / "results" / "false_drift.csv", root / "docs" / "drift_tests.md"
    for path, cell in ((csv_path, '"{}"'), (page, "| {} |")):  # the mean delay of the drift row at 1e-8
        text = path.read_text()
        assert text.count(cell.format("3,082")) == 1, path
        path.write_text(text.replace(cell.format("3,082"), cell.format("3,083")))

    assert tables.main(["--check", "--root", str(root)]) == 1
    _, err = capsys.readouterr()
    assert err == (
        "docs/results/false_drift.csv differs from what docs/results/false_drift/false_drift.json gives\n"
        "docs/drift_tests.md: table 'false_drift' differs from docs/results/false_drift.csv\n"
    )
    assert tables.main(["--root", str(root)]) == 0
    assert '"3,082"' in csv_path.read_text() and "| 3,083 |" not in page.read_text()


def test_a_changed_raw_result_reaches_its_csv_and_every_page(tmp_path: pathlib.Path) -> None:
    pytest.importorskip("numba")
    root = copy_of_repository(tmp_path)
    raw = root / "docs" / "figures" / "scale.json"
    results = json.loads(raw.read_text())
    local = next(r for r in results[0]["rows"] if r["detector"] == "local")
    assert local["detector_steps"] == 55
    local["detector_steps"] = 56
    raw.write_text(json.dumps(results))

    new, why = tables.updates(root)
    assert why[0] == "docs/results/scale.csv differs from what docs/figures/scale.json gives"
    assert "docs/scale.md: table 'scale' differs from docs/results/scale.csv" in why
    assert tables.main(["--root", str(root)]) == 0
    assert "| 10,000 | warehouse/obstacle | local | 56 | 2 | 176 |" in (root / "docs" / "scale.md").read_text()
    assert '"10,000",warehouse/obstacle,local,56,2,176' in (root / "docs" / "results" / "scale.csv").read_text()


def test_markdown_of_rows_aligns_numbers_right_and_escapes_pipes() -> None:
    rows = [["method", "steps", "note"], ["a|b", "1,234", "x"], ["c", "**5.0** (1 never)", "-"]]
    assert tables.markdown_table(rows) == (
        "| method | steps | note |\n|---|---:|---|\n| a\\|b | 1,234 | x |\n| c | **5.0** (1 never) | - |\n"
    )


def test_a_block_without_its_csv_is_an_error_naming_the_file(tmp_path: pathlib.Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "page.md").write_text("# Page\n\n<!-- table: nowhere -->\n| a |\n|---|\n<!-- /table -->\n")
    with pytest.raises(FileNotFoundError, match="nowhere.csv"):
        tables.updates(tmp_path)
    assert tables.main(["--check", "--root", str(tmp_path)]) == 2


def test_a_table_a_benchmark_publishes_reaches_its_page(tmp_path: pathlib.Path) -> None:
    from sb3_incrl.experiments.results import publish_table

    (tmp_path / "docs").mkdir()
    page = tmp_path / "docs" / "speed.md"
    page.write_text("# Speed\n\n<!-- table: speed -->\n<!-- /table -->\n\nMeasured.\n")
    path = publish_table("speed", [("env", "steps/s"), ("Maze-v0", "66,964/s")], tmp_path / "docs" / "results")
    assert tables.read_rows(path) == [["env", "steps/s"], ["Maze-v0", "66,964/s"]]
    assert tables.main(["--check", "--root", str(tmp_path)]) == 1
    assert tables.main(["--root", str(tmp_path)]) == 0
    assert page.read_text() == (
        "# Speed\n\n<!-- table: speed -->\n| env | steps/s |\n|---|---:|\n| Maze-v0 | 66,964/s |\n<!-- /table -->\n\nMeasured.\n"
    )


def test_a_benchmark_publishes_its_raw_results_and_the_tables_written_from_them(tmp_path: pathlib.Path) -> None:
    from sb3_incrl.experiments.results import publish_results

    raw = {"runs": [{"steps": 1234}, {"steps": 1236}]}
    rows = [["method", "mean steps"], ["a", "1,235"]]
    written = publish_results(tmp_path / "docs" / "results" / "topic" / "topic.json", raw, {"topic": rows})
    assert written == [tmp_path / "docs" / "results" / "topic" / "topic.json", tmp_path / "docs" / "results" / "topic.csv"]
    assert json.loads(written[0].read_text()) == raw
    assert tables.read_rows(written[1]) == rows

