import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from shieldkit.synthesis.errors import ConfigError, InfeasibleError
from shieldkit.synthesis.lmi import synthesize_it2_lmi
from shieldkit.synthesis.recheck import (
    make_cartpole_simulator,
    recheck_lmi,
    sample_box_simplex,
)
from shieldkit.synthesis.ts_model import (
    cartpole_ts_model,
    default_cartpole_controller,
    sub_fou_bounds,
    textbook_controller,
    textbook_model,
)

THETA_MAX = 0.2
CP = dict(tau=3, decay=0.5, u_max=10.0, state_bounds={0: 2.4, 1: 3.0, 3: 3.0})


@pytest.fixture(scope="module")
def cartpole():
    model = cartpole_ts_model(theta_max=THETA_MAX, masspole_interval=(0.08, 0.12), rules=2)
    ctrl = default_cartpole_controller(THETA_MAX, c=2)
    return model, ctrl


@pytest.fixture(scope="module")
def solved(cartpole):
    model, ctrl = cartpole
    return synthesize_it2_lmi(model, ctrl, **CP)


def _hurwitz(M):
    return np.all(np.linalg.eigvals(M).real < 0)


def test_cartpole_tau3_is_solved_and_certified(cartpole, solved):
    model, ctrl = cartpole
    res = solved
    assert res.status in ("optimal", "optimal_inaccurate")
    assert res.certified and res.recheck.certified, res.recheck.messages
    assert all(res.recheck.checks.values())
    assert {"simulation", "random_memberships", "pointwise_memberships", "input_bound"} <= set(res.recheck.checks)
    assert res.recheck.sim_fraction_pass == 1.0
    np.testing.assert_allclose(res.P @ res.X, np.eye(4), atol=1e-8)
    np.testing.assert_allclose(np.einsum("jmn,nk->jmk", res.G, res.X), res.N, atol=1e-8)
    for i in range(model.p):
        for j in range(ctrl.c):
            assert _hurwitz(model.A[i] + model.B[i] @ res.G[j]), (i, j)
    rng = np.random.default_rng(0)
    for th in rng.uniform(-THETA_MAX, THETA_MAX, 50):
        w = model.mid_grades(np.array([[th]]))[0]
        K = res.blended_gain(ctrl, th)
        Acl = np.einsum("p,pij->ij", w, model.A) + np.einsum("p,pij->ij", w, model.B) @ K
        assert _hurwitz(Acl)
    # physically sensible: push toward the lean (u = K x with K_theta > 0), E inside the bounds
    assert np.all(res.G[:, 0, 2] > 0)
    assert np.sqrt(res.X[2, 2]) <= THETA_MAX * (1 + 1e-6)
    assert np.sqrt(res.X[0, 0]) <= 2.4 * (1 + 1e-6)


def test_scs_also_solves_and_rechecks(cartpole, solved):
    model, ctrl = cartpole
    res = synthesize_it2_lmi(model, ctrl, solver="SCS", **CP)
    assert res.solver == "SCS"
    assert res.certified, res.recheck.messages
    # both solvers find (nearly) the same ellipsoid
    assert abs(np.linalg.slogdet(res.X)[1] - np.linalg.slogdet(solved.X)[1]) < 0.3


def test_recheck_catches_corrupted_solutions(cartpole, solved):
    model, ctrl = cartpole
    res = solved
    kw = dict(decay=res.decay, margin=res.margin, n_random=300, rng=1, M=res.M, W=res.W,
              u_max=10.0)
    ok = recheck_lmi(model, ctrl, res.bounds, res.X, res.N, **kw)
    assert ok.certified
    # flip the gains' sign: destabilizing; every stability check must notice
    bad = recheck_lmi(model, ctrl, res.bounds, res.X, -res.N, **kw)
    assert not bad.certified
    assert not bad.checks["random_memberships"] and not bad.checks["pointwise_memberships"]
    # a small perturbation of X along the slowest direction breaks the thin LMI margins
    ev, V = np.linalg.eigh(res.X)
    Xb = res.X + 0.2 * ev[-1] * np.outer(V[:, 0], V[:, 0])
    bad2 = recheck_lmi(model, ctrl, res.bounds, Xb, res.N, **kw)
    assert not bad2.certified
    # a gain that is too large for the input bound is caught by the input check
    bad3 = recheck_lmi(model, ctrl, res.bounds, res.X, 3.0 * res.N, **kw)
    assert not bad3.certified and not bad3.checks["input_bound"]


def test_recheck_simulation_detects_an_unstable_law(cartpole, solved):
    model, ctrl = cartpole
    sim = make_cartpole_simulator(model, ctrl, horizon=2.0)
    rep = recheck_lmi(model, ctrl, solved.bounds, solved.X, -0.2 * solved.N, n_random=100,
                      rng=2, simulate=sim, n_sim=16)
    assert rep.sim_fraction_pass < 1.0 and not rep.checks["simulation"]
    assert rep.sim_worst_v_ratio > 1.0


