"""Read and write MATPOWER case files (``.m``, case format version 2).

The reader understands what MATPOWER and PGLib-OPF files contain: a ``function mpc = name``
header (anywhere, after comments), ``mpc.field = value;`` assignments of numbers, strings,
matrices (rows split by ``;`` or newlines, entries by blanks or commas, ``...`` continuations,
``Inf``/``NaN``) and cell arrays (``mpc.bus_name = {...}``), ``%`` comments everywhere. It does
not evaluate MATLAB code: anything else is a :class:`~gridopt.errors.CaseFormatError` naming the
line and the field.

The writer prints every number with Python's shortest round-trip ``repr``, so
``read(write(case))`` gives back the very same floats.
"""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gridopt.cases.case import BRANCH_FIELDS, BUS_FIELDS, GEN_FIELDS, Case
from gridopt.errors import CaseFormatError

_ASSIGN = re.compile(r"^\s*([A-Za-z]\w*)\.([A-Za-z]\w*)\s*=\s*(.*)$")
_FUNCTION = re.compile(r"^\s*function\s+(?:\[?\s*([A-Za-z]\w*)\s*\]?\s*=\s*)?([A-Za-z]\w*)")
# ASCII digits only: Python's float() and \d also take other scripts' digits ('\u0663' is 3)
_NUMBER = re.compile(r"^[+-]?(([0-9]+\.?[0-9]*|\.[0-9]+)([eEdD][+-]?[0-9]+)?|inf|nan)$",
                     re.IGNORECASE | re.ASCII)


@dataclass
class _Matrix:
    rows: list[list[float]] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)
    transposed: bool = False


def _strip_comment(text: str) -> str:
    """Drop a ``%`` comment, leaving ``%`` inside single-quoted strings alone."""
    pct = text.find("%")
    if pct < 0:
        return text
    quote = text.find("'")
    if quote < 0 or quote > pct:
        return text[:pct]
    in_str = False
    for i, ch in enumerate(text):
        if ch == "'":
            # a quote after an identifier or closing bracket is MATLAB's transpose, not a string
            if not in_str and i > 0 and (text[i - 1].isalnum() or text[i - 1] in ")]}_."):
                continue
            in_str = not in_str
        elif ch == "%" and not in_str:
            return text[:i]
    return text


def _parse_numbers(tokens: list[str], *, path: str | None, line: int,
                   fieldname: str) -> list[float]:
    """Fast path: Python's float() for plain tokens; the strict checker names a bad one."""
    try:
        if not any("_" in t or not t.isascii() for t in tokens):
            return [float(t) for t in tokens]
    except ValueError:
        pass
    return [_parse_number(t, path=path, line=line, fieldname=fieldname) for t in tokens]


def _parse_number(token: str, *, path: str | None, line: int, fieldname: str) -> float:
    if not _NUMBER.match(token):
        raise CaseFormatError(f"'{token}' is not a number (the reader does not evaluate "
                              "MATLAB expressions)", path=path, line=line, field=fieldname)
    return float(token.replace("d", "e").replace("D", "e"))


def read_matpower(source: str | Path, *, text: str | None = None) -> Case:
    """Parse a MATPOWER case file into a :class:`Case`.

    ``source`` is the path (also used in error messages); pass ``text`` to parse a string
    instead of reading the file. A UTF-8 byte-order mark is skipped; numbers must be written
    with ASCII digits (as MATLAB reads them).
    """
    path = str(source)
    if text is None:
        try:
            text = Path(source).read_text(encoding="utf-8-sig", errors="replace")
        except OSError as exc:
            raise CaseFormatError(f"cannot read the file: {exc.strerror}", path=path) from None
    text = text.removeprefix("\ufeff")
    struct, name = None, Path(path).stem
    scalars: dict[str, tuple[object, int]] = {}
    matrices: dict[str, _Matrix] = {}
    cells: dict[str, list[str]] = {}

    lines = text.splitlines()
    i = 0
    while i < len(lines):
        lineno = i + 1
        code = _strip_comment(lines[i]).strip()
        i += 1
        if not code:
            continue
        fm = _FUNCTION.match(code)
        if fm:
            if fm.group(1) is None:
                raise CaseFormatError("the function returns no struct: this looks like a "
                                      "version 1 case file, which is not supported",
                                      path=path, line=lineno, field="function")
            struct, name = fm.group(1), fm.group(2)
            continue
        am = _ASSIGN.match(code)
        if not am:
            if code in ("end", "return"):
                continue
            raise CaseFormatError(f"cannot read '{code[:60]}': only 'mpc.<field> = value;' "
                                  "assignments are understood (MATLAB code is not run)",
                                  path=path, line=lineno)
        var, fname, rhs = am.groups()
        if struct is not None and var != struct:
            raise CaseFormatError(f"assignment to '{var}', but the function returns '{struct}'",
                                  path=path, line=lineno, field=f"{var}.{fname}")
        struct = struct or var
        label = f"mpc.{fname}"
        rhs = rhs.strip()
        if rhs.startswith("["):
            i = _read_matrix(lines, i, lineno, rhs[1:], matrices.setdefault(fname, _Matrix()),
                             path, label)
        elif rhs.startswith("{"):
            i = _read_cell(lines, i, lineno, rhs[1:], cells.setdefault(fname, []), path, label)
        else:
            value = rhs.rstrip(";").strip()
            if value.startswith("'") and value.endswith("'") and len(value) >= 2:
                scalars[fname] = (value[1:-1], lineno)
            else:
                scalars[fname] = (_parse_number(value, path=path, line=lineno, fieldname=label),
                                  lineno)
    return _assemble(path, name, scalars, matrices, cells)


