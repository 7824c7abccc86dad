"""Backup-plan certificate (safety/plans.py): soundness tried by simulation, bad input."""

import numpy as np
import pytest

from shieldkit.safety.plans import certify_backup_plans, sequences
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
from shieldkit.synthesis.plan_lyapunov import select_plan_lyapunov
from shieldkit.synthesis.plant import NOMINAL, is_terminal, linearize_upright, step
from shieldkit.verify.falsify import sample_ellipsoid

BOX = {"masspole": (0.08, 0.12)}
NOISE = np.array([0.0, 0.0, 0.01, 0.01])


@pytest.fixture(scope="module")
def cert():
    A, B = linearize_upright(NOMINAL)
    P = lqr_design(A, B, np.array(SAMPLED_LOOP_Q), SAMPLED_LOOP_R).P
    return certify_backup_plans(P, cells=8, horizon=4, param_box=BOX, noise=NOISE, level_fractions=(0.7,),
                                n_workers=1, max_split=1)


def _starts_in_planned_cells(cert, n, seed):
    rng = np.random.default_rng(seed)
    X = sample_ellipsoid(cert.P, cert.c_tried, n, rng)
    M = X + rng.uniform(-1, 1, X.shape) * cert.noise
    cell = cert.cell_of(M)
    assert np.all(cell >= 0), "the grid must cover every measurement of a state of V(c)"
    assert np.all(cert.needed[cell]), "every measured cell of a state of V(c) must be marked needed"
    return X, cell, rng


def test_plans_exist_and_are_padded(cert):
    assert cert.n_needed > 0
    has = cert.plan_length > 0
    assert has.sum() > 0.5 * cert.n_needed  # most cells have a plan even on this coarse grid
    L = cert.plan_length[has]
    P_ = cert.plan[has]
    assert np.all(P_[np.arange(P_.shape[1])[None, :] < L[:, None]] >= 0)
    assert np.all(P_[np.arange(P_.shape[1])[None, :] >= L[:, None]] == -1)
    assert np.all(cert.plan_length[~cert.needed] == 0)


def test_plans_return_to_the_safe_set_without_termination(cert):
    """Open-loop plan from true starts in V(c), measured with noise, random true pole mass."""
    X, cell, rng = _starts_in_planned_cells(cert, 40_000, seed=1)
    sel = cert.plan_length[cell] > 0
    X, cell = X[sel], cell[sel]
    mass = rng.uniform(*BOX["masspole"], X.shape[0])
    plans, lengths = cert.plan[cell], cert.plan_length[cell]
    x = X.copy()
    for j in range(cert.horizon):
        run = lengths > j
        f = cert.forces[np.maximum(plans[:, j], 0)]
        x = np.where(run[:, None], step(x, f, NOMINAL, masspole=mass), x)
        assert not np.any(is_terminal(x, NOMINAL) & run), "a certified plan terminated mid-plan"
    v = np.einsum("ni,ij,nj->n", x, cert.P, x) / cert.c_tried
    assert v.max() <= 1.0, f"a certified plan ended outside V(c): V/c = {v.max():.4f}"


def test_one_step_bits_keep_the_state_in_the_safe_set(cert):
    X, cell, rng = _starts_in_planned_cells(cert, 40_000, seed=2)
    mass = rng.uniform(*BOX["masspole"], X.shape[0])
    for a in range(cert.forces.size):
        sel = cert.one_step[cell, a]
        assert sel.any()
        x1 = step(X[sel], cert.forces[a], NOMINAL, masspole=mass[sel])
        v = np.einsum("ni,ij,nj->n", x1, cert.P, x1) / cert.c_tried
        assert v.max() <= 1.0


def test_the_simulation_catches_a_broken_table(cert):
    """The checks above can fail: with every plan's actions mirrored (0 <-> 1) plans break."""
    X, cell, rng = _starts_in_planned_cells(cert, 40_000, seed=3)
    sel = cert.plan_length[cell] > 0
    X, cell = X[sel], cell[sel]
    mass = rng.uniform(*BOX["masspole"], X.shape[0])
    plans, lengths = 1 - cert.plan[cell], cert.plan_length[cell]
    x = X.copy()
    for j in range(cert.horizon):
        run = lengths > j
        x = np.where(run[:, None], step(x, cert.forces[np.clip(plans[:, j], 0, 1)], NOMINAL, masspole=mass), x)
    v = np.einsum("ni,ij,nj->n", x, cert.P, x) / cert.c_tried
    assert v.max() > 1.0


def test_sequences_are_shortest_first():
    s = sequences(2, 3)
    assert s[:2] == [(0,), (1,)] and len(s) == 2 + 4 + 8 and all(len(a) <= len(b) for a, b in zip(s, s[1:], strict=False))


@pytest.mark.parametrize("kw, field", [({"horizon": 0}, "horizon"), ({"c": 1e6}, "c"), ({"forces": []}, "forces")])
def test_bad_arguments_name_the_field(kw, field):
    A, B = linearize_upright(NOMINAL)
    P = lqr_design(A, B, np.array(SAMPLED_LOOP_Q), SAMPLED_LOOP_R).P
    with pytest.raises(ConfigError, match=field):
        certify_backup_plans(P, cells=4, **kw)


def test_select_plan_lyapunov_is_seeded_spd_and_not_worse_than_its_start():
    A, B = linearize_upright(NOMINAL)
    P0 = lqr_design(A, B, np.array(SAMPLED_LOOP_Q), SAMPLED_LOOP_R).P
    kw = dict(param_box=BOX, noise=NOISE, n_samples=1000, maxiter=150, restarts=2, seed=3)
    P1, rec1 = select_plan_lyapunov(P0, **kw)
    P2, rec2 = select_plan_lyapunov(P0, **kw)
    np.testing.assert_array_equal(P1, P2)
    assert np.linalg.eigvalsh(P1).min() > 0
    assert rec1["worst_ratio_fresh"] <= rec1["start_worst_ratio_fresh"]
