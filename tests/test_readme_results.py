"""The README's result tables are the result files' tables: what it shows of the method comparison, of the
recipe's seeds and of the swarm across impaired links is what `benchmarks/compare.py`, `scripts/recipe_seeds.py`
and `benchmarks/network_impairment.py` wrote, cell for cell, so that a table copied by hand cannot drift from the
run it reports."""

from __future__ import annotations

import json
from pathlib import Path

from script_util import load_script

ROOT = Path(__file__).resolve().parents[1]
NETWORK = ROOT / "policies/pretrained/acmasac"


def _section(text: str, heading: str) -> str:
    """The lines of a `### heading` section of a markdown page, up to the next heading of any level <= 3."""
    lines = text.splitlines()
    start = lines.index(heading) + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith(("# ", "## ", "### "))), len(lines))
    return "\n".join(lines[start:end])


def _tables(text: str) -> list[list[str]]:
    """Every markdown table of a text, as its lines (header, rule, rows)."""
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            current.append(line.rstrip())
        elif current:
            tables.append(current)
            current = []
    return tables


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _rows(table: list[str]) -> tuple[list[str], list[dict[str, str]]]:
    header = _cells(table[0])
    return header, [dict(zip(header, _cells(line))) for line in table[2:]]


def test_the_readme_helpers_find_tables_and_sections():
    page = "# T\n\n### A\ntext\n| a | b |\n|---|---|\n| 1 | 2 |\n\n| c |\n|---|\n| 3 |\n### B\n| x |\n|---|\n| 9 |\n"
    tables = _tables(_section(page, "### A"))
    assert [t[0] for t in tables] == ["| a | b |", "| c |"]
    assert _rows(tables[0]) == (["a", "b"], [{"a": "1", "b": "2"}])


def test_the_readme_comparison_tables_are_the_compare_files_tables():
    readme = _section((ROOT / "README.md").read_text(), "### The method comparison")
    shown = _tables(readme)
    written = "\n".join(line.rstrip() for line in (ROOT / "results/compare/table/compare.md").read_text().splitlines())
    assert len(shown) >= 2, "the README's comparison section shows no tables"
    written_lines = set(written.splitlines())
    for table in shown:
        missing = [line for line in table if line not in written_lines]
        assert "\n".join(table) in written, (f"README table {table[0]!r} is not in results/compare/table/compare.md as it is; "
                                             f"first row not there: {missing[:1]}")


def test_the_readme_recipe_table_is_the_recipe_file_row_for_row():
    readme = _tables(_section((ROOT / "README.md").read_text(), "### The recipe, three seeds"))
    written = _tables((ROOT / "results/recipe/recipe_seeds.md").read_text())
    assert len(readme) == 1 and len(written) == 1
    shown_header, shown = _rows(readme[0])
    file_header, rows = _rows(written[0])
    by_run = {row["run"]: row for row in rows}
    assert [row["run"] for row in shown] == [row["run"] for row in rows]
    # The README writes the wall time with its unit ("18 min") where the file's header carries it ("wall (min)").
    columns = {name: name for name in shown_header if name in file_header}
    columns["wall"] = "wall (min)"
    assert len(columns) >= 9, f"the README's recipe table shares only {sorted(columns)} with the file"
    for row in shown:
        for readme_name, file_name in columns.items():
            value = row[readme_name].removesuffix(" min") if readme_name == "wall" else row[readme_name]
            expected = by_run[row["run"]][file_name]
            assert value == expected, f"run {row['run']}, {readme_name}: README {row[readme_name]!r}, file {expected!r}"


def test_the_network_table_file_is_rendered_from_the_network_json():
    bench = load_script("benchmarks/network_impairment.py")
    doc = json.loads((NETWORK / "network_impairment.json").read_text())
    rendered = bench.markdown_table(doc)
    assert (NETWORK / "network_impairment.md").read_text() == rendered, (
        "network_impairment.md is not what the JSON renders to: run benchmarks/network_impairment.py --render")
    rows = _rows(_tables(rendered)[0])[1]
    assert len(rows) == len(doc["conditions"])
    # one cell recomputed here from the JSON, so that the renderer cannot agree with itself by accident
    headline = next(c for c in doc["conditions"] if c["loss"] == 0.2 and c["delay_ms"] == 50.0)
    row = next(r for r in rows if r["loss per link"] == "20%" and r["one-way delay"] == "50 ms")
    assert row["SITL FKR"] == f"{headline['fkr']:.3f}"
    assert row["vehicle collisions"] == f"{headline['collisions_by_cause'].get('vehicle_collision', 0)} / {headline['episodes']}"


def test_the_network_renderer_marks_episodes_that_never_started_and_missing_figures():
    bench = load_script("benchmarks/network_impairment.py")
    cond = {"loss": 0.5, "delay_ms": 200.0, "episodes": 2, "errors": [{"episode": 1}], "sr": 0.5, "fkr": None,
            "collisions_by_cause": {}, "min_separation": {"min": None},
            "failsafes": {"leader_lost": 3, "masked_teammate_ticks": 0, "policy_ticks": 0}, "cpu_starved_episodes": 0}
    (row,) = _rows(_tables(bench.markdown_table({"conditions": [cond], "sim": []}))[0])[1]
    assert row["SITL SR"] == "0.50 (1 never started)"
    assert row["SITL FKR"] == "n/a" and row["closest approach"] == "n/a" and row["teammate-ticks masked"] == "n/a"
    assert row["CPU-starved episodes"] == "0 / 3" and row["sim SR at p, mask / hold"] == "n/a"


def test_the_readme_network_table_is_the_network_file_as_it_is():
    readme = _tables(_section((ROOT / "README.md").read_text(), "### A swarm across hosts (lossy, delayed links)"))
    written = _tables((NETWORK / "network_impairment.md").read_text())
    assert len(readme) == 1 and len(written) == 1
    assert readme[0] == written[0], "the README's network table is not policies/pretrained/acmasac/network_impairment.md"