def _read_matrix(lines: list[str], i: int, start: int, rest: str, mat: _Matrix,
                 path: str, label: str) -> int:
    """Read matrix rows from ``rest`` and following lines up to ``]``; return the next line."""
    lineno, current, continued = start, [], False
    while True:
        text = _strip_comment(rest)
        if lineno != start and _ASSIGN.match(text):
            raise CaseFormatError(f"the matrix opened on line {start} is never closed with ']' "
                                  f"(line {lineno} starts a new assignment)", path=path,
                                  line=start, field=label)
        closing = text.find("]")
        body = text if closing < 0 else text[:closing]
        if "..." in body:
            body, continued = body.split("...", 1)[0], True
        else:
            continued = False
        segments = body.split(";")
        for k, seg in enumerate(segments):
            toks = seg.replace(",", " ").split()
            if toks:
                current.extend(_parse_numbers(toks, path=path, line=lineno, fieldname=label))
            row_ends = k < len(segments) - 1 or (not continued)
            if row_ends and current:
                if mat.rows and len(current) != len(mat.rows[0]):
                    raise CaseFormatError(
                        f"row {len(mat.rows) + 1} has {len(current)} entries, row 1 has "
                        f"{len(mat.rows[0])}: a matrix must be rectangular",
                        path=path, line=lineno, field=label)
                mat.rows.append(current)
                mat.lines.append(lineno)
                current = []
        if closing >= 0:
            tail = text[closing + 1:].strip()
            if tail.startswith("'"):
                mat.transposed, tail = True, tail[1:].strip()
            tail = tail.lstrip(";").strip()
            if tail:
                raise CaseFormatError(f"unexpected '{tail}' after ']'", path=path,
                                      line=lineno, field=label)
            return i
        if i >= len(lines):
            raise CaseFormatError(f"the matrix opened on line {start} is never closed with ']'",
                                  path=path, line=start, field=label)
        rest, lineno = lines[i], i + 1
        i += 1


def _read_cell(lines: list[str], i: int, start: int, rest: str, out: list[str],
               path: str, label: str) -> int:
    """Read the strings of a cell array up to ``}``; non-string entries are kept as text."""
    while True:
        text = _strip_comment(rest)
        closing = text.find("}")
        body = text if closing < 0 else text[:closing]
        out.extend(m.group(1) for m in re.finditer(r"'((?:[^']|'')*)'", body))
        if closing >= 0:
            return i
        if i >= len(lines):
            raise CaseFormatError(f"the cell array opened on line {start} is never closed with "
                                  "'}'", path=path, line=start, field=label)
        rest = lines[i]
        i += 1


def _to_array(mat: _Matrix) -> np.ndarray:
    arr = np.array(mat.rows, dtype=float)
    return arr.T.copy() if mat.transposed else arr


