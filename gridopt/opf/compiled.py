"""A cvxpy problem compiled once into an affine map from parameters to solver data.

cvxpy's DPP compilation turns a parametrised problem into tensors such that the solver's data
``(P, q, A, b)`` of ``min 1/2 x'Px + q'x  s.t.  A x + b in K`` is an affine function of the
stacked parameter vector. :class:`CompiledProblem` reads those tensors once, fixes the sparsity
pattern of every matrix (entries a parameter can touch are kept, explicit zeros included), and
keeps one persistent solver object. A re-solve then is: stack the parameter values, three sparse
mat-vecs, a solver ``update`` and a ``solve`` (warm-started for OSQP) — no canonicalisation, no
matrix construction, no new solver.

The map is checked once, at build time, against cvxpy's own ``get_problem_data`` for the current
parameter values; if cvxpy's internal layout ever changes so that the check fails, the problem
falls back to ``cvxpy.Problem.solve`` (still DPP-cached) and says so in ``fallback_reason``.
Solvers other than OSQP and Clarabel always use that path.

Memory: the tensors are read entry by entry (``O(nnz)``: cvxpy's tensors have ``n * n`` and
``m * (n + 1)`` rows for ``n`` variables and ``m`` constraint rows, ~1e8 on case2869pegase, of
which only the used ones are touched). The build's peak then is cvxpy's canonicalisation, whose
largest array is a dense ``(objective variables) x (parameters + 1)`` matrix of the objective's
coefficients (``cvxpy.utilities.coeff_extractor``), plus a part linear in ``n + m``:
:func:`estimate_build_bytes` adds the two (``2 x 8`` bytes per dense entry, as measured, and
:data:`BUILD_BYTES_PER_ROW` per variable or row), before anything is compiled (measured peaks:
0.8-2.8 times the estimate on case30 to case9241pegase for the DC OPF and up to case300 for the
SOCP; cvxpy's second-order-cone canonicalisation grows faster than that on larger cases). A
build above :data:`MEMORY_LIMIT_GIB` (default 8 GiB; the environment variable
``GRIDOPT_OPF_MEMORY_GIB`` or the ``memory_limit_gib`` argument overrides it, ``inf`` disables
the check) raises :class:`~gridopt.errors.OPFTooLargeError` instead of exhausting the machine,
and so does a build that runs out of memory anyway.

Failures are outcomes: an exception inside a solver library, problem data that are not finite
(or beyond :data:`SOLVER_DATA_LIMIT`, which solvers treat as infinite) and a "solved" status
with a non-finite solution all return ``status = "solver_error"`` with a ``message``.
"""

from __future__ import annotations

import functools
import os
import time
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from gridopt.errors import OPFError, OPFTooLargeError
from gridopt.sparse_util import matvec

FAST_SOLVERS = ("OSQP", "CLARABEL")

# the build-memory limit (see the module docstring)
MEMORY_LIMIT_GIB = 8.0
MEMORY_LIMIT_ENV = "GRIDOPT_OPF_MEMORY_GIB"
BUILD_BYTES_PER_ROW = 1000.0
# problem data at or beyond this magnitude are refused before a solve: OSQP treats 1e30 as
# infinite, and no solver's scaling recovers a problem spanning 1e20 and 1e-3
SOLVER_DATA_LIMIT = 1e20

# OSQP: a loose ADMM tolerance, then solution polishing (an exact solve on the detected active
# set) gives optima exact to ~1e-11 on these strongly convex QPs in a fraction of the
# iterations a tight tolerance needs (case118 re-solves: ~80 against ~250); polishing only
# succeeds when the active set is right, and if it fails the solve continues at
# OSQP_REFINE_EPS, so speed never costs accuracy.
OSQP_DEFAULTS = {"eps_abs": 1e-3, "eps_rel": 1e-3, "polishing": True, "max_iter": 20000,
                 "verbose": False, "polish_refine_iter": 5, "check_termination": 10}
OSQP_REFINE_EPS = 1e-9

