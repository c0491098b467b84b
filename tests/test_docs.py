"""The docs describe the project as it is, and the pages that quote the study agree with the report's output.

- No file of the docs tree, the README or the changelog mentions a work session or cites a tracker issue:
  the history lives in git and in the changelog's releases.
- No page heading is dated (the changelog's releases aside): a page says what is true now.
- The algorithm pages take the study's numbers from the files the report writes (they include them), and
  those files are what the report writes from the committed runs today.
"""

import csv
import itertools
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RESULTS = DOCS / "results"

WORK_PROCESS = [
    (re.compile(r"\bsessions?\b", re.IGNORECASE), "a work session"),
    (re.compile(r"\bissues?\s*#?\d+", re.IGNORECASE), "a tracker issue"),
    (re.compile(r"(?<![\w&/])#\d+\b"), "a tracker issue"),
]
DATED_HEADING = re.compile(r"^#{1,6} .*\b20\d\d-\d\d-\d\d\b", re.MULTILINE)
BINARY = {".png", ".npz", ".zip", ".pt", ".pkl", ".jpg", ".svg"}


def prose_files() -> list[Path]:
    """The docs tree's text files (not the raw run data of a study's ``runs/``), the README and the changelog."""
    files = [ROOT / "README.md", ROOT / "CHANGELOG.md"]
    for path in sorted(DOCS.rglob("*")):
        inside_runs = RESULTS in path.parents and "runs" in path.relative_to(RESULTS).parts
        if path.is_file() and path.suffix not in BINARY and not inside_runs and "_build" not in path.parts:
            files.append(path)
    return files


