"""The documentation points only at files the project has (its own architecture page, never a
design document outside the repository)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", ROOT / "RESULTS.md", *sorted((ROOT / "docs").glob("*.md"))]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_pages_link_only_to_files_in_the_repository(page):
    text = page.read_text()
    assert "DESIGN.md" not in text and "../shared" not in text
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:|#", target):           # a web address or an anchor
            continue
        path = (page.parent / target.split("#")[0]).resolve()
        assert path.is_relative_to(ROOT) and path.exists(), f"{page.name}: {target}"
    for named in re.findall(r"`(docs/[\w./-]+\.md)`", text):
        assert (ROOT / named).exists(), f"{page.name}: {named}"


def test_the_architecture_page_is_linked_from_the_readme():
    assert (ROOT / "docs" / "architecture.md").exists()
    assert "docs/architecture.md" in (ROOT / "README.md").read_text()


STUDY_TABLES = sorted((ROOT / "benchmarks" / "results" / "studies").glob("*/*.md"))


@pytest.mark.parametrize("table", STUDY_TABLES,
                         ids=lambda p: f"{p.parent.name}/{p.name}")
def test_results_carry_each_study_table_as_the_study_wrote_it(table):
    """RESULTS.md says every table is the markdown file a study wrote: each copied study
    table's rows appear in it verbatim, as one block (a table edited by hand, or a study rerun
    without its table pasted again, fails here)."""
    rows = "\n".join(line for line in table.read_text().splitlines() if line.startswith("|"))
    assert rows, f"{table} holds no table"
    assert rows in (ROOT / "RESULTS.md").read_text(), \
        f"RESULTS.md lacks the table of {table.relative_to(ROOT)}"


README_TRAIN_ROWS = {"trained (mean action)": "trained", "trained (sampled)": "trained_sampled",
                     "max_mtd (always full amplitude)": "max_mtd", "random": "random",
                     "eta_rule (scripted)": "eta_rule", "zero (no MTD)": "zero"}
README_TRAIN_COLUMNS = ("mean_reward", "stealthy_burst_recall", "sparse_burst_recall",
                        "mean_fpr")


def test_the_readme_training_table_is_bench_train_json_rounded_once():
    """The README's trained-against-scripted table holds ``bench_train.json``'s mean ± std
    rounded once to three decimals (a hand-copied or twice-rounded figure fails here)."""
    import json
    summary = json.loads((ROOT / "benchmarks" / "results" / "bench_train.json").read_text())
    summary = summary["ieee30"]["summary"]
    seen = set()
    for line in (ROOT / "README.md").read_text().splitlines():
        cells = [c.strip().strip("*") for c in line.strip().strip("|").split("|")]
        if len(cells) != 5 or cells[0] not in README_TRAIN_ROWS:
            continue
        key = README_TRAIN_ROWS[cells[0]]
        seen.add(key)
        for cell, column in zip(cells[1:], README_TRAIN_COLUMNS):
            fig = summary[key][column]
            assert cell == f"{fig['mean']:.3f} ± {fig['std']:.3f}", (key, column, cell)
    assert seen == set(README_TRAIN_ROWS.values())


def test_the_readme_ablation_table_and_text_are_evaluate_ablations_json():
    """The ablation table's paired differences against max_mtd and every figure of the text
    below it are those of ``evaluate_ablations.json`` (rounded once), and its deployed row is
    the same evaluation as ``bench_train.json``'s (the same runs, bit for bit)."""
    import json
    data = json.loads((ROOT / "benchmarks" / "results" / "evaluate_ablations.json").read_text())
    evals = [r["evaluation"]["policies"] for r in sorted(data["runs"], key=lambda r: r["seed"])]
    bench = json.loads((ROOT / "benchmarks" / "results" / "bench_train.json").read_text())
    assert np.mean([e["trained"]["mean_reward"] for e in evals]) == pytest.approx(
        bench["ieee30"]["summary"]["trained"]["mean_reward"]["mean"], abs=1e-12)
    readme = (ROOT / "README.md").read_text()
    seen = set()
    for line in readme.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 4 or not cells[0].endswith("`)") or "`trained" not in cells[0]:
            continue
        key = cells[0].rsplit("`", 2)[1]
        seen.add(key)
        dr = [e[key]["mean_reward"] - e["max_mtd"]["mean_reward"] for e in evals]
        dc = [e[key]["stealthy_burst_recall"] - e["max_mtd"]["stealthy_burst_recall"]
              for e in evals]
        assert cells[1] == ", ".join(f"{x:+.3f}" for x in dr) + f" (mean {np.mean(dr):+.3f})"
        assert cells[2] == ", ".join(f"{x:+.3f}" for x in dc)
        share = np.mean([e[key]["islanded_fraction"] for e in evals])
        assert cells[3] == f"{100 * share:.1f} %"
    assert seen == {"trained", "trained_full_mtd", "trained_no_island", "trained_mtd_only"}
    # the text below the table, whitespace-normalised
    start = readme.index("Two things hold it level.")
    text = " ".join(readme[start:readme.index("\n\n", start)].split())

    def f(name: str, key: str) -> np.ndarray:
        return np.array([e[name][key] for e in evals], float)

    def seq(xs, fmt: str) -> str:
        xs = [format(x, fmt) for x in xs]
        return ", ".join(xs[:-1]) + " and " + xs[-1]

    gain = f("trained_full_mtd", "mean_reward") - f("trained", "mean_reward")
    island = f("trained", "mean_reward") - f("trained_no_island", "mean_reward")
    levers = f("trained_mtd_only", "mean_reward") - f("trained_no_island", "mean_reward")
    recall = f("trained_full_mtd", "stealthy_burst_recall") - f("trained",
                                                                  "stealthy_burst_recall")
    no_island = f("trained_no_island", "mean_reward") - f("max_mtd", "mean_reward")
    counts = {k: seq(f("trained", k).astype(int), "d") for k in (
        "stealthy_bursts_missed", "stealthy_bursts", "stealthy_bursts_missed_islanded")}
    max_missed = seq(f("max_mtd", "stealthy_bursts_missed").astype(int), "d")
    not_islanded = (f("trained", "stealthy_bursts_missed")
                    - f("trained", "stealthy_bursts_missed_islanded")).astype(int)
    outside = seq(not_islanded, "d")
    assert (not_islanded == f("max_mtd", "stealthy_bursts_missed")).all()
    for phrase in (f"a mean amplitude of {f('trained', 'mtd_effort').mean():.3f}",
                   f"gains {gain.mean():.3f} a step ({seq(gain, '+.3f')}: every seed)",
                   f"and {recall.mean():.3f} of stealthy burst recall",
                   f"never islanding gains {seq(island, '+.3f')} a step",
                   f"(mean {no_island.mean():+.3f})",
                   f"cost {levers.mean():.3f} a step ({seq(levers, '.3f')}",
                   f"of the {counts['stealthy_bursts_missed']} stealthy bursts",
                   f"(of {counts['stealthy_bursts']};",
                   f"max_mtd misses {max_missed})",
                   f"{counts['stealthy_bursts_missed_islanded']} are bursts during which",
                   f"outside islanding it misses {outside}, exactly as many as max_mtd"):
        assert phrase in text, phrase
    assert (gain > 0).all() and (island > 0).all() and (no_island < 0).all()
    assert (f("trained_no_island", "stealthy_burst_recall")
            == f("max_mtd", "stealthy_burst_recall")).all()