# Clarabel: iterative refinement of every KKT solve is on by default and costs ~40% of a
# small re-solve (case30 DC OPF: 0.54 against 0.95 ms, the same ~10 iterations, objectives
# equal to 1e-11). It is switched off for the first attempt; a solve that does not end
# decisively (solved, infeasible or unbounded) is repeated with refinement on, so speed
# never costs a verdict. A caller that sets ``iterative_refinement_enable`` decides alone.
_CLARABEL_DECISIVE = ("Solved", "PrimalInfeasible", "DualInfeasible")
# Large problems (from this many variables plus constraint rows on: case2869pegase's DC OPF
# has 22,156) get the settings below; smaller ones (the environment's) keep the defaults of
# _solve_clarabel, so their trajectories stay as they were.
CLARABEL_LARGE_ABOVE = 20000
# The static regularisation of the KKT factorisation, raised from Clarabel's 1e-8. The large
# cases' data span ~8 orders of magnitude (case9241pegase's DC OPF: |A| from 1e-4 to 3e4, P up
# to 5e6, q up to 9e5); near the optimum, where the barrier terms spread the KKT diagonal
# further, an LDL' on a 1e-8 shift loses the step. With changed D-FACTS set-points and loads,
# 3 of 10 case9241pegase re-solves ended 'NumericalError' under faer (step length 0 at
# iteration 12, gap and residuals at 1e-5 .. 1e-8) and 5 more 'AlmostSolved' after a refined
# repeat (24-29 iterations, ~500 ms); under QDLDL half of case2869pegase's re-solves ended
# 'AlmostSolved' and were repeated (which is why faer had been chosen for large problems). At
# 1e-7 every one of them ends 'Solved' without refinement, with QDLDL as with faer, objectives
# equal to a fresh setup's to 1e-12; QDLDL is then the faster (case2869pegase 38 against
# 42 ms, case9241pegase 156 against 177 ms, the same iterations), so it stays the KKT solver.
# Clarabel tests the unregularised problem's residuals: the answers keep the tolerances below.
CLARABEL_LARGE_STATIC_REG = 1e-7
# Their tolerances are Clarabel's defaults (1e-8, not the 1e-9 of the small problems): one
# interior-point iteration fewer (case2869pegase 11 of 12, case9241pegase 13 of 14), objectives
# within 7e-10 of the 1e-9 answers, far below what a dispatch in MW and $/h needs.
CLARABEL_LARGE_TOL = 1e-8
# Their q and b are updated only where a parameter moves them (case2869pegase: 2,871 of b's
# 14,729 rows; ~1.4 ms of a re-solve). Not below: a partial update moves Clarabel's iterates
# by ~4e-11 relative against a full one (what it recomputes on a full update).


@dataclass
class SolveOutcome:
    """What a solve returned: status (cvxpy's vocabulary), primal values per variable id."""

    status: str
    objective: float
    values: dict[int, np.ndarray]
    solve_time: float
    iterations: int
    solver: str
    polished: bool | None = None     # OSQP: did solution polishing succeed
    refined: bool | None = None      # Clarabel: was the solve repeated with refinement on
    message: str | None = None       # why a solve failed, when the status alone does not say
    finite: bool = True              # is every primal value finite


class _BadDataError(Exception):
    """Problem data that no solver should be given (non-finite or beyond the data limit)."""


def memory_limit_bytes(limit_gib: float | None = None) -> float:
    """The build-memory limit in bytes: ``limit_gib``, else ``$GRIDOPT_OPF_MEMORY_GIB``, else
    :data:`MEMORY_LIMIT_GIB` (``inf``: no limit)."""
    source = "memory_limit_gib"
    if limit_gib is None:
        env = os.environ.get(MEMORY_LIMIT_ENV, "").strip()
        source = MEMORY_LIMIT_ENV
        try:
            limit_gib = float(env) if env else MEMORY_LIMIT_GIB
        except ValueError:
            raise OPFError(f"{MEMORY_LIMIT_ENV}='{env}' is not a number of GiB") from None
    limit = float(limit_gib)
    if not limit > 0:
        raise OPFError(f"{source} = {limit_gib} must be a positive number of GiB (inf: no "
                       "limit)")
    return limit * 2.0 ** 30


def estimate_build_bytes(problem: cp.Problem) -> tuple[float, int, int]:
    """``(bytes, n, m)``: the memory a fast-path build of ``problem`` needs (module
    docstring), from its sizes, before anything is compiled."""
    n = int(sum(v.size for v in problem.variables()))
    m = int(sum(c.size for c in problem.constraints))
    n_obj = int(sum(v.size for v in problem.objective.expr.variables()))
    n_par = int(sum(p.size for p in problem.parameters()))
    dense = 16.0 * n_obj * (n_par + 1.0)
    return dense + BUILD_BYTES_PER_ROW * (n + m), n, m