def name(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


@pytest.mark.parametrize("path", prose_files(), ids=name)
def test_no_page_mentions_a_work_session_or_a_tracker_issue(path):
    text = path.read_text()
    found = [f"{what}: {match.group(0)!r}" for pattern, what in WORK_PROCESS for match in pattern.finditer(text)]
    if path.name != "CHANGELOG.md":  # a release's heading carries its date
        found += [f"a dated heading: {match.group(0)!r}" for match in DATED_HEADING.finditer(text)]
    assert not found, f"{name(path)} describes the work process, not the project: {'; '.join(found[:5])}"


def test_the_index_lists_pages_not_their_headings():
    """Every table of contents on the landing page stops at the page titles (``:maxdepth: 1``)."""
    index = (DOCS / "index.md").read_text()
    depths = re.findall(r":maxdepth: (\d+)", index)
    assert depths and set(depths) == {"1"}, depths


MODULE_PAGES = [DOCS / "modules" / "ersac.md", DOCS / "modules" / "emac.md"]
INCLUDE = re.compile(r"```\{(include|image)\} (\S+)")


def included(page: Path) -> list[Path]:
    return [(page.parent / target).resolve() for _, target in INCLUDE.findall(page.read_text())]


def without_code_and_directives(text: str) -> str:
    return re.sub(r"```.*?```", "", text, flags=re.DOTALL)


@pytest.mark.parametrize("page", MODULE_PAGES, ids=name)
def test_an_algorithm_page_shows_the_results_pages_table_and_writes_no_number_of_its_own(page):
    results_page = set(included(DOCS / "results.md"))
    table = (RESULTS / "table_final.md").resolve()
    from_results = [path for path in included(page) if RESULTS in path.parents]
    assert table in from_results and table in results_page
    for path in from_results:
        assert path.is_file() and path.parent == RESULTS, f"{name(page)} shows {path}, not a file the report writes"
        assert path in results_page, f"{name(page)} shows {path.name}, which the results page does not"
    # a mean ± std written by hand could disagree with the report; the page's numbers come from its includes
    text = without_code_and_directives(page.read_text())
    assert not re.findall(r"-?\d[\d.]*\s*±\s*\d", text), f"{name(page)} writes results by hand"


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def test_the_results_pages_aggregates_are_the_reports():
    """Each ``0.52 [0.36, 0.68]`` the results page writes is an IQM or a probability of improvement with its
    interval in ``aggregate.csv`` or ``improvement.csv``, at two decimals."""
    rows = read_csv(RESULTS / "aggregate.csv") + read_csv(RESULTS / "improvement.csv")
    known = {
        tuple(f"{float(row[key]):.2f}" for key in (centre, "ci_low", "ci_high"))
        for row in rows
        for centre in ("iqm", "probability")
        if centre in row
    }
    text = without_code_and_directives((DOCS / "results.md").read_text())
    quoted = re.findall(r"(\d\.\d\d) \[(\d\.\d\d), (\d\.\d\d)\]", text)
    assert quoted, "the results page quotes no aggregate"
    assert set(quoted) <= known, set(quoted) - known


def test_the_committed_tables_are_what_the_report_writes_from_the_committed_runs():
    pytest.importorskip("matplotlib")
    from sb3_ersac.study import report

    runs = report.load_study(RESULTS / "study")
    present = {run.variant for run in runs}
    variants = [variant for variant in report.MAIN_VARIANTS if variant in present]
    rows = report.table_rows([run for run in runs if run.variant in variants], variants)
    assert (RESULTS / "table_final.md").read_text() == report.format_table(rows, variants, "final_")
    assert (RESULTS / "table.md").read_text() == report.format_table(rows, variants)
    assert (RESULTS / "table_curve_mean.md").read_text() == report.format_table(rows, variants, "curve_")


def test_the_committed_validation_table_is_what_compare_writes_from_the_committed_runs():
    from sb3_ersac.study import report

    rows = report.comparison_rows(report.load_study(RESULTS / "validation"), report.load_study(RESULTS / "study"), "ersac")
    assert (RESULTS / "validation" / "comparison.md").read_text() == report.format_comparison(rows)
    assert "results/validation/comparison.md" in (DOCS / "results.md").read_text()


def tuned_blocks() -> dict[str, dict]:
    """The task blocks of ``ersac.yml`` that sit under a ``# tuned:`` comment, merged with the shared block."""
    import yaml
    from tuned_tasks import tuned_ersac_tasks

    from sb3_ersac.zoo import hyperparams_path

    config = yaml.safe_load(hyperparams_path("ersac").read_text())
    return {task: config[task] for task in sorted(tuned_ersac_tasks())}


def rounds_to(text: str, value: float) -> bool:
    """``text`` is ``value`` written to the decimals it shows."""
    decimals = len(text.split(".")[1]) if "." in text else 0
    return abs(float(text) - value) <= 0.5 * 10**-decimals + 1e-12


def setting_errors(task: str, block: dict, text: str) -> list[str]:
    """What ``text``, one doc row's wording of a tuned block, gets wrong about ``block``."""
    errors = []
    found = re.search(r"\beta (\d[\d.]*\d|\d)", text)
    if not found or not rounds_to(found[1], float(block["eta"])):
        errors.append(f"eta is {block['eta']}")
    for word, key in [("K", "n_neighbors"), ("key", "key_dim"), ("d", "trajectory_length"), ("features", "past_features_dim")]:
        found = re.search(rf"\b{word} (\d+)\b", text)
        if not found or int(found[1]) != int(block[key]):
            errors.append(f"{word} is {block[key]}")
    horizon = block["return_horizon"]
    wording = "full-episode returns" if horizon == "episode" else f"{horizon}-step returns"
    if wording not in text:
        errors.append(f"the returns are {wording!r}")
    weighting = block["neighbor_weighting"]
    if weighting == "softmin":
        temperature = re.search(r"temperature=([\d.e+-]+)", block.get("replay_buffer_kwargs", ""))
        written = re.search(r"softmin at temperature (\d[\d.]*)", text)
        if temperature and not (written and rounds_to(written[1], float(temperature[1]))):
            errors.append(f"softmin's temperature is {temperature[1]}")
        if "softmin" not in text:
            errors.append("the weights are softmin")
    elif f"{'inverse-distance' if weighting == 'inverse' else weighting} weights" not in text:
        errors.append(f"the weights are {weighting}")
    return [f"{task}: {error}" for error in errors]


def table_cells(line: str) -> list[str]:
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def table_column(page: Path, heading: str) -> dict[str, str]:
    """The markdown table of ``page`` that has a column ``heading``: each row's first cell and that column's."""
    lines = page.read_text().splitlines()
    for start, line in enumerate(lines):
        if line.startswith("|") and heading in table_cells(line):
            column = table_cells(line).index(heading)
            body = itertools.takewhile(lambda row: row.startswith("|"), lines[start + 2 :])  # past the |---| line
            return {cells[0]: cells[column] for cells in map(table_cells, body)}
    raise AssertionError(f"{name(page)} has no table with a column {heading!r}")


@pytest.mark.parametrize(
    "page, heading, prefix",
    [("results.md", "best settings", ""), ("rl-zoo3.md", "ERSAC `eta`", "eta ")],
    ids=["results-tuning-table", "rl-zoo3-task-table"],
)
def test_the_tables_that_restate_the_tuned_blocks_say_what_ersac_yml_holds(page, heading, prefix):
    """docs/results.md's tuning table and docs/rl-zoo3.md's task table write each tuned block out by hand."""
    rows = table_column(DOCS / page, heading)
    errors = []
    for task, block in tuned_blocks().items():
        if task not in rows:
            errors.append(f"{task}: no row")
        else:
            errors += setting_errors(task, block, prefix + rows[task])
    assert not errors, f"docs/{page} disagrees with ersac.yml: {'; '.join(errors)}"
