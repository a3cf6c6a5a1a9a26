"""Tables of a study: mean +- std over seeds, written as CSV and markdown side by side."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np


class SeedStat(tuple):
    """A ``(mean, std)`` pair over seeds that keeps the values it was taken over in
    ``samples`` (one per seed, None or NaN where a seed had none), so that a study's
    ``result.json`` can carry each seed's figure beside the pair."""

    samples: tuple


def mean_std(values) -> SeedStat:
    """Mean and (population) standard deviation over seeds, NaN-aware; (nan, nan) if empty."""
    raw = list(values)
    v = np.asarray([x for x in raw if x is not None], float)
    v = v[np.isfinite(v)]
    out = SeedStat((float("nan"), float("nan")) if v.size == 0
                   else (float(v.mean()), float(v.std())))
    out.samples = tuple(None if x is None else float(x) for x in raw)
    return out


def seed_samples(tree):
    """The per-seed values behind every :func:`mean_std` pair in a nested result, as a tree
    of the same keys (branches without such pairs left out); None if there are none."""
    if isinstance(tree, SeedStat):
        return list(tree.samples)
    if isinstance(tree, dict):
        out = {str(k): s for k, v in tree.items() if (s := seed_samples(v)) is not None}
        return out or None
    return None


def fmt(value, digits: int = 3) -> str:
    """A cell: ``m ± s`` for a (mean, std) pair, a number, or the text as given."""
    if isinstance(value, tuple):
        m, s = value
        if not math.isfinite(m):
            return "n/a"
        return f"{m:.{digits}f} ± {s:.{digits}f}"
    if isinstance(value, float):
        return "n/a" if not math.isfinite(value) else f"{value:.{digits}f}"
    if value is None:
        return "—"
    return str(value)


class Table:
    """Rows of cells under a header; :meth:`write` gives ``name.csv`` and ``name.md``."""

    def __init__(self, title: str, header: list[str], digits: int = 3) -> None:
        self.title = title
        self.header = header
        self.rows: list[list] = []
        self.digits = digits

    def add(self, *cells) -> None:
        if len(cells) != len(self.header):
            raise ValueError(f"a row of {len(cells)} cells under {len(self.header)} columns")
        self.rows.append(list(cells))

    def markdown(self) -> str:
        lines = [f"**{self.title}**", "", "| " + " | ".join(self.header) + " |",
                 "|" + "---|" * len(self.header)]
        for r in self.rows:
            lines.append("| " + " | ".join(fmt(c, self.digits) for c in r) + " |")
        return "\n".join(lines) + "\n"

    def write(self, folder: Path, name: str) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / f"{name}.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            head = []
            for h in self.header:
                head += [h] if h == self.header[0] else [f"{h} mean", f"{h} std"]
            w.writerow(head)
            for r in self.rows:
                out = []
                for i, c in enumerate(r):
                    if i == 0:
                        out.append(c)
                    elif isinstance(c, tuple):
                        out += [c[0], c[1]]
                    else:
                        out += [c, ""]
                w.writerow(out)
        (folder / f"{name}.md").write_text(self.markdown())
