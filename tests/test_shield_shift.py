"""The x-sliding plan certificate (safety/shield_shift.py): the shift rule by hand, the reduced
bounds, translation invariance on Gymnasium's own CartPole, the artifact field, the shield's
per-row shift and the falsifier through the real shield with starts in S."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from test_shield import core_art, real_art  # noqa: F401  (the session fixtures)
from test_shield_plans import _arrays, _write

from shieldkit.safety.artifact import read_artifact, write_artifact
from shieldkit.safety.plan_bounds import F32_REL
from shieldkit.safety.plans import _obs_rounding, certify_backup_plans
from shieldkit.safety.shield import ShieldFilter
from shieldkit.safety.shield_shift import ShiftRule, shadow_matrix, shift_argmin, sliding_volume
from shieldkit.safety.wrapper import ShieldWrapper
from shieldkit.synthesis.errors import ArtifactError, ConfigError
from shieldkit.synthesis.plant import CartPoleParams
from shieldkit.verify.falsify_shield import falsify_shield, sample_sliding

P_HAND = np.array([[2.0, 1.0, 0, 0], [1.0, 3.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])


# ----------------------------------------------------------------------------- the rule by hand
def test_candidate_is_the_closed_form_argmin_and_is_clipped():
    x = np.array([[1.0, 2.0, 0.0, 0.0]])
    # dV/ds = -2 (P(x - s e1))_0 = 0  <=>  2 (1 - s) + 1 * 2 = 0  <=>  s = 2
    assert shift_argmin(P_HAND, x)[0] == 2.0
    v = [float((x[0] - s * np.eye(4)[0]) @ P_HAND @ (x[0] - s * np.eye(4)[0])) for s in (1.9, 2.0, 2.1)]
    assert v[1] == 10.0 and v[0] > v[1] < v[2]
    assert ShiftRule(P_HAND, 20.0, 1.5, np.zeros(4)).candidate(x)[0] == 1.5  # clipped to s_max
    # the shadow (Schur complement): min_s V(x - s e1) = z^T S z with z = x[1:]
    S = shadow_matrix(P_HAND)
    np.testing.assert_allclose(S, np.diag([2.5, 1.0, 1.0]))
    assert float(x[0, 1:] @ S @ x[0, 1:]) == 10.0


@pytest.mark.parametrize("th,thd,inside", [(0.5, 0.0, True), (0.8, 0.3, True), (0.8, 0.35, False)])
def test_a_shift_is_taken_only_when_the_measured_box_is_inside(th, thd, inside):
    """P = I, c = 1, δ = (0, 0, 0.1, 0.1): the box around y = (0, 0, θ, θ̇) has its worst corner at
    (θ + 0.1, θ̇ + 0.1): (0.9, 0.4) -> V = 0.97 inside, (0.9, 0.45) -> V = 1.0125 outside."""
    rule = ShiftRule(np.eye(4), 1.0, 2.0, [0, 0, 0.1, 0.1])
    X = np.array([[1.5, 0.0, th, thd]])
    s = rule.candidate(X)
    assert s[0] == 1.5
    assert bool(rule.box_inside(X, s)[0]) is inside
    shift = np.array([0.25])
    rule.update(X, shift, np.array([True]))
    assert shift[0] == (1.5 if inside else 0.25)  # refused: the old shift is kept
    shift = np.array([0.25])
    rule.update(X, shift, np.array([False]))  # a running plan (or a first decision) keeps it
    assert shift[0] == 0.25


def test_a_non_finite_measurement_keeps_the_shift():
    rule = ShiftRule(np.eye(4), 1.0, 2.0, np.zeros(4))
    shift = np.array([0.5, 0.5])
    rule.update(np.array([[np.nan, 0, 0, 0], [1.0, 0, 0, 0]]), shift, np.array([True, True]))
    assert shift.tolist() == [0.5, 1.0]


def test_sliding_volume_by_hand_and_by_monte_carlo():
    # P = I, c = 1, s_max = 1: the 4-ball (π²/2) plus a 3-ball (4π/3) swept over a length 2
    assert math.isclose(sliding_volume(np.eye(4), 1.0, 1.0), math.pi**2 / 2 + 2 * 4 * math.pi / 3, rel_tol=1e-12)
    rng = np.random.default_rng(0)
    X, s = sample_sliding(np.eye(4), 1.0, 1.0, 50_000, rng)
    Y = X.copy()
    Y[:, 0] -= s
    assert np.all(np.einsum("ni,ni->n", Y, Y) <= 1.0) and np.all(np.abs(s) <= 1.0)
    box = 2 * 2 * 2 * 2 * (1 + 1)  # the bounding box [±2] x [±1]^3
    U = rng.uniform([-2, -1, -1, -1], [2, 1, 1, 1], (400_000, 4))
    Us = U.copy()
    Us[:, 0] -= np.clip(U[:, 0], -1, 1)
    frac = float((np.einsum("ni,ni->n", Us, Us) <= 1).mean())
    assert abs(frac * box - sliding_volume(np.eye(4), 1.0, 1.0)) < 0.1  # ~ 4 standard errors


# ----------------------------------------------------------------------------- the certificate
def test_the_shifted_certificate_reduces_the_x_bound_and_the_constraint_level():
    """P = diag(1, 1, 100, 1): c_cap = min(x_b² / 1, 0.2095² / 0.01) = 5.76 at s_max = 0 and
    0.6² = 0.36 at s_max = 1.8 (the x bound 2.4 − 1.8); a level above it is refused."""
    P = np.diag([1.0, 1.0, 100.0, 1.0])
    with pytest.raises(ConfigError, match="exceeds the constraint level 0.36"):
        certify_backup_plans(P, c=0.37, cells=4, horizon=1, x_shift_max=1.8)
    res = certify_backup_plans(P, c=0.35, cells=4, horizon=1, max_split=0, decrease_epsilon=0.0, x_shift_max=1.8)
    assert res.region["x_bound"] == pytest.approx(0.6, abs=1e-15) and res.x_shift_max == 1.8
    assert res.summary()["x_shift_max"] == 1.8
    for bad in (-0.1, 2.4, float("nan"), float("inf"), "a"):
        with pytest.raises(ConfigError, match="x_shift_max"):
            certify_backup_plans(P, c=0.35, cells=4, horizon=1, x_shift_max=bad)


def test_the_observation_rounding_of_the_sliding_frame_by_hand():
    Pinv = np.diag([0.25, 1.0, 1.0, 4.0])
    noise = np.array([0.0, 0.0, 0.01, 0.01])
    r0 = _obs_rounding(1.0, Pinv, noise, 0.0, 2.4)
    np.testing.assert_array_equal(r0, F32_REL * (np.array([0.5, 1.0, 1.0, 2.0]) + noise))  # unchanged at s = 0
    r = _obs_rounding(1.0, Pinv, noise, 1.8, 0.6)
    x32 = F32_REL * (1.8 + 0.5)  # |x| <= s_max + S's x extent
    assert r[0] == x32 + 2.0**-52 * (0.6 + x32)  # plus the shield's fl(x̂ − s)
    np.testing.assert_array_equal(r[1:], r0[1:])


# ----------------------------------------------------------------------------- Gymnasium itself
def _gym_run(state, plan, masspole):
    env = gym.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    env.masspole = masspole
    env.total_mass = env.masspole + env.masscart
    env.polemass_length = env.masspole * env.length
    env.state = np.array(state, float)
    traj = []
    for a in plan:
        _, _, term, _, _ = env.step(int(a))
        traj.append(np.array(env.state, float))
        if term:
            break
    return np.array(traj), term


def test_plans_on_shifted_gymnasium_rollouts_keep_the_limits_and_end_in_the_shifted_set(real_art):  # noqa: F811
    art = real_art
    s_max = art.x_shift_max
    assert s_max > 0, "the real artifact must be the default x-sliding certificate (stale test cache?)"
    P, c, d = art.P, art.c_n, art.noise_bound
    rng = np.random.default_rng(3)
    X0, _ = sample_sliding(P, c, 0.0, 150, rng)  # true starts in V(c_n)
    L = np.linalg.cholesky(P)  # a third on its boundary (just inside the shell V = c_n)
    u = rng.normal(size=(50, 4))
    X0[:50] = np.sqrt(c * (1 - 1e-9)) * np.linalg.solve(L.T, (u / np.linalg.norm(u, axis=1, keepdims=True)).T).T
    n_runs = 0
    for x0 in X0:
        m = rng.uniform(0.08, 0.12)
        nz = rng.choice([-1.0, 1.0], 4) * d
        trajs = {}
        for s in (-s_max, 0.0, s_max):
            true = x0 + s * np.eye(4)[0]
            xhat = (true + nz).astype(np.float32).astype(np.float64)
            xhat[0] -= s  # the shield's frame
            cell = int(art.cell_index(xhat[None])[0])
            assert cell >= 0 and art.cell_plan_length[cell] > 0
            plan = art.cell_plan[cell, : art.cell_plan_length[cell]]
            traj, term = _gym_run(true, plan, m)
            assert not term, f"terminated at s = {s}"
            assert np.all(np.abs(traj[:, 0]) <= 2.4) and np.all(np.abs(traj[:, 2]) <= 0.2095)
            end = traj[-1] - s * np.eye(4)[0]
            assert float(end @ P @ end) <= c, f"plan end outside V(c_n) + {s} e1"
            trajs[s] = (cell, traj - s * np.eye(4)[0][None])
        n_runs += 1
        # translation invariance measured: the same cell and the same trajectory up to rounding
        if trajs[-s_max][0] == trajs[0.0][0] == trajs[s_max][0]:
            for s in (-s_max, s_max):
                np.testing.assert_allclose(trajs[s][1], trajs[0.0][1], rtol=0, atol=1e-12)
    assert n_runs == 150


# ----------------------------------------------------------------------------- artifact
def _sliding_write(tmp, s, cert_s=None, name="p", **over):
    _, _, arrays = _arrays()
    cert = {"plans": {"certified": True, "x_shift_max": s if cert_s is None else cert_s}}
    return _write(tmp, arrays, name=name, **over) if s is None else write_artifact(
        tmp / name, arrays, **_fields(cert, plans_x_shift_max=s))


def _fields(cert, **over):
    from test_shield import _base_fields

    backup = {"kind": "plan-table", "table": "cell_backup", "plan_horizon": 4, "action_map": {"0": -10.0, "1": 10.0}}
    return _base_fields(1e9, backup=backup, action_space={"kind": "discrete", "n": 2}, certificate=cert, **over)


def test_artifact_round_trip_and_old_artifacts_read_as_zero(tmp_path):
    art = read_artifact(_sliding_write(tmp_path, 1.5))
    assert art.x_shift_max == 1.5 and ShieldFilter(art).x_shift_max == 1.5
    old = _sliding_write(tmp_path, None, name="old")
    raw = json.loads((old / "manifest.json").read_text())
    raw.pop("plans_x_shift_max", None)  # as written before the field existed
    (old / "manifest.json").write_text(json.dumps(raw))
    a0 = read_artifact(old)  # the digest leaves the field out at 0: it still verifies
    assert a0.x_shift_max == 0.0 and ShieldFilter(a0).x_shift_max == 0.0


@pytest.mark.parametrize("s,cert_s,msg", [
    (-0.5, None, "plans_x_shift_max"),
    (2.4, None, "below the plant's x_threshold"),
    (1.5, 1.0, "exceeds the shift the plans certify"),
])
def test_inconsistent_shift_is_refused(tmp_path, s, cert_s, msg):
    with pytest.raises(ArtifactError, match=msg) as exc:
        _sliding_write(tmp_path, s, cert_s)
    assert "manifest.plans_x_shift_max" in str(exc.value)


def test_non_finite_shift_is_refused_on_read(tmp_path):
    d = _sliding_write(tmp_path, 1.0)
    raw = (d / "manifest.json").read_text().replace('"plans_x_shift_max": 1.0', '"plans_x_shift_max": Infinity')
    (d / "manifest.json").write_text(raw)
    with pytest.raises(ArtifactError, match="manifest.plans_x_shift_max"):
        read_artifact(d)


# ----------------------------------------------------------------------------- the shield
def test_shield_shift_switches_holds_during_plans_and_resets(core_art):  # noqa: F811
    art = core_art  # the core's shift rule (with the layer, a row outside K takes T's plan)
    assert art.x_shift_max > 0
    sh = ShieldFilter(art)
    x = np.array([1.5, 0.0, 0.0, 0.0], np.float32)
    sh.reset()
    sh.filter(x, 0)  # an episode's first decision: s stays 0 (the reset box is centred there)
    assert sh.shift == 0.0
    while sh.plan_running:
        sh.filter(x, 0)
    sh.filter(x, 0)
    assert sh.shift == pytest.approx(1.5, abs=1e-6)
    sh.reset()
    assert sh.shift == 0.0
    with pytest.raises(ConfigError, match="plans_x_shift_max"):
        sh.set_shift(art.x_shift_max + 0.1)
    sh.set_shift(-1.0)
    assert sh.shift == -1.0
    # batch: reset rows drop their shift; a running plan's shift does not move
    X = np.repeat(np.array([[1.0, 0.0, 0.0, 0.0]]), 3, axis=0)
    sh.set_shift_batch(np.array([1.0, 1.0, 1.0]))
    _, rec = sh.filter_batch(X + [[0.2, 0, 0, 0]], np.zeros(3, int), reset=np.array([False, True, False]))
    assert rec["shift"][1] == 0.0 and rec["shift"][0] == pytest.approx(1.2, abs=1e-6)
    sh.reset_batch()
    assert np.all(sh._planN.shift == 0.0)


def test_the_shift_is_fixed_while_a_plan_runs(real_art):  # noqa: F811
    sh = ShieldFilter(real_art)
    rng = np.random.default_rng(0)
    X, s = sample_sliding(real_art.P, real_art.c_n, real_art.x_shift_max, 2000, rng)
    sh.set_shift_batch(s)
    prev = s.copy()
    n_plan = 0
    for _ in range(20):
        _, rec = sh.filter_batch(X + rng.uniform(-1, 1, X.shape) * real_art.noise_bound, np.ones(len(X), int))
        plan = rec["reason"] == "backup_plan"
        n_plan += int(plan.sum())
        np.testing.assert_array_equal(rec["shift"][plan], prev[plan])
        prev = rec["shift"]
    assert n_plan > 0


def test_wrapper_on_the_sliding_artifact_passes_check_env(real_art):  # noqa: F811
    env = ShieldWrapper(gym.make("CartPole-v1").unwrapped, real_art)
    check_env(env, skip_render_check=True)
    env.reset(seed=0)
    _, _, _, _, info = env.step(0)
    assert "shield_shift" in info


# ----------------------------------------------------------------------------- falsification
@pytest.mark.parametrize("agent,noise", [("backup", "uniform"), ("random", "uniform"), ("adversarial", "vertex")])
def test_falsify_through_the_real_shield_from_starts_in_the_sliding_set(real_art, agent, noise):  # noqa: F811
    rep = falsify_shield(real_art, agent=agent, n_starts=10_000, horizon=60, seed=5, noise_mode=noise)
    assert rep.n_terminated == 0 and rep.n_decision_exits == 0 and rep.n_outside_decisions == 0
    assert rep.n_decrease_violations == 0 and rep.sound
    assert rep.max_v_ratio_decisions <= 1.0


def test_the_sampled_starts_cover_the_sliding_set(real_art):  # noqa: F811
    rng = np.random.default_rng(1)
    X, s = sample_sliding(real_art.P, real_art.c_n, real_art.x_shift_max, 10_000, rng)
    b0 = math.sqrt(real_art.c_n * np.linalg.inv(real_art.P)[0, 0])
    # |x| > 1 is most of S: 2 s_max of the length 2 s_max + (E's x chord) is shadow-swept
    assert (np.abs(X[:, 0]) > 1.0).mean() > 0.4 and np.abs(X[:, 0]).max() > real_art.x_shift_max
    assert np.abs(X[:, 0]).max() <= real_art.x_shift_max + b0
    assert CartPoleParams().x_threshold > real_art.x_shift_max + b0  # S ⊆ R along x


def test_the_single_row_rule_equals_the_batch_rule(real_art):  # noqa: F811
    """apply1 (plain Python, filter's path) and update (numpy, filter_batch's) take the same switches,
    also for measurements whose box is close to V(c_n)'s boundary."""
    rule = ShiftRule.from_artifact(real_art)
    rng = np.random.default_rng(4)
    X, s = sample_sliding(real_art.P, real_art.c_n, real_art.x_shift_max, 4000, rng)
    X = np.concatenate([X, X * 1.02, X * 0.99])  # inside, just outside, just inside
    cur = rng.uniform(-1, 1, len(X))
    batch = cur.copy()
    rule.update(X, batch, np.ones(len(X), bool))
    single = np.array([rule._switch1(x.tolist(), c) for x, c in zip(X, cur, strict=True)])
    np.testing.assert_array_equal(single, batch)
    assert 0.05 < float((batch == cur).mean()) < 0.95  # both outcomes occur


def test_the_direct_plan_test_runs_shifted_starts(real_art):  # noqa: F811
    from shieldkit.verify.falsify_plant import falsify_plan_decrease

    r = falsify_plan_decrease(real_art, n_starts=5000, seed=2, noise_mode="vertex")
    assert r["x_shift_max"] == real_art.x_shift_max > 0
    assert r["sound"] and r["n_terminated"] == 0 and r["n_outside_set"] == 0 and r["n_without_plan"] == 0