def test_membership_sampler_is_admissible_and_reaches_vertices():
    rng = np.random.default_rng(0)
    lo = np.array([0.1, 0.0, 0.2, 0.0])
    hi = np.array([0.5, 0.3, 0.6, 0.4])
    H = sample_box_simplex(lo, hi, 2000, rng)
    assert np.all(H >= lo - 1e-15) and np.all(H <= hi + 1e-15)
    np.testing.assert_allclose(H.sum(1), 1.0, atol=1e-12)
    # half the samples are vertices: all but at most one coordinate at a bound
    at_bound = np.isclose(H, lo) | np.isclose(H, hi)
    assert np.mean((~at_bound).sum(1) <= 1) >= 0.5
    assert H[:, 0].max() == pytest.approx(0.5) and H[:, 2].max() == pytest.approx(0.6)
    with pytest.raises(ValueError):
        sample_box_simplex(np.full(3, 0.5), np.ones(3), 10, rng)


def test_recheck_does_not_import_cvxpy():
    code = ("import sys; import shieldkit.synthesis.recheck as r; "
            "assert 'cvxpy' not in sys.modules, 'cvxpy imported'; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_infeasible_decay_gives_diagnostic(cartpole):
    model, ctrl = cartpole
    with pytest.raises(InfeasibleError) as ei:
        synthesize_it2_lmi(model, ctrl, tau=1, decay=30.0, u_max=10.0,
                           state_bounds={0: 2.4, 1: 3.0, 3: 3.0}, recheck=False)
    d = ei.value.diagnostic
    assert d["failing_constraint"] and d["try"]
    assert "input bound" in d["failing_constraint"] or d["failing_regions"]
    assert "failing" in str(ei.value) and "Try" in str(ei.value)


def test_infeasible_textbook_names_the_subregion():
    model = textbook_model(8.0)
    with pytest.raises(InfeasibleError) as ei:
        synthesize_it2_lmi(model, textbook_controller(), tau=1, objective="feasibility")
    d = ei.value.diagnostic
    assert d["failing_regions"], d
    r = d["failing_regions"][0]
    assert {"region", "premise_interval", "constraint"} <= set(r)
    assert "sub-region" in str(ei.value)
    assert any("tau" in t for t in d["try"])


def test_bad_arguments_raise_config_error(cartpole):
    model, ctrl = cartpole
    with pytest.raises(ConfigError, match="solver"):
        synthesize_it2_lmi(model, ctrl, solver="MOSEK")
    with pytest.raises(ConfigError, match="decay"):
        synthesize_it2_lmi(model, ctrl, decay=-1.0)
    with pytest.raises(ConfigError, match="u_max"):
        synthesize_it2_lmi(model, ctrl, u_max=0.0)
    with pytest.raises(ConfigError, match="state_bounds"):
        synthesize_it2_lmi(model, ctrl, state_bounds={7: 1.0})
    with pytest.raises(ConfigError, match="state_bound"):
        synthesize_it2_lmi(model, ctrl, state_bounds=[(np.ones(3), 1.0)])
    bd = sub_fou_bounds(model, ctrl, 1)
    bad = replace(bd, delta_lower=bd.delta_lower[:, :1])
    with pytest.raises(ConfigError, match="bounds"):
        synthesize_it2_lmi(model, ctrl, bounds=bad)
    with pytest.raises(ConfigError, match="controller"):
        synthesize_it2_lmi(model, "not a controller")
    with pytest.raises(ConfigError, match="masspole_interval"):
        cartpole_ts_model(masspole_interval=(0.1, 0.05))


def _feasible(a: float, tau: int) -> bool:
    try:
        res = synthesize_it2_lmi(textbook_model(a), textbook_controller(), tau=tau,
                                 objective="feasibility", n_random=300, diagnose=False)
    except InfeasibleError:
        return False
    return res.certified


def test_feasibility_is_monotone_in_tau_on_textbook_example():
    grid = TEXTBOOK_SCAN
    f0 = [_feasible(a, 0) for a in grid]
    f3 = [_feasible(a, 3) for a in grid]
    assert any(f0) and not all(f3), "scan must straddle the feasibility boundary"
    assert all(b for a, b in zip(f0, f3, strict=True) if a), "tau=3 must contain tau=0's feasible set"
    assert sum(f3) > sum(f0), "tau=3 should be strictly larger somewhere"


TEXTBOOK_SCAN = [-3.0, -0.5, 1.0, 4.0]


def test_three_rule_model_with_three_rule_controller():
    model = cartpole_ts_model(theta_max=THETA_MAX, masspole_interval=(0.08, 0.12), rules=3)
    ctrl = default_cartpole_controller(THETA_MAX, c=3)
    res = synthesize_it2_lmi(model, ctrl, tau=1, n_random=300, **{k: v for k, v in CP.items() if k != "tau"})
    assert res.G.shape == (3, 1, 4) and res.W.shape == (2, 3, 3, 4, 4)
    assert res.certified, res.recheck.messages