def _gib(x: float) -> str:
    return f"{x / 2.0 ** 30:,.1f} GiB"


@functools.lru_cache(maxsize=1)
def _installed_solvers() -> tuple[str, ...]:
    return tuple(cp.installed_solvers())


def capable_solvers(problem: cp.Problem) -> tuple[str, ...]:
    """The installed cvxpy solvers that can solve ``problem`` (SCIPY cannot solve a QP, OSQP
    and HiGHS cannot solve a second-order cone program), asked of cvxpy's solver resolution
    without compiling; if that private API is missing, every installed solver."""
    try:
        from cvxpy.reductions.solvers import solving_chain as chain
        form = chain.make_problem_form(problem, False, False)
    except (ImportError, AttributeError, TypeError):
        return _installed_solvers()
    out = []
    for name in _installed_solvers():
        try:
            chain._resolve_solver(name, form, False)
        except cp.SolverError:
            continue
        out.append(name)
    return tuple(out)


def _parametric_rows(value_map: sp.csr_matrix) -> np.ndarray:
    """Rows of a ``values = map @ [params, 1]`` map that involve a parameter (not only the 1)."""
    if value_map.shape[0] == 0:
        return np.zeros(0, np.int64)
    moving = value_map[:, :-1].tocsr()
    moving.eliminate_zeros()
    return np.flatnonzero(np.diff(moving.indptr) > 0).astype(np.int64)


def _tensor_rows(tensor: sp.spmatrix) -> tuple[np.ndarray, sp.csr_matrix]:
    """``(rows, map)``: the sorted rows of a parameter tensor that hold a stored entry
    (explicit zeros kept) and the tensor restricted to them, ``map[k] = tensor[rows[k]]``.

    Works on the tensor's entries only: cvxpy's tensors have ``n * n`` or ``m * (n + 1)`` rows,
    ~1e8 on case2869pegase, of which a few thousand are used; converting the tensor to CSR
    would allocate (and scan) an index array of that length.
    """
    t = sp.coo_matrix(tensor)
    row = np.asarray(t.row, np.int64)
    rows, pos = np.unique(row, return_inverse=True)
    out = sp.csr_matrix((t.data, (pos.ravel(), np.asarray(t.col, np.int64))),
                        shape=(rows.size, t.shape[1]))
    return rows, out


