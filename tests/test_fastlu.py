"""The fixed-pattern LU: exact solves against SuperLU, refusal of tiny pivots, PF fallback."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from conftest import matpower_case
from hypothesis import given, settings
from hypothesis import strategies as st

from gridopt import ACPowerFlow, Network, fastlu, load_case, run_ac_pf
from gridopt.fastlu import FixedPatternLU
from gridopt.powerflow import NewtonRaphson


def _random_symmetric_pattern(n: int, density: float, seed: int) -> sp.csc_matrix:
    rng = np.random.default_rng(seed)
    a = sp.random(n, n, density=density, random_state=rng, format="csr")
    a = a + a.T + sp.eye(n)
    a = a.tocsc()
    a.data[:] = rng.normal(size=a.nnz)           # unsymmetric values on a symmetric pattern
    a = a + sp.diags(np.asarray(abs(a).sum(axis=1)).ravel() + 1.0)   # diagonally dominant
    a = a.tocsc()
    a.sort_indices()
    return a


@settings(max_examples=30, deadline=None)
@given(n=st.integers(2, 120), density=st.floats(0.005, 0.2), seed=st.integers(0, 10_000))
def test_solves_equal_superlu(n, density, seed):
    a = _random_symmetric_pattern(n, density, seed)
    lu = FixedPatternLU(a.indptr.astype(np.int64), a.indices.astype(np.int64), n)
    assert lu.factor(a.data)
    b = np.random.default_rng(seed).normal(size=n)
    x = lu.solve(b)
    assert np.allclose(x, spla.spsolve(a, b), rtol=1e-10, atol=1e-12)
    # refactor with new values on the same pattern
    a2 = a.copy()
    a2.data *= np.random.default_rng(seed + 1).uniform(0.5, 1.5, a.nnz)
    a2 = (a2 + sp.diags(np.asarray(abs(a2).sum(axis=1)).ravel())).tocsc()
    a2.sort_indices()
    if a2.nnz == a.nnz and np.array_equal(a2.indices, a.indices):
        assert lu.factor(a2.data)
        assert np.allclose(lu.solve(b), spla.spsolve(a2, b), rtol=1e-10, atol=1e-12)


def test_zero_pivot_is_refused():
    """[[0, 1], [1, 0]] needs a row exchange: the diagonal-pivot LU must say no."""
    pat = sp.csc_matrix(np.ones((2, 2)))
    lu = FixedPatternLU(pat.indptr.astype(np.int64), pat.indices.astype(np.int64), 2)
    assert not lu.factor(np.array([0.0, 1.0, 1.0, 0.0]))
    assert lu.factor(np.array([2.0, 1.0, 1.0, 3.0]))


def test_power_flow_falls_back_to_superlu_when_a_pivot_is_refused(monkeypatch):
    """Both the compiled loop and the Python one refuse every pivot: SuperLU finishes."""
    case = load_case("case118")
    ref = run_ac_pf(case, tol=1e-12)
    monkeypatch.setattr(FixedPatternLU, "factor", lambda self, vals: False)
    monkeypatch.setattr(fastlu, "PIVOT_RTOL", np.inf)
    pf = ACPowerFlow(Network(case))
    res = pf.solve(tol=1e-12)
    nr = next(iter(pf._nr.values()))
    assert res.converged and nr.fallbacks == res.iterations
    assert np.max(np.abs(res.vm - ref.vm)) < 1e-12


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_jacobian_factorisation_has_less_fill_than_superlu(name):
    net = Network(load_case(name))
    nr = NewtonRaphson(net, net.bus_types)
    ybus, _, _ = net.admittance()
    v = net.initial_voltage()
    jac = nr.jacobian(ybus, v, ybus @ v)
    slu = spla.splu(jac)
    assert nr.lu.fill <= slu.L.nnz + slu.U.nnz


@pytest.mark.parametrize("name", ["case14", "case30", "case57", "case118", "case300"])
def test_compiled_newton_loop_equals_the_python_loop(name):
    case = matpower_case(name)
    net = Network(case)
    ybus, _, _ = net.admittance()
    pg, qg, vg = net.gen_setpoints()
    pd, qd = net.loads()
    gb = net.gen_bus
    sbus = (np.bincount(gb, pg, net.n_bus) - pd) + 1j * (np.bincount(gb, qg, net.n_bus) - qd)
    v0 = net.initial_voltage(vg)
    nr = NewtonRaphson(net, net.bus_types)
    fast = nr.solve(ybus, sbus, v0, tol=1e-10, max_iter=20)
    nr.compiled_loop = False
    slow = nr.solve(ybus, sbus, v0, tol=1e-10, max_iter=20)
    assert fast[1] and slow[1] and fast[2] == slow[2]
    assert np.max(np.abs(fast[0] - slow[0])) < 1e-12
    assert nr.fallbacks == 0
