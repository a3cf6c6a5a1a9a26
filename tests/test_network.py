"""Admittance and DC matrices against pypower's makeYbus/makeBdc on the same data."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import matpower_case, to_ppc
from pypower.api import ext2int, makeBdc, makeYbus

from gridopt import Network, NetworkError, load_case


def _with_outages(case):
    case = case.copy()
    case.branch[3, 10] = 0          # an out-of-service branch
    return case


@pytest.mark.parametrize("name", ["case14", "case57", "case300"])
def test_ybus_yf_yt_equal_pypower(name):
    case = _with_outages(matpower_case(name))
    net = Network(case)
    ppc = ext2int(to_ppc(case))
    ybus_ref, yf_ref, yt_ref = makeYbus(ppc["baseMVA"], ppc["bus"], ppc["branch"])
    ybus, yf, yt = net.admittance()
    assert abs(ybus - ybus_ref).max() < 1e-12
    on = ppc["branch"].shape[0]
    assert yf.shape[0] == on
    assert abs(yf - yf_ref).max() < 1e-12 and abs(yt - yt_ref).max() < 1e-12


def test_dc_matrices_equal_pypower():
    case = _with_outages(matpower_case("case300"))
    net = Network(case)
    ppc = ext2int(to_ppc(case))
    bbus_r, bf_r, pbus_r, pf_r = makeBdc(ppc["baseMVA"], ppc["bus"], ppc["branch"])
    bbus, bf, pbus, pf = net.dc_matrices()
    assert abs(bbus - bbus_r).max() < 1e-9 and abs(bf - bf_r).max() < 1e-9
    assert np.allclose(pbus, pbus_r) and np.allclose(pf, pf_r)


def test_reactance_override_equals_rebuilding_from_changed_data(rng):
    case = matpower_case("case118")
    net = Network(case)
    rows = rng.choice(case.n_branch, 12, replace=False)
    dx = {int(r): float(v) for r, v in zip(rows, rng.uniform(-0.2, 0.2, rows.size))}
    x = net.reactances(dx)
    changed = case.copy()
    for r, v in dx.items():
        changed.branch[r, 3] *= 1 + v
    ybus_new, _, _ = Network(changed).admittance()
    ybus, _, _ = net.admittance(x)
    assert abs(ybus - ybus_new).max() < 1e-12
    bbus_new = Network(changed).dc_matrices()[0]
    assert abs(net.dc_matrices(x)[0] - bbus_new).max() < 1e-9
    # the pattern is fixed: same index arrays whatever the values
    assert np.array_equal(ybus.indices, net.admittance()[0].indices)


def test_branch_positions_reject_bad_rows():
    case = _with_outages(matpower_case("case14"))
    net = Network(case)
    with pytest.raises(NetworkError, match="out of service"):
        net.branch_positions([3])
    with pytest.raises(NetworkError, match="does not exist"):
        net.branch_positions([99])


@pytest.mark.parametrize("name", ["case30", "case118", "case300"])
def test_admittances_refill_equals_the_rebuilt_matrices(name):
    """Admittances.set recomputes only the entries of the branches whose reactance changed
    (D-FACTS): after any sequence of random changes (a few branches, or most of them: the full
    refill) every matrix and branch array equals Network.admittance's rebuild to the last bit
    (well within the 1e-12 the issue asks), transformers with taps and shifts included."""
    from gridopt.network import Admittances
    net = Network(matpower_case(name) if name == "case300" else load_case(name))
    adm = Admittances(net)
    ybus, yf, yt = adm.ybus, adm.yf, adm.yt          # refilled in place: references follow
    rng = np.random.default_rng(7)
    nl = net.n_branch
    for trial in range(60):
        x = net.x0.copy()
        k = rng.integers(1, 12) if trial % 10 else rng.integers(nl // 2, nl)
        d = rng.choice(nl, k, replace=False)
        x[d] *= rng.uniform(0.5, 1.5, d.size)
        changed = adm.set(x)
        assert changed and not adm.set(x)             # a repeat changes nothing
        ref = net.admittance(x)
        for got, want in zip((ybus, yf, yt), ref):
            assert abs(got - want).max() <= 1e-12 * abs(want).max()
            np.testing.assert_array_equal(got.data, want.data)
        for got, want in zip((adm.yff, adm.yft, adm.ytf, adm.ytt), net.branch_admittances(x)):
            np.testing.assert_array_equal(got, want)
    adm.set(None)                                     # back to the case's reactances
    np.testing.assert_array_equal(ybus.data, net.admittance()[0].data)
    with pytest.raises(NetworkError, match="entries"):
        adm.set(np.ones(nl + 1))


def test_the_refill_kernel_is_compiled_once_then_read_from_numba_s_cache(tmp_path):
    """The branch refill is a module-level numba function, so a second process finds the
    first one's compiled code on disk (a closure's cache entry misses in every new process:
    each paid a second of compilation and wrote one more file)."""
    import os
    import subprocess
    import sys
    code = ("import numpy as np\n"
            "from gridopt import Network, load_case\n"
            "from gridopt.network import Admittances\n"
            "from gridopt.refill_kernel import refill\n"
            "net = Network(load_case('case30'))\n"
            "x = net.x0.copy(); x[3] *= 1.1\n"
            "assert Admittances(net).set(x)\n"
            "s = refill.stats\n"
            "print(len(s.cache_hits), len(s.cache_misses))\n")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    runs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, check=True).stdout.split() for _ in range(2)]
    assert runs[0] == ["0", "1"]                        # compiled and written
    assert runs[1] == ["1", "0"]                        # read back, nothing compiled
    files = sorted(p.name for p in tmp_path.rglob("refill_kernel.refill-*"))
    assert len(files) == 2                              # one index, one compiled entry