class CompiledProblem:
    """``problem`` compiled for ``solver`` ("OSQP", "CLARABEL" or any cvxpy solver name)."""

    def __init__(self, problem: cp.Problem, solver: str = "OSQP",
                 settings: dict | None = None, *, memory_limit_gib: float | None = None) -> None:
        self.problem = problem
        self.solver = solver.upper()
        self.settings = dict(settings or {})
        if self.solver not in _installed_solvers():
            raise ValueError(f"solver '{solver}' is not installed; installed solvers that can "
                             f"solve this problem: {', '.join(capable_solvers(problem))}")
        if self.solver not in (able := capable_solvers(problem)):
            raise ValueError(f"solver '{self.solver}' cannot solve this problem; installed "
                             f"solvers that can: {', '.join(able)}")
        self.fallback_reason: str | None = None
        self.variables = problem.variables()
        self.parameters = problem.parameters()
        # parameter values live here; cvxpy's validating setter costs ~0.1 ms per parameter,
        # a real share of a 1 ms re-solve, so it is used only on the Problem.solve path
        self.values: dict[int, np.ndarray] = {
            p.id: np.asarray(p.value, float) for p in self.parameters if p.value is not None}
        self._shapes: dict[int, tuple[int, ...]] = {}
        self._vec: np.ndarray | None = None     # the stacked parameters (fast path only)
        t0 = time.perf_counter()
        if self.solver in FAST_SOLVERS:
            limit = memory_limit_bytes(memory_limit_gib)
            need, n, m = estimate_build_bytes(problem)
            if need > limit:
                raise OPFTooLargeError(
                    f"building this OPF would need about {_gib(need)} of memory (n = {n:,} "
                    f"variables, m = {m:,} constraint rows, most of it cvxpy's dense matrix of "
                    f"the objective's coefficients per parameter), above the limit of "
                    f"{_gib(limit)}; raise it with memory_limit_gib=... or "
                    f"{MEMORY_LIMIT_ENV}=... if the machine has the memory, or reduce the case "
                    "(fewer parameters or fewer variables in the objective)",
                    estimate_bytes=need, limit_bytes=limit)
            try:
                self._compile()
            except _BadDataError as exc:
                raise OPFError(f"the OPF cannot be compiled: {exc}") from None
            except MemoryError:
                raise OPFTooLargeError(
                    f"building this OPF ran out of memory (estimated {_gib(need)} for n = "
                    f"{n:,} variables and m = {m:,} constraint rows, limit {_gib(limit)}): "
                    "lower the limit to this machine's memory or reduce the case",
                    estimate_bytes=need, limit_bytes=limit) from None
            except _LayoutMismatchError as exc:
                self.fallback_reason = str(exc)
                warnings.warn(f"cvxpy layout check failed ({exc}); using cvxpy's solve path",
                              RuntimeWarning, stacklevel=2)
        else:
            if not problem.is_dpp():
                raise ValueError("the problem is not DPP: parameters would force recompilation")
            self.fallback_reason = f"{self.solver} has no direct path"
        self.compile_time = time.perf_counter() - t0
        self._osqp = None
        self._clarabel = None
        # the data Clarabel's solver was set up with: it equilibrates them once and rescales
        # every update with that scaling, so a copy (pickle drops the solver) rebuilds from
        # these and then updates, and solves exactly as the original does
        self._clarabel_setup: tuple | None = None
        self._refine_on_failure = "iterative_refinement_enable" not in self.settings
        self.last_outcome: SolveOutcome | None = None     # what the last solve returned

    # ------------------------------------------------------------------ compilation
    def _compile(self) -> None:
        # enforce_dpp: a non-DPP problem would be recompiled on every solve, refuse it
        try:
            data, _, _ = self.problem.get_problem_data(self.solver, enforce_dpp=True)
        except (ValueError, ArithmeticError) as exc:     # cvxpy's data checks, overflows
            raise _BadDataError(f"cvxpy: {exc}") from None
        prog = data["param_prob"]
        n = prog.x.size
        self.n = n
        self.param_cols = {p.id: (prog.param_id_to_col[p.id], p) for p in self.parameters}
        self.n_param = prog.total_param_size + 1            # + the constant 1
        self.var_cols = {v.id: (prog.var_id_to_col[v.id], v.size) for v in prog.variables}
        dims = prog.cone_dims
        self.dims = dims
        # --- q and offset d: tensor of shape (n + 1, p + 1)
        qt = sp.csr_matrix(prog.q)
        self._q_map = qt[:n]
        self._d_map = qt[n:n + 1]
        # --- A and b: tensor of shape (m * (n + 1), p + 1), column-major [A | b]; its rows,
        # sorted, are sorted by (column, row) of [A | b]: the CSC order of A, then b
        m = prog.A.shape[0] // (n + 1)
        self.m = m
        rows, a_map = _tensor_rows(prog.A)
        ai, aj = rows % m, rows // m
        n_a = int(np.searchsorted(aj, n))           # entries of A; the rest are b's
        self._A_map = a_map[:n_a]
        self._A_indices = ai[:n_a].astype(np.int64)
        self._A_indptr = np.r_[0, np.cumsum(np.bincount(aj[:n_a], minlength=n))].astype(
            np.int64)
        self._b_map = a_map[n_a:]
        self._b_pos = ai[n_a:]
        # --- P: tensor of shape (n * n, p + 1), column-major, symmetric; keep the upper triangle
        if prog.P is not None:
            prow, p_map = _tensor_rows(prog.P)
            pi, pj = prow % n, prow // n
            upper = pi <= pj
            self._P_map = p_map[np.flatnonzero(upper)]
            self._P_indices = pi[upper].astype(np.int64)
            self._P_indptr = np.r_[0, np.cumsum(np.bincount(pj[upper], minlength=n))].astype(
                np.int64)
        else:
            self._P_map = sp.csr_matrix((0, self.n_param))
            self._P_indices = np.zeros(0, np.int64)
            self._P_indptr = np.zeros(n + 1, np.int64)
        self._n_eq, self._n_ineq = dims.zero, dims.nonneg
        self._soc = list(dims.soc)
        if dims.exp or dims.psd or getattr(dims, "p3d", None):
            raise _LayoutMismatchError("only zero, nonnegative and second-order cones")
        if self.solver == "OSQP" and self._soc:
            raise ValueError("OSQP cannot solve problems with second-order cones; use CLARABEL")
        # one stacked map, one mat-vec per re-solve: [P values | q | d | A values | b entries]
        parts = [self._P_map, self._q_map, self._d_map, self._A_map, self._b_map]
        self._map = sp.vstack(parts, format="csr")
        self._cuts = np.cumsum([0] + [p.shape[0] for p in parts])
        self._param_slices = [(col, col + p.size, p.id) for col, p in self.param_cols.values()]
        # the stacked parameter vector, kept current by set_value (each value is written into
        # its slot when set, not gathered from the dict at every solve), and the slices of
        # the map's output, [P | q | d | A | b entries] (np.split costs more than the mat-vec)
        self._slots = {pid: (start, stop) for start, stop, pid in self._param_slices}
        self._vec = np.zeros(self.n_param)
        self._vec[-1] = 1.0
        for pid, arr in self.values.items():
            self._write_slot(pid, arr)
        cuts = [int(c) for c in self._cuts]
        self._out_slices = tuple(slice(a, b) for a, b in zip(cuts[:-1], cuts[1:]))
        # matrix entries a parameter can move; the rest never change after the first setup, and
        # a solver update of those alone is ~4x cheaper (Clarabel rescales what it is sent)
        self._P_par = _parametric_rows(self._P_map)
        self._A_par = _parametric_rows(self._A_map)
        # the entries of q and b a parameter moves: large problems update only these (see
        # CLARABEL_PARTIAL_QB_ABOVE)
        self._q_par = _parametric_rows(self._q_map)
        self._b_par = np.asarray(self._b_pos, np.int64)[_parametric_rows(self._b_map)]
        self._check_against_cvxpy(prog)

    def _check_against_cvxpy(self, prog: object) -> None:
        """Rebuild the data at the current parameter values and compare with cvxpy's."""
        P_ref, q_ref, d_ref, A_ref, b_ref = prog.apply_parameters(quad_obj=True)
        P, q, d, A, b = self.data()
        A_ref = sp.csc_matrix(A_ref)
        ok = (A.shape == A_ref.shape and np.allclose(q, q_ref) and np.isclose(d, d_ref)
              and abs(A - A_ref).max() <= 1e-12 * max(1.0, abs(A_ref).max())
              and np.allclose(b, b_ref))
        if ok and P_ref is not None:
            P_full = P + sp.triu(P, k=1).T
            ok = abs(P_full - sp.csc_matrix(P_ref)).max() <= 1e-12 * max(1.0, abs(P_ref).max())
        if not ok:
            raise _LayoutMismatchError("reconstructed solver data differ from cvxpy's")

    # ------------------------------------------------------------------ data
    def set_value(self, param: cp.Parameter, value: np.ndarray | float) -> None:
        """Set a parameter's value for the next solve (shape checked, no other validation)."""
        arr = np.asarray(value, float)
        shape = self._shapes.get(param.id)
        if shape is None:
            shape = self._shapes[param.id] = param.shape
        if arr.shape != shape:
            raise ValueError(f"parameter '{param.name()}' needs shape {param.shape}, "
                             f"got {arr.shape}")
        self.values[param.id] = arr
        if self._vec is not None:
            self._write_slot(param.id, arr)

    def _write_slot(self, pid: int, arr: np.ndarray) -> None:
        """Write a parameter's value into its slot of the stacked vector (cvxpy stacks a
        matrix parameter column-major)."""
        slot = self._slots.get(pid)
        if slot is not None:
            self._vec[slot[0]:slot[1]] = arr.ravel(order="F") if arr.ndim > 1 else arr

    def value(self, param: cp.Parameter) -> np.ndarray:
        return self.values[param.id]

    def param_vector(self) -> np.ndarray:
        """The stacked parameter vector ``[params, 1]`` of the compiled map (a copy)."""
        return self._current_vector().copy()

    def _current_vector(self) -> np.ndarray:
        if len(self.values) < len(self._param_slices):
            for _, _, pid in self._param_slices:
                if pid not in self.values:
                    raise ValueError(f"parameter '{self.param_cols[pid][1].name()}' has no "
                                     "value")
        return self._vec

    def data_arrays(self) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]:
        """``(P values, q, d, A values, b)``: the value arrays on the fixed patterns.

        Raises ``_BadDataError`` if any value is not finite or reaches
        :data:`SOLVER_DATA_LIMIT` (one vectorised check).
        """
        with np.errstate(over="ignore", invalid="ignore"):
            vec = matvec(self._map, self._current_vector())
            ok = bool((np.abs(vec) < SOLVER_DATA_LIMIT).all())
        if not ok:
            bad = vec[~(np.abs(vec) < SOLVER_DATA_LIMIT)][0]
            raise _BadDataError(f"the problem data hold {bad:g}: not finite or beyond "
                                f"{SOLVER_DATA_LIMIT:g}, which solvers cannot represent")
        sp_, sq, sd, sa, sb = self._out_slices
        p, q, d, a, bv = vec[sp_], vec[sq], vec[sd], vec[sa], vec[sb]
        b = np.zeros(self.m)
        b[self._b_pos] = bv
        return p, q, float(d[0]), a, b

    def data(self) -> tuple[sp.csc_matrix, np.ndarray, float, sp.csc_matrix, np.ndarray]:
        """``(P upper, q, d, A, b)`` at the parameters' current values."""
        p, q, d, a, b = self.data_arrays()
        A = sp.csc_matrix((a, self._A_indices, self._A_indptr), shape=(self.m, self.n))
        P = sp.csc_matrix((p, self._P_indices, self._P_indptr), shape=(self.n, self.n))
        return P, q, d, A, b

    def stored_nbytes(self) -> int:
        """Bytes of every array the compiled problem keeps (maps, patterns, parameter values,
        the data Clarabel was set up with): what a build leaves behind, grown linearly in the
        problem's non-zeros (``_map.nnz + n + m``), never in ``n * n`` or ``m * n``. The cvxpy
        problem and the solver objects are not counted."""
        def size(obj: object, depth: int = 0) -> int:
            if isinstance(obj, np.ndarray):
                return int(obj.nbytes)
            if sp.issparse(obj):
                return sum(int(getattr(obj, a).nbytes) for a in ("data", "indices", "indptr",
                                                                   "row", "col")
                           if hasattr(obj, a))
            if depth < 3 and isinstance(obj, (tuple, list)):
                return sum(size(o, depth + 1) for o in obj)
            if depth < 3 and isinstance(obj, dict):
                return sum(size(o, depth + 1) for o in obj.values())
            return 0
        skip = {"problem", "variables", "parameters", "_osqp", "_clarabel", "last_outcome",
                "param_cols", "dims"}
        return sum(size(v) for k, v in self.__dict__.items() if k not in skip)

    # ------------------------------------------------------------------ copies
    def __getstate__(self) -> dict:
        """Pickle and deepcopy without the solver objects (OSQP's and Clarabel's are not
        picklable): a copy rebuilds its solver at its first solve. Clarabel's is rebuilt from
        the data it was first set up with and then updated, so a copy's results are the
        original's to the last bit; an OSQP copy starts without the original's warm start
        (the same optimum to solver tolerance)."""
        state = self.__dict__.copy()
        state["_clarabel"] = None
        state["_osqp"] = None
        state["last_outcome"] = None
        return state

    def reset_solver(self) -> None:
        """Forget the solver objects: the next solve sets a new one up from the data of that
        moment, so that what follows does not depend on what was solved before (the
        environment calls this at every episode start: episodes are then bit-for-bit
        reproducible from their seed, whatever ran before them)."""
        self._osqp = None
        self._clarabel = None
        self._clarabel_setup = None

    # ------------------------------------------------------------------ solving
    def solve(self) -> SolveOutcome:
        """Solve at the parameters' current values (no recompilation on any path).

        Never raises for the problem's data: bad data, an exception inside the solver library
        and a "solved" answer that is not finite return ``status = "solver_error"`` with a
        ``message`` (the solver object is then set up afresh at the next solve).
        """
        self.last_outcome = out = self._solve()
        return out

    def _solve(self) -> SolveOutcome:
        t0 = time.perf_counter()
        try:
            if self.fallback_reason is not None:
                out = self._solve_cvxpy(t0)
            elif self.solver == "OSQP":
                out = self._solve_osqp(t0)
            else:
                out = self._solve_clarabel(t0)
        except _BadDataError as exc:
            return self._failure(t0, str(exc))
        except Exception as exc:         # OSQPException, ValueError, ... from the solver
            self._osqp = self._clarabel = None
            self._clarabel_setup = None
            return self._failure(t0, f"{self.solver} raised {type(exc).__name__}: {exc}")
        if out.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and not (
                out.finite and np.isfinite(out.objective)):
            out.message = (f"{out.solver} reported '{out.status}' but its solution or "
                           f"objective ({out.objective:g}) is not finite")
            out.status = cp.SOLVER_ERROR
        return out

    def _failure(self, t0: float, message: str) -> SolveOutcome:
        nan = {v.id: np.full(v.size, np.nan) for v in self.variables}
        return SolveOutcome(cp.SOLVER_ERROR, np.nan, nan, time.perf_counter() - t0, 0,
                            self.solver, message=message)

    def _unpack(self, x: np.ndarray) -> dict[int, np.ndarray]:
        return {vid: x[col:col + size] for vid, (col, size) in self.var_cols.items()}

    def _solve_osqp(self, t0: float) -> SolveOutcome:
        import osqp

        p, q, d, a, b = self.data_arrays()
        ne = self._n_eq
        lo = -b
        hi = np.r_[-b[:ne], np.full(self.m - ne, np.inf)]
        if self._osqp is None:
            P, _, _, A, _ = self.data()
            opts = dict(OSQP_DEFAULTS)
            opts.update(self.settings)
            self._osqp_eps = (opts["eps_abs"], opts["eps_rel"])
            solver = osqp.OSQP()
            solver.setup(P, q, A, lo, hi, **opts)
            self._osqp = solver              # kept only once set up
        else:
            mats = {}
            if self._P_par.size:
                mats.update(Px=p[self._P_par], Px_idx=self._P_par)
            if self._A_par.size:
                mats.update(Ax=a[self._A_par], Ax_idx=self._A_par)
            self._osqp.update(q=q, l=lo, u=hi, **mats)
        res = self._osqp.solve(raise_error=False)
        iters = int(res.info.iter)
        if res.info.status == "solved" and res.info.status_polish != 1:
            # polishing could not confirm the active set: tighten and continue from here
            self._osqp.update_settings(eps_abs=OSQP_REFINE_EPS, eps_rel=OSQP_REFINE_EPS)
            res = self._osqp.solve(raise_error=False)
            iters += int(res.info.iter)
            self._osqp.update_settings(eps_abs=self._osqp_eps[0], eps_rel=self._osqp_eps[1])
        info = res.info
        status = _OSQP_STATUS.get(info.status, cp.SOLVER_ERROR)
        x = np.asarray(res.x) if res.x is not None else np.full(self.n, np.nan)
        obj = float(info.obj_val + d) if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) else np.nan
        return SolveOutcome(status, obj, self._unpack(x), time.perf_counter() - t0,
                            iters, "OSQP", polished=info.status_polish == 1,
                            finite=bool(np.isfinite(x).all()))

    def _solve_clarabel(self, t0: float) -> SolveOutcome:
        import clarabel

        p, q, d, a, b = self.data_arrays()
        fresh = False                 # set up from the current data: nothing to update
        if self._clarabel is None:
            if self._clarabel_setup is None:
                P, _, _, A, _ = self.data()
                self._clarabel_setup = (P, q.copy(), A, b.copy())
                fresh = True
            P, q0, A, b0 = self._clarabel_setup
            st = clarabel.DefaultSettings()
            st.verbose = False
            st.presolve_enable = False
            st.input_sparse_dropzeros = False
            st.tol_gap_abs, st.tol_gap_rel, st.tol_feas = 1e-9, 1e-9, 1e-9
            st.iterative_refinement_enable = False
            if self.n + self.m >= CLARABEL_LARGE_ABOVE:
                st.static_regularization_constant = CLARABEL_LARGE_STATIC_REG
                st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = CLARABEL_LARGE_TOL
            for k, v in self.settings.items():
                setattr(st, k, v)
            cones = []
            if self._n_eq:
                cones.append(clarabel.ZeroConeT(self._n_eq))
            if self._n_ineq:
                cones.append(clarabel.NonnegativeConeT(self._n_ineq))
            cones.extend(clarabel.SecondOrderConeT(int(k)) for k in self._soc)
            self._clarabel = clarabel.DefaultSolver(P, q0, -A, b0, cones, st)
        if not fresh:
            mats = {}
            if self._P_par.size:
                mats["P"] = (self._P_par, p[self._P_par])
            if self._A_par.size:
                mats["A"] = (self._A_par, -a[self._A_par])
            large = self.n + self.m >= CLARABEL_LARGE_ABOVE
            if large and getattr(self, "_q_par", None) is not None:
                mats["q"] = (self._q_par, q[self._q_par])
                mats["b"] = (self._b_par, b[self._b_par])
            else:
                mats.update(q=q, b=b)
            self._clarabel.update(**mats)
        sol = self._clarabel.solve()
        iters, refined = int(sol.iterations), False
        if self._refine_on_failure and str(sol.status) not in _CLARABEL_DECISIVE:
            st = self._clarabel.get_settings()
            st.iterative_refinement_enable = True
            self._clarabel.update(settings=st)
            sol = self._clarabel.solve()
            iters, refined = iters + int(sol.iterations), True
            st.iterative_refinement_enable = False
            self._clarabel.update(settings=st)
        status = _CLARABEL_STATUS.get(str(sol.status), cp.SOLVER_ERROR)
        x = np.asarray(sol.x)
        obj = float(sol.obj_val + d) if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) else np.nan
        return SolveOutcome(status, obj, self._unpack(x), time.perf_counter() - t0,
                            iters, "CLARABEL", refined=refined, finite=bool(np.isfinite(x).all()))

    def _solve_cvxpy(self, t0: float) -> SolveOutcome:
        for p in self.parameters:
            p.value = self.values[p.id]
        try:
            self.problem.solve(solver=self.solver, warm_start=True, enforce_dpp=True,
                               **self.settings)
            status = self.problem.status
        except cp.SolverError:
            status = cp.SOLVER_ERROR
        values = {v.id: (np.asarray(v.value, float).ravel(order="F") if v.value is not None
                         else np.full(v.size, np.nan)) for v in self.variables}
        stats = self.problem.solver_stats
        iters = int(stats.num_iters) if stats is not None and stats.num_iters is not None else -1
        obj = float(self.problem.value) if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) \
            else np.nan
        finite = all(bool(np.isfinite(v).all()) for v in values.values())
        return SolveOutcome(status, obj, values, time.perf_counter() - t0, iters, self.solver,
                            finite=finite)


