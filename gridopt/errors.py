"""Typed errors of the grid core.

Every error carries a message a user can act on: which file line and field, which constraint
family, which branch. Callers catch :class:`GridoptError` to handle any of them.
"""

from __future__ import annotations


class GridoptError(Exception):
    """Base class of every error raised by :mod:`gridopt`."""


class CaseFormatError(GridoptError, ValueError):
    """A case file could not be parsed: names the file, the line and the field at fault."""

    def __init__(self, message: str, *, path: str | None = None, line: int | None = None,
                 field: str | None = None) -> None:
        self.path, self.line, self.field = path, line, field
        where = []
        if path:
            where.append(str(path))
        if line is not None:
            where.append(f"line {line}")
        if field:
            where.append(field)
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class CaseDataError(CaseFormatError):
    """A case parsed but its data is inconsistent (unknown bus, zero impedance, ...)."""


class NetworkError(GridoptError, ValueError):
    """A network cannot be built or modified as asked (bad branch index, bad reactance...)."""


class OPFError(GridoptError):
    """Base class of OPF failures."""


class OPFInfeasibleError(OPFError):
    """The OPF has no solution; ``family`` names the constraint family at fault."""

    def __init__(self, message: str, *, family: str, status: str) -> None:
        self.family, self.status = family, status
        super().__init__(message)


class OPFSolverError(OPFError):
    """The solver failed (numerical trouble, iteration limit, a non-finite answer, an exception
    inside the solver library) without an infeasibility proof."""

    def __init__(self, message: str, *, status: str) -> None:
        self.status = status
        super().__init__(message)


class OPFTooLargeError(OPFError):
    """Building the OPF would need more memory than the limit allows (estimated before the
    build; ``estimate_bytes`` and ``limit_bytes`` say by how much), or the build ran out of
    memory."""

    def __init__(self, message: str, *, estimate_bytes: float, limit_bytes: float) -> None:
        self.estimate_bytes, self.limit_bytes = estimate_bytes, limit_bytes
        super().__init__(message)
