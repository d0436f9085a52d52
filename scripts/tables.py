"""Every published table from its committed results file: one source for every number.

A table is a CSV ``docs/results/<name>.csv``: its header row is the table's header, its cells the
text to show. In a Markdown page (``README.md``, ``docs/**/*.md``) the table stands between the
lines ``<!-- table: <name> -->`` and ``<!-- /table -->``; this script rewrites every such block
from its CSV. A column is right-aligned when most of its cells read as numbers.

Some CSVs are themselves written from raw results by a function: :data:`SOURCES` names, per
table, the raw results file and the function (``path/to/module.py:function``) that turns its JSON
(or a raw CSV's rows) into the table's rows; a table pooling several runs names a tuple of files,
and its function is given the list of what they read as. Those CSVs are rewritten first. A CSV without an entry there is the
committed results file itself (written by the benchmark that measured it).

    python scripts/tables.py            # rewrite the CSVs from their sources, then every block
    python scripts/tables.py --check    # exit 1, naming each table that differs, changing nothing
"""

from __future__ import annotations

import argparse
import csv
import importlib
import importlib.util
import io
import json
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: table name -> (raw results file from the root, ``package.module:function`` or ``script.py:function`` turning
#: its JSON (or a raw CSV's rows, a dict per row) into the rows; a tuple of files: the list of what each gives).
#: Re-measure, copy the raw file here, run this script: the table changes everywhere.
SOURCES: dict[str, tuple[str | tuple[str, ...], str]] = {
    "scale": ("docs/figures/scale.json", "benchmarks/bench_scale.py:table_rows"),
    "reproduce_maze": ("docs/results/reproduce_maze.json", "sb3_incrl.experiments.results:report_rows"),
    "reproduce_simple_maze": ("docs/results/reproduce_simple_maze.json", "sb3_incrl.experiments.results:report_rows"),
    "reproduce_warehouse": ("docs/results/reproduce_warehouse.json", "sb3_incrl.experiments.results:report_rows"),
    "loca": ("docs/results/loca.json", "sb3_incrl.experiments.loca_report:report_rows"),
    "loca2": ("docs/results/loca2.json", "sb3_incrl.experiments.loca_report:report_rows"),
    "loca_sizes": ("docs/results/loca_sizes.json", "sb3_incrl.experiments.loca_report:size_rows"),
    "nsgym_eval": ("docs/results/nsgym/nsgym_eval.json", "sb3_incrl.experiments.nsgym_eval:table_rows"),
    "soak": ("docs/results/soak/soak.json", "benchmarks/bench_soak.py:table_rows"),
    "soak_drifts": ("docs/results/soak/soak.json", "benchmarks/bench_soak.py:drift_rows"),
    "soak_rss": ("docs/results/soak/soak.json", "benchmarks/bench_soak.py:rss_rows"),
    "default_update": ("docs/results/default_update/summary.json", "sb3_incrl.experiments.results:matrix_rows"),
    "detector_modes": ("docs/results/detector_modes/detector_modes.json", "benchmarks/bench_detectors.py:table_rows"),
    "false_drift": ("docs/results/false_drift/false_drift.json", "benchmarks/bench_false_drift.py:table_rows"),
    "drift_tests_reward_modes": (
        "docs/results/drift_tests_reward_modes/drift_tests_reward_modes.json",
        "benchmarks/bench_reward_modes.py:table_rows",
    ),
    "drift_tests_record_visits": (
        "docs/results/drift_tests_reward_modes/drift_tests_reward_modes.json",
        "benchmarks/bench_reward_modes.py:record_rows",
    ),
    "slip_change_after_alarm": (
        "docs/results/slip_change/after_alarm.json",
        "benchmarks/bench_slip_change.py:after_alarm_rows",
    ),
    "baselines_maze": ("docs/results/baselines/baselines_maze.json", "benchmarks/bench_baselines.py:table_rows"),
    "warehouse_budget": ("docs/results/warehouse/warehouse_budget.json", "benchmarks/bench_warehouse.py:table_rows"),
    # `sb3-incrl benchmark` runs: their matrix.csv (cells with their seconds) and summary.json (the limits)
    "benchmark_matrix_example": (
        "docs/results/benchmark/matrix_example/matrix.csv",
        "sb3_incrl.experiments.benchmark:published_matrix",
    ),
    "benchmark_matrix": (
        "docs/results/benchmark/matrix/matrix.csv",
        "sb3_incrl.experiments.benchmark:published_matrix",
    ),
    "benchmark_limits": (
        "docs/results/benchmark/matrix/summary.json",
        "sb3_incrl.experiments.benchmark:published_limits",
    ),
    "benchmark_stochastic": (
        "docs/results/benchmark/stochastic/matrix.csv",
        "sb3_incrl.experiments.benchmark:published_stochastic",
    ),
    "benchmark_stochastic_limit": (
        "docs/results/benchmark/stochastic/summary.json",
        "sb3_incrl.experiments.benchmark:published_stochastic_limit",
    ),
    # every method at 100 runs (epsilon-greedy): the benchmark's summary.json, and bench_kappa's cells (Dyna-Q+'s
    # kappa, dyna-q+-scaled among them; its dyna-q+ cells equal the benchmark's, which the pooling checks)
    "benchmark_ratio_epsilon_greedy": (
        ("docs/results/benchmark/every_epsilon/summary.json", "docs/results/kappa/kappa.json"),
        "sb3_incrl.experiments.benchmark:published_ratio_epsilon_greedy",
    ),
    "benchmark_summary_epsilon_greedy": (
        ("docs/results/benchmark/every_epsilon/summary.json", "docs/results/kappa/kappa.json"),
        "sb3_incrl.experiments.benchmark:published_summary_epsilon_greedy",
    ),
    "benchmark_backups": (
        "docs/results/benchmark/every_epsilon/summary.json",
        "sb3_incrl.experiments.benchmark:published_backups",
    ),
    "benchmark_detector_steps": (
        "docs/results/benchmark/every_epsilon/summary.json",
        "sb3_incrl.experiments.benchmark:published_detector_steps",
    ),
    "benchmark_shortcut": (
        ("docs/results/benchmark/every_epsilon/summary.json", "docs/results/kappa/kappa.json"),
        "sb3_incrl.experiments.benchmark:published_shortcut",
    ),
    # every method at 30 runs (softmax): the five problems, the blocking maze's fast methods, its planners' few runs
    "benchmark_ratio_softmax": (
        (
            "docs/results/benchmark/every_softmax/summary.json",
            "docs/results/benchmark/every_softmax_blocking/summary.json",
            "docs/results/benchmark/softmax_blocking_planners/summary.json",
        ),
        "sb3_incrl.experiments.benchmark:published_ratio_softmax",
    ),
    "benchmark_kappa": ("docs/results/kappa/kappa.json", "benchmarks/bench_kappa.py:table_rows"),
    "minigrid_distshift": ("docs/results/minigrid/minigrid_distshift.json", "benchmarks/bench_minigrid.py:table_rows"),
    "slip_change_sb3_up": (
        "docs/results/slip_change_sb3/slip_change_sb3.json",
        "benchmarks/bench_slip_change_sb3.py:up_rows",
    ),
    "slip_change_sb3_down": (
        "docs/results/slip_change_sb3/slip_change_sb3.json",
        "benchmarks/bench_slip_change_sb3.py:down_rows",
    ),
}

BLOCK = re.compile(r"^<!-- table: (?P<name>[A-Za-z0-9_.-]+) -->\n(?P<body>.*?)^<!-- /table -->$", re.M | re.S)
NUMBER = re.compile(r"^[*~<>+-]*\s*[0-9.]")

Rows = list[list[str]]


def read_rows(path: Path) -> Rows:
    """A CSV's rows (header first); a missing or empty file is an error naming it."""
    if not path.is_file():
        raise FileNotFoundError(f"no results file {path} for the table '{path.stem}'")
    with open(path, newline="", encoding="utf-8") as handle:
        rows = [row for row in csv.reader(handle)]
    if not rows:
        raise ValueError(f"{path} is empty: a table needs at least its header row")
    widths = {len(row) for row in rows}
    if len(widths) != 1:
        raise ValueError(f"{path}: rows of different lengths {sorted(widths)}")
    return rows


def csv_text(rows: Rows) -> str:
    """Rows as CSV text (the one spelling every writer uses: ``\\n`` line ends, minimal quoting)."""
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(rows)
    return buffer.getvalue()


def is_numeric(cell: str) -> bool:
    return bool(NUMBER.match(cell.strip()))


def right_aligned(cells: Sequence[str]) -> bool:
    """Whether a column is numbers: most of its cells that say something ("-" and "" do not) read as one."""
    said = [cell for cell in cells if cell.strip() not in ("", "-")]
    return bool(said) and 2 * sum(map(is_numeric, said)) > len(said)


def markdown_table(rows: Rows) -> str:
    """The Markdown table of rows: header, alignment (right for a column of numbers), body."""
    header, body = rows[0], rows[1:]
    rules = ["---:" if right_aligned([row[j] for row in body]) else "---" for j in range(len(header))]
    cells = ["| " + " | ".join(cell.replace("|", "\\|") for cell in line) + " |\n" for line in (header, *body)]
    return cells[0] + "|" + "|".join(rules) + "|\n" + "".join(cells[1:])


def render_page(text: str, tables: Callable[[str], Rows]) -> str:
    """The page with every table block rewritten from ``tables(name)``'s rows."""

    def block(match: re.Match[str]) -> str:
        name = match["name"]
        return f"<!-- table: {name} -->\n{markdown_table(tables(name))}<!-- /table -->"

    return BLOCK.sub(block, text)


def pages(root: Path) -> list[Path]:
    """The Markdown pages whose tables are published: the README and every page under docs/."""
    found = [root / "README.md"] if (root / "README.md").is_file() else []
    return found + sorted((root / "docs").rglob("*.md"))


def load_function(root: Path, spec: str) -> Callable[[object], Rows]:
    """``package.module:function`` imported, or ``path/to/script.py:function`` loaded from its file."""
    where, name = spec.split(":")
    if not where.endswith(".py"):
        return getattr(importlib.import_module(where), name)
    module_spec = importlib.util.spec_from_file_location(f"_tables_{Path(where).stem}", root / where)
    assert module_spec is not None and module_spec.loader is not None, spec
    module = importlib.util.module_from_spec(module_spec)
    folder = str((root / where).parent)  # as running the script would: its folder first (its sibling imports)
    sys.path.insert(0, folder)
    try:
        module_spec.loader.exec_module(module)
    finally:
        sys.path.remove(folder)
    return getattr(module, name)


def raw_files(raw: str | tuple[str, ...]) -> tuple[str, ...]:
    """The raw results files of a :data:`SOURCES` entry (one, or the tuple a pooled table names)."""
    return (raw,) if isinstance(raw, str) else raw


def read_raw(path: Path) -> object:
    """A raw results file as its function is given it: a raw CSV (e.g. a benchmark's matrix.csv) as its
    rows, a dict per row; JSON as it reads."""
    text = path.read_text(encoding="utf-8")
    return list(csv.DictReader(io.StringIO(text))) if path.suffix == ".csv" else json.loads(text)


def source_rows(root: Path, name: str) -> Rows | None:
    """The rows a table's raw results give (None when one of its raw results files is absent)."""
    raw, spec = SOURCES[name]
    paths = [root / where for where in raw_files(raw)]
    if not all(path.is_file() for path in paths):
        return None
    data = read_raw(paths[0]) if isinstance(raw, str) else [read_raw(path) for path in paths]
    rows = load_function(root, spec)(data)
    return [[str(cell) for cell in row] for row in rows]


def updates(root: Path) -> tuple[dict[Path, str], list[str]]:
    """The files out of date with their new text, and a line saying why for each.

    First the CSVs that differ from their raw results (:data:`SOURCES`), then the page blocks
    that differ from their CSVs as those will be; a CSV that no page shows is reported too
    (delete it, or show it).
    """
    results = root / "docs" / "results"
    new: dict[Path, str] = {}
    why: list[str] = []
    for name in SOURCES:
        rows = source_rows(root, name)
        path = results / f"{name}.csv"
        if rows is not None and (not path.is_file() or path.read_text(encoding="utf-8") != csv_text(rows)):
            new[path] = csv_text(rows)
            why.append(f"{path.relative_to(root)} differs from what {' + '.join(raw_files(SOURCES[name][0]))} gives")

    def tables(name: str) -> Rows:
        path = results / f"{name}.csv"
        return list(csv.reader(io.StringIO(new[path]))) if path in new else read_rows(path)

    for page in pages(root):
        text = page.read_text(encoding="utf-8")
        rendered = render_page(text, tables)
        if rendered != text:
            new[page] = rendered
            stale = [
                old["name"] for old, fresh in zip(BLOCK.finditer(text), BLOCK.finditer(rendered)) if old[0] != fresh[0]
            ]
            why.extend(
                f"{page.relative_to(root)}: table '{name}' differs from docs/results/{name}.csv" for name in stale
            )
    shown = {match["name"] for page in pages(root) for match in BLOCK.finditer(page.read_text(encoding="utf-8"))}
    why.extend(
        f"{path.relative_to(root)} is shown in no page"
        for path in sorted(results.glob("*.csv"))
        if path.stem not in shown
    )
    return new, why


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if any table is out of date")
    parser.add_argument("--root", type=Path, default=ROOT, help="the repository (default: this script's)")
    args = parser.parse_args(argv)
    root = args.root.resolve()
    try:
        new, why = updates(root)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.check:
        for line in why:
            print(line, file=sys.stderr)
        blocks = sum(len(BLOCK.findall(page.read_text(encoding="utf-8"))) for page in pages(root))
        print(f"{blocks} table blocks checked: " + (f"{len(why)} out of date" if why else "all match their results"))
        return 1 if why else 0
    for path, text in new.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
        print(f"rewrote {path.relative_to(root)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