class _LayoutMismatchError(Exception):
    pass


_OSQP_STATUS = {
    "solved": cp.OPTIMAL,
    "solved inaccurate": cp.OPTIMAL_INACCURATE,
    "primal infeasible": cp.INFEASIBLE,
    "primal infeasible inaccurate": cp.INFEASIBLE_INACCURATE,
    "dual infeasible": cp.UNBOUNDED,
    "dual infeasible inaccurate": cp.UNBOUNDED_INACCURATE,
    "maximum iterations reached": cp.USER_LIMIT,
    "run time limit reached": cp.USER_LIMIT,
    "problem non convex": cp.SOLVER_ERROR,
    "interrupted": cp.SOLVER_ERROR,
}

_CLARABEL_STATUS = {
    "Solved": cp.OPTIMAL,
    "AlmostSolved": cp.OPTIMAL_INACCURATE,
    "PrimalInfeasible": cp.INFEASIBLE,
    "AlmostPrimalInfeasible": cp.INFEASIBLE_INACCURATE,
    "DualInfeasible": cp.UNBOUNDED,
    "AlmostDualInfeasible": cp.UNBOUNDED_INACCURATE,
    "MaxIterations": cp.USER_LIMIT,
    "MaxTime": cp.USER_LIMIT,
    "NumericalError": cp.SOLVER_ERROR,
    "InsufficientProgress": cp.SOLVER_ERROR,     # stalled: do not trust the iterate
}