def _assemble(path: str, name: str, scalars: dict, matrices: dict[str, _Matrix],
              cells: dict[str, list[str]]) -> Case:
    version, vline = scalars.get("version", ("2", None))
    if str(version).strip() != "2":
        raise CaseFormatError(f"case format version '{version}' is not supported (only 2)",
                              path=path, line=vline, field="mpc.version")
    if "baseMVA" not in scalars:
        raise CaseFormatError("missing 'mpc.baseMVA = ...;'", path=path, field="mpc.baseMVA")
    base_mva, bline = scalars["baseMVA"]
    if not isinstance(base_mva, float):
        raise CaseFormatError("baseMVA must be a number", path=path, line=bline,
                              field="mpc.baseMVA")
    arrays = {}
    for key, ncols in (("bus", len(BUS_FIELDS)), ("gen", 10), ("branch", 11)):
        if key not in matrices or not matrices[key].rows:
            if key == "gen" and key in matrices:
                arrays[key] = np.zeros((0, len(GEN_FIELDS)))
                continue
            raise CaseFormatError(f"missing or empty 'mpc.{key} = [...];'", path=path,
                                  field=f"mpc.{key}")
        arr = _to_array(matrices[key])
        if arr.shape[1] < ncols:
            names = {"bus": BUS_FIELDS, "gen": GEN_FIELDS, "branch": BRANCH_FIELDS}[key]
            raise CaseFormatError(f"rows have {arr.shape[1]} columns; MATPOWER needs at least "
                                  f"{ncols} ({' '.join(names[:ncols])})", path=path,
                                  line=matrices[key].lines[0], field=f"mpc.{key}")
        arrays[key] = arr
    gencost = None
    if "gencost" in matrices and matrices["gencost"].rows:
        gencost = _to_array(matrices["gencost"])
    names = cells.get("bus_name")
    if names is not None and len(names) != arrays["bus"].shape[0]:
        names = None
    for ignored in ("dcline", "dclinecost"):
        if ignored in matrices and matrices[ignored].rows:
            warnings.warn(f"{path}: mpc.{ignored} is not modelled; its DC lines are ignored",
                          stacklevel=3)
    line_map = {k: list(m.lines) for k, m in matrices.items()}
    return Case(name=name, base_mva=float(base_mva), bus=arrays["bus"], gen=arrays["gen"],
                branch=arrays["branch"], gencost=gencost, bus_names=names, source=path,
                lines=line_map)


# ---------------------------------------------------------------------------- writing
def _fmt(x: float) -> str:
    if math.isinf(x):
        return "Inf" if x > 0 else "-Inf"
    if math.isnan(x):
        return "NaN"
    if x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return repr(float(x))


def _matrix_text(name: str, arr: np.ndarray, header: tuple[str, ...] | None) -> str:
    out = []
    if header:
        out.append("%\t" + "\t".join(header))
    out.append(f"mpc.{name} = [")
    out.extend("\t" + "\t".join(_fmt(v) for v in row) + ";" for row in arr)
    out.append("];")
    return "\n".join(out)


def write_matpower(case: Case, path: str | Path, *, comment: str | None = None) -> None:
    """Write ``case`` as a MATPOWER version 2 file whose numbers read back exactly."""
    Path(path).write_text(matpower_text(case, comment=comment), encoding="utf-8")


def matpower_text(case: Case, *, comment: str | None = None) -> str:
    """The text :func:`write_matpower` writes: a MATPOWER version 2 file of ``case``.

    The arrays are written as they are, without validation, so a test can write a case it
    has broken on purpose and read it back through :func:`read_matpower`.
    """
    name = re.sub(r"\W", "_", case.name) or "case"
    if not name[0].isalpha():
        name = "case_" + name
    parts = [f"function mpc = {name}"]
    if comment:
        parts.extend("%" + (" " + ln if ln else "") for ln in comment.splitlines())
    parts += ["", "%% MATPOWER Case Format : Version 2", "mpc.version = '2';", "",
              "%% system MVA base", f"mpc.baseMVA = {_fmt(case.base_mva)};", "",
              "%% bus data", _matrix_text("bus", case.bus, BUS_FIELDS), "",
              "%% generator data", _matrix_text("gen", case.gen, GEN_FIELDS), "",
              "%% branch data", _matrix_text("branch", case.branch, BRANCH_FIELDS)]
    if case.gencost is not None:
        parts += ["", "%% generator cost data", _matrix_text("gencost", case.gencost, None)]
    if case.bus_names is not None:
        quoted = "\n".join("\t'" + n.replace("'", "''") + "';" for n in case.bus_names)
        parts += ["", "%% bus names", "mpc.bus_name = {", quoted, "};"]
    return "\n".join(parts) + "\n"
