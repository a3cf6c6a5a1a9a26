"""Case data: the :class:`Case` model, MATPOWER file I/O and the bundled IEEE cases.

``load_case("case30")`` gives a bundled case; ``load_case("path/to/file.m")`` reads any MATPOWER
(or PGLib-OPF) file.
"""

from __future__ import annotations

from pathlib import Path

from gridopt.cases.case import Case
from gridopt.cases.matpower import read_matpower, write_matpower
from gridopt.errors import CaseFormatError

DATA_DIR = Path(__file__).parent / "data"
BUNDLED = ("case30", "case118")


def bundled_path(name: str) -> Path:
    """Path of a bundled case file (``case30`` or ``case118``)."""
    if name not in BUNDLED:
        raise CaseFormatError(f"'{name}' is not a bundled case; bundled: {', '.join(BUNDLED)}")
    return DATA_DIR / f"{name}.m"


def load_case(name_or_path: str | Path) -> Case:
    """A bundled case by name (``case30``, ``case118``) or any MATPOWER ``.m`` file by path."""
    text = str(name_or_path)
    if text in BUNDLED:
        case = read_matpower(bundled_path(text))
        case.source = f"{text} (bundled)"       # messages name the case, not the install path
        return case
    path = Path(text)
    if not path.exists():
        hint = f"; bundled cases: {', '.join(BUNDLED)}" if path.suffix != ".m" else ""
        raise CaseFormatError(f"no such case file{hint}", path=text)
    return read_matpower(path)


__all__ = ["BUNDLED", "Case", "bundled_path", "load_case", "read_matpower", "write_matpower"]
