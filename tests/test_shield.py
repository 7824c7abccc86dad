"""Runtime shield, its Gymnasium wrapper, and the continuous projection."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shieldkit.safety.artifact import pack_admissible, read_artifact, write_artifact
from shieldkit.safety.grid import Grid
from shieldkit.safety.shield import (
    REASONS,
    ShieldFilter,
    ShieldRecord,
    admissible_interval,
    cartpole_affine,
    project_interval,
    project_qp,
)
from shieldkit.safety.wrapper import ShieldWrapper
from shieldkit.synthesis.errors import ArtifactError
from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
from shieldkit.synthesis.plant import NOMINAL, action_to_force, linearize_upright, step

LO = np.array([-2.4, -3.0, -0.21, -3.0])
HI = -LO


def _lqr(Q=SAMPLED_LOOP_Q, R=SAMPLED_LOOP_R):
    A, B = linearize_upright()
    return lqr_design(A, B, Q, R)


def _base_fields(c_n, **over):
    f = dict(
        plant={"name": "cartpole", "parameters": NOMINAL.as_dict()},
        uncertainty={"masspole": (0.08, 0.12)},
        c_n=c_n,
        c_0=c_n / 10,
        lipschitz={"L_v": 1.0},
        solver={"name": "python-control care", "status": "optimal"},
        certificate={"synthetic": True},
    )
    f.update(over)
    return f


def synthetic_discrete(tmp, shape=(5, 5, 9, 9), noise=(0.0, 0.0, 0.0, 0.0), name="d", with_upper=True):
    """Hand-made discrete tables from the nominal model at cell centres (not a certificate)."""
    lq = _lqr()
    grid = Grid(lo=LO, hi=HI, shape=shape)
    centers = grid.centers(np.arange(grid.n_cells))
    V = np.einsum("ni,ij,nj->n", centers, lq.P, centers)
    c_n = float(np.quantile(V, 0.25))
    nxt = np.stack([step(centers, action_to_force(np.full(grid.n_cells, a))) for a in (0, 1)], 1)
    vn = np.einsum("nki,ij,nkj->nk", nxt, lq.P, nxt)
    adm = vn <= c_n
    backup = np.where(adm.any(1), np.argmin(vn, 1), -1).astype(np.int8)
    backup[V > 3 * c_n] = -1
    arrays = {
        "P": lq.P, "K": lq.K, **grid.to_arrays(), "noise_bound": np.asarray(noise, float),
        "cell_backup": backup, "cell_admissible": pack_admissible(adm),
        "cell_admissible_decrease": pack_admissible(vn <= V[:, None] * 0.9),
    }
    if with_upper:
        arrays["cell_upper_next_v"] = vn
    fields = _base_fields(
        c_n, backup={"kind": "table", "table": "cell_backup", "action_map": {"0": -10.0, "1": 10.0}},
        action_space={"kind": "discrete", "n": 2},
    )
    return write_artifact(tmp / name, arrays, **fields)


def synthetic_continuous(tmp, shape=(5, 5, 7, 7), noise=(0.0, 0.0, 0.0, 0.0), name="c", radius_scale=1.5):
    """Continuous artifact: LQR P/K, c_n inside the constraint box, per-cell radius by sampling."""
    lq = _lqr(Q=(1.0, 1.0, 10.0, 1.0), R=0.1)
    P, K = lq.P, lq.K
    Pinv = np.linalg.inv(P)
    # largest level whose ellipsoid fits |x| <= 2.4 and |theta| <= 0.2095
    c_n = 0.8 * min(2.4**2 / Pinv[0, 0], 0.2095**2 / Pinv[2, 2])
    grid = Grid(lo=LO, hi=HI, shape=shape)
    rng = np.random.default_rng(0)
    S = 24
    flat = np.repeat(np.arange(grid.n_cells), S)
    xh = grid.centers(flat) + rng.uniform(-1, 1, (flat.size, 4)) * grid.half_widths
    xt = xh + rng.uniform(-1, 1, xh.shape) * np.asarray(noise)
    mp = rng.uniform(0.08, 0.12, flat.size)
    a, b = cartpole_affine(xh, NOMINAL.as_dict())
    err = np.zeros(flat.size)
    for u in (-10.0, 10.0):
        d = step(xt, np.full(flat.size, u), masspole=mp) - (a + b * u)
        err = np.maximum(err, np.sqrt(np.einsum("ni,ij,nj->n", d, P, d)))
    r = radius_scale * np.max(err.reshape(grid.n_cells, S), axis=1)
    arrays = {"P": P, "K": K, **grid.to_arrays(), "noise_bound": np.asarray(noise, float),
              "cell_radius": r}
    fields = _base_fields(
        c_n, backup={"kind": "lqr"},
        action_space={"kind": "continuous", "low": [-10.0], "high": [10.0]},
        decrease_margin=0.0,
    )
    return write_artifact(tmp / name, arrays, **fields)


@pytest.fixture(scope="module")
def tmp_mod(tmp_path_factory):
    return tmp_path_factory.mktemp("shield")


@pytest.fixture(scope="module")
def disc(tmp_mod):
    return read_artifact(synthetic_discrete(tmp_mod))


@pytest.fixture(scope="module")
def cont(tmp_mod):
    return read_artifact(synthetic_continuous(tmp_mod))


# --------------------------------------------------------------------------- discrete filter

state_st = st.tuples(*[st.floats(float(lo) * 1.05, float(hi) * 1.05, allow_nan=False)
                       for lo, hi in zip(LO, HI, strict=True)])


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(x=state_st, a=st.integers(0, 1), mode=st.sampled_from(["invariance", "decrease"]))
def test_admissible_proposal_is_never_changed(disc, x, a, mode):
    f = ShieldFilter(disc, mode=mode)
    x = np.array(x)
    ex, rec = f.filter(x, a)
    assert isinstance(rec, ShieldRecord) and rec.reason in REASONS
    assert ex in (0, 1) and rec.executed == ex and rec.proposed == a
    mask = disc.admissible_mask(x[None], mode)[0]
    inside = disc.in_safe_set(x[None])[0] and disc.arrays["cell_backup"][disc.grid.cell_index(x)] >= 0
    if inside and mask[a]:
        assert ex == a and not rec.intervened and not rec.backup_used and rec.reason == "admissible"
    elif inside and mask.any():
        assert mask[ex] and rec.reason == "alternative" and rec.intervened
    elif inside:
        assert rec.reason == "backup" and rec.backup_used
    else:
        assert rec.reason == "outside_certificate" and rec.backup_used
        assert ex == disc.backup_action(x[None]).action[0]
    # the vectorized path agrees exactly
    exb, recb = f.filter_batch(x[None], np.array([a]))
    assert exb[0] == ex and recb["reason"][0] == rec.reason
    assert recb["intervened"][0] == rec.intervened and recb["backup_used"][0] == rec.backup_used
    assert (math.isnan(rec.margin) and math.isnan(recb["margin"][0])) or recb["margin"][0] == rec.margin


junk_st = st.one_of(
    st.none(), st.text(max_size=3), st.integers(-10**20, 10**20), st.floats(),
    st.lists(st.floats(), max_size=6), st.lists(st.one_of(st.floats(), st.text(max_size=2)), min_size=4, max_size=4),
    st.builds(lambda v: np.asarray(v, np.float32), st.lists(st.floats(width=32), min_size=4, max_size=4)),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(obs=junk_st, a=st.one_of(junk_st, st.integers(-3, 3), st.booleans()))
def test_filter_never_raises(disc, cont, obs, a):
    ex, rec = ShieldFilter(disc).filter(obs, a)
    assert ex in (0, 1) and rec.reason in REASONS
    ex, rec = ShieldFilter(cont).filter(obs, a)
    assert ex.shape == (1,) and np.all(np.isfinite(ex)) and -10 <= ex[0] <= 10 and rec.reason in REASONS


def test_single_and_batch_agree_on_many_states(disc):
    rng = np.random.default_rng(1)
    X = rng.uniform(LO * 1.1, HI * 1.1, (4000, 4))
    X[::97] = np.nan
    X[5, 2] = np.inf
    A = rng.integers(0, 2, len(X))
    A[7] = 5  # malformed proposal
    for mode in ("invariance", "decrease"):
        f = ShieldFilter(disc, mode=mode)
        exb, recb = f.filter_batch(X, A)
        single = [f.filter(X[i], A[i]) for i in range(len(X))]
        np.testing.assert_array_equal(exb, [s[0] for s in single])
        assert list(recb["reason"]) == [s[1].reason for s in single]
        np.testing.assert_array_equal(recb["intervened"], [s[1].intervened for s in single])
        np.testing.assert_array_equal(recb["backup_used"], [s[1].backup_used for s in single])
        np.testing.assert_array_equal(recb["margin"], [s[1].margin for s in single])
        assert set(recb["reason"]) >= {"admissible", "outside_certificate", "nan_observation"}


def test_pure_python_cell_index_equals_grid(disc):
    f = ShieldFilter(disc)
    g = disc.grid
    rng = np.random.default_rng(2)
    # cell faces exactly, the box faces, and random points
    pts = [g.lo, g.hi, (g.lo + g.hi) / 2]
    for k in range(4):
        for j in range(int(g.shape[k]) + 1):
            p = (g.lo + g.hi) / 2
            p[k] = g.lo[k] + j * g.spacing[k]
            pts.append(p)
    pts = np.vstack([np.array(pts), rng.uniform(LO * 1.2, HI * 1.2, (2000, 4))])
    for p in pts:
        assert f._cell4(*p.tolist()) == g.cell_index(p)
    # the unrolled 4-d fast path (ndarray input) agrees with the vectorized path on faces too
    exb, recb = f.filter_batch(pts, np.zeros(len(pts), int))
    for i, p in enumerate(pts):
        ex, rec = f.filter(p, 0)
        assert ex == exb[i] and rec.reason == recb["reason"][i]


@pytest.mark.parametrize(
    "obs",
    [
        np.array([np.nan, 0, 0, 0]),
        np.array([0, 0, np.inf, 0]),
        np.array([0, -np.inf, 0, np.nan], dtype=np.float32),
        np.zeros(3),
        None,
        "garbage",
        np.zeros((2, 4)),
        np.array(["a", "b", "c", "d"]),
        np.array(["a", 1, 2, 3], dtype=object),
        np.array([1j, 0, 0, 0]),
    ],
)
def test_nan_or_malformed_observation_uses_backup_without_raising(disc, obs):
    f = ShieldFilter(disc)
    for a in (0, 1, 7, None, np.array([1])):
        ex, rec = f.filter(obs, a)
        assert ex in (0, 1)
        assert rec.reason == "nan_observation" and rec.backup_used and math.isnan(rec.margin)


def test_nan_batch_rows_flagged(disc):
    f = ShieldFilter(disc)
    X = np.zeros((3, 4))
    X[1, 0] = np.nan
    X[2, 3] = -np.inf
    ex, rec = f.filter_batch(X, [1, 1, 0])
    assert list(rec["reason"][1:]) == ["nan_observation"] * 2
    assert rec["backup_used"][1:].all() and set(ex.tolist()) <= {0, 1}
    ex, rec = f.filter_batch(np.zeros((2, 3)), [1, 0])  # wrong width: all rows flagged
    assert list(rec["reason"]) == ["nan_observation"] * 2


def _modified(art, path, **arrays_changes):
    arrays = {k: np.array(v) for k, v in art.arrays.items()}
    for k, fn in arrays_changes.items():
        fn(arrays[k])
    fields = art.manifest.model_dump()
    for k in ("arrays", "schema_version", "toolkit_version", "created"):
        fields.pop(k)
    return read_artifact(write_artifact(path, arrays, **fields))


def test_outside_safe_set_flagged(disc, tmp_path):
    centers = disc.grid.centers(np.arange(disc.grid.n_cells))
    c = int(np.flatnonzero(disc.V(centers) > 1.5 * disc.c_n)[0])

    def certify(t):
        t[c] = 0

    def allow(t):
        t[c] = 3

    art = _modified(disc, tmp_path / "o", cell_backup=certify, cell_admissible=allow)
    f = ShieldFilter(art)
    x = centers[c]
    assert disc.grid.cell_index(x) >= 0 and not disc.in_safe_set(x[None])[0]
    for a in (0, 1):
        ex, rec = f.filter(x, a)
        assert rec.reason == "outside_certificate" and rec.backup_used
    ex, rec = f.filter(np.array([5.0, 0, 0, 0]), 0)  # off the grid
    assert rec.reason == "outside_certificate" and ex == disc.backup_action(np.array([[5.0, 0, 0, 0]])).action[0]


def test_uncertified_cell_is_outside_even_if_bits_set(tmp_path):
    d = synthetic_discrete(tmp_path)
    art = read_artifact(d)
    arrays = {k: np.array(v) for k, v in art.arrays.items()}
    x = np.array([0.0, 0.0, 0.001, 0.0])
    c = art.grid.cell_index(x)
    arrays["cell_backup"][c] = -1
    arrays["cell_admissible"][c] = 3
    fields = art.manifest.model_dump()
    for k in ("arrays", "schema_version", "toolkit_version", "created"):
        fields.pop(k)
    art2 = read_artifact(write_artifact(tmp_path / "u", arrays, **fields))
    ex, rec = ShieldFilter(art2).filter(x, 0)
    assert rec.reason == "outside_certificate"
    lin = 1 if art2.K[0] @ x >= 0 else 0
    assert ex == lin


def test_alternative_uses_best_margin_and_backup_when_none(disc):
    f = ShieldFilter(disc)
    up = disc.arrays["cell_upper_next_v"]
    bits = disc.arrays["cell_admissible"]
    tab = disc.arrays["cell_backup"]
    centers = disc.grid.centers(np.arange(disc.grid.n_cells))
    inside = disc.in_safe_set(centers) & (tab >= 0)
    one = np.flatnonzero(inside & (bits == 1))  # only action 0 admissible
    none = np.flatnonzero(inside & (bits == 0))
    assert one.size
    ex, rec = f.filter(centers[one[0]], 1)
    assert ex == 0 and rec.reason == "alternative" and rec.intervened and not rec.backup_used
    assert rec.margin == pytest.approx(disc.c_n - up[one[0], 0])
    for c in none[:5]:
        ex, rec = f.filter(centers[c], 0)
        assert rec.reason == "backup" and ex == tab[c] and rec.backup_used


def test_noise_bound_is_consumed(tmp_path):
    a0 = read_artifact(synthetic_discrete(tmp_path, name="n0"))
    a1 = read_artifact(synthetic_discrete(tmp_path, noise=(0.0, 0.0, 0.05, 0.02), name="n1"))
    f0, f1 = ShieldFilter(a0), ShieldFilter(a1)
    assert f0.v_outside == pytest.approx(a0.c_n)
    e = np.array([0, 0, 0.05, 0.02])
    rad = max(math.sqrt(s @ a1.P @ s) for s in (e, e * [1, 1, 1, -1]))
    assert f1.noise_radius == pytest.approx(rad)
    assert f1.v_outside == pytest.approx((math.sqrt(a1.c_n) + rad) ** 2)
    # a measured state just beyond V(c_n) in a certified cell: flagged only without noise
    centers = a1.grid.centers(np.arange(a1.grid.n_cells))
    v = a1.V(centers)
    cand = np.flatnonzero((v > a1.c_n) & (v < f1.v_outside))
    assert cand.size
    c = int(cand[0])

    def certify(t):
        t[c] = 0

    def allow(t):
        t[c] = 3

    a0 = _modified(a0, tmp_path / "m0", cell_backup=certify, cell_admissible=allow)
    a1 = _modified(a1, tmp_path / "m1", cell_backup=certify, cell_admissible=allow)
    f0, f1 = ShieldFilter(a0), ShieldFilter(a1)
    x = centers[c]
    assert f0.filter(x, 0)[1].reason == "outside_certificate"
    assert f1.filter(x, 0)[1].reason != "outside_certificate"


def test_margin_nan_without_upper_table(tmp_path):
    art = read_artifact(synthetic_discrete(tmp_path, with_upper=False))
    ex, rec = ShieldFilter(art).filter(np.zeros(4), 1)
    assert math.isnan(rec.margin)


def test_decrease_mode_needs_table(tmp_path, disc):
    art = read_artifact(synthetic_discrete(tmp_path))
    arrays = {k: np.array(v) for k, v in art.arrays.items()}
    arrays.pop("cell_admissible_decrease")
    fields = art.manifest.model_dump()
    for k in ("arrays", "schema_version", "toolkit_version", "created"):
        fields.pop(k)
    art2 = read_artifact(write_artifact(tmp_path / "nodec", arrays, **fields))
    ShieldFilter(art2)  # invariance fine
    with pytest.raises(ArtifactError, match="cell_admissible_decrease"):
        ShieldFilter(art2, mode="decrease")


def test_from_artifact_path_and_refusal(tmp_path):
    d = synthetic_discrete(tmp_path)
    assert ShieldFilter.from_artifact(d).discrete
    (d / "manifest.json").write_text("{}")
    with pytest.raises(ArtifactError):
        ShieldFilter.from_artifact(d)


# --------------------------------------------------------------------------- wrapper


def test_wrapper_passes_check_env(disc):
    check_env(ShieldWrapper(gym.make("CartPole-v1").unwrapped, disc), skip_render_check=True)
    check_env(ShieldWrapper(gym.make("CartPole-v1"), disc, expose_executed=True), skip_render_check=True)


def test_wrapper_info_and_executed(disc):
    env = ShieldWrapper(gym.make("CartPole-v1"), disc, expose_executed=True)
    obs, _ = env.reset(seed=0)
    for t in range(50):
        a = t % 2
        expected, _ = env.shield.filter(obs, a)
        obs, r, term, trunc, info = env.step(a)
        rec = info["shield"]
        assert isinstance(rec, ShieldRecord) and rec.proposed == a
        assert info["executed_action"] == rec.executed == expected
        if term or trunc:
            break
    assert env.n_steps > 0 and 0 <= env.intervention_rate <= 1


class _NaNObs(gym.ObservationWrapper):
    def __init__(self, env, every=5):
        super().__init__(env)
        self.t = 0
        self.every = every

    def observation(self, obs):
        self.t += 1
        return np.full_like(obs, np.nan) if self.t % self.every == 0 else obs


def test_wrapper_never_raises_on_nan_observation(disc):
    env = ShieldWrapper(_NaNObs(gym.make("CartPole-v1")), disc)
    env.reset(seed=1)
    reasons = set()
    for _ in range(30):
        _, _, term, trunc, info = env.step(0)
        reasons.add(info["shield"].reason)
        if term or trunc:
            env.reset()
    assert "nan_observation" in reasons


class _Obs3(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
    action_space = gym.spaces.Discrete(2)


def test_wrapper_refuses_mismatched_artifact(tmp_path, disc, cont):
    from shieldkit.safety.variants import CONTINUOUS_ID, ParameterMismatch

    with pytest.raises(ArtifactError, match="continuous"):
        ShieldWrapper(gym.make("CartPole-v1"), cont)
    with pytest.raises(ArtifactError, match="discrete"):
        ShieldWrapper(gym.make(CONTINUOUS_ID), disc)
    with pytest.raises(ArtifactError, match="observation space"):
        ShieldWrapper(_Obs3(), disc)
    with pytest.raises(ArtifactError, match=r"uncertainty.masspole"):
        ShieldWrapper(ParameterMismatch(gym.make("CartPole-v1"), masspole=0.5), disc)
    ShieldWrapper(ParameterMismatch(gym.make("CartPole-v1"), masspole=0.5), disc, check_plant=False)
    ShieldWrapper(ParameterMismatch(gym.make("CartPole-v1"), masspole=0.11), disc)
    with pytest.raises(ArtifactError, match="force"):
        ShieldWrapper(ParameterMismatch(gym.make("CartPole-v1"), force_gain=1.5), disc)
    env = gym.make("CartPole-v1")
    env.unwrapped.tau = 0.01
    with pytest.raises(ArtifactError, match="tau"):
        ShieldWrapper(env, disc)
    d = synthetic_discrete(tmp_path)
    raw = bytearray((d / "arrays.npz").read_bytes())
    raw[-200] ^= 0xFF
    (d / "arrays.npz").write_bytes(bytes(raw))
    with pytest.raises(ArtifactError):
        ShieldWrapper(gym.make("CartPole-v1"), d)


def test_random_agent_through_wrapper(disc):
    env = ShieldWrapper(gym.make("CartPole-v1"), disc)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=3)
    steps = 0
    for _ in range(300):
        obs, r, term, trunc, info = env.step(int(rng.integers(2)))
        steps += 1
        if term or trunc:
            obs, _ = env.reset()
    assert env.n_steps == steps and env.n_interventions > 0


def test_sb3_dqn_learns_through_wrapper_unchanged(disc):
    import torch
    from stable_baselines3 import DQN

    torch.set_num_threads(1)
    env = ShieldWrapper(gym.make("CartPole-v1"), disc)
    model = DQN("MlpPolicy", env, learning_starts=100, buffer_size=1000, train_freq=4,
                policy_kwargs={"net_arch": [32]}, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=500)
    assert env.n_steps >= 500
    a, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert int(a) in (0, 1)


# --------------------------------------------------------------------------- continuous


def test_affine_model_equals_plant_step():
    rng = np.random.default_rng(3)
    X = rng.uniform(LO, HI, (200, 4))
    a, b = cartpole_affine(X, NOMINAL.as_dict())
    for u in (-10.0, -3.3, 0.0, 7.0):
        np.testing.assert_allclose(a + b * u, step(X, np.full(200, u)), rtol=0, atol=1e-12)


def _random_case(rng):
    L = rng.normal(size=(4, 4))
    P = L @ L.T + 0.1 * np.eye(4)
    a = rng.normal(size=4)
    b = rng.normal(size=4)
    rho = abs(rng.normal()) * math.sqrt(a @ P @ a) * rng.uniform(0.3, 1.5)
    return P, a, b, rho, rng.uniform(-20, 20)


def test_interval_matches_brute_force():
    rng = np.random.default_rng(4)
    us = np.linspace(-10, 10, 20001)
    for _ in range(200):
        P, a, b, rho, _ = _random_case(rng)
        iv = admissible_interval(a, b, P, rho, -10, 10)
        nx = a[None] + us[:, None] * b[None]
        ok = np.einsum("ni,ij,nj->n", nx, P, nx) <= rho**2
        if iv is None:
            assert not ok[1:-1].any()
        else:
            assert ok.any()
            h = us[1] - us[0]
            assert us[ok].min() == pytest.approx(iv[0], abs=2 * h)
            assert us[ok].max() == pytest.approx(iv[1], abs=2 * h)


def test_closed_form_projection_equals_cvxpy():
    rng = np.random.default_rng(5)
    n_feasible = n_proj = 0
    for _ in range(40):
        P, a, b, rho, uh = _random_case(rng)
        cf = project_interval(uh, a, b, P, rho, -10, 10)
        qp = project_qp(uh, a, b[:, None], P, rho, -10, 10)
        if cf is None:
            assert qp is None
            continue
        n_feasible += 1
        n_proj += cf != uh
        assert qp is not None
        assert float(qp[0]) == pytest.approx(cf, abs=1e-5)
    assert n_feasible >= 10 and n_proj >= 5


def test_continuous_filter_keeps_or_projects(cont):
    f = ShieldFilter(cont)
    rng = np.random.default_rng(6)
    X = rng.uniform(LO, HI, (3000, 4)) * 0.3
    U = rng.uniform(-10, 10, (3000, 1))
    exb, recb = f.filter_batch(X, U)
    reasons = set(recb["reason"])
    assert {"admissible", "alternative"} <= reasons
    r = cont.arrays["cell_radius"]
    for i in range(0, 3000, 7):
        ex, rec = f.filter(X[i], U[i])
        assert rec.reason == recb["reason"][i]
        np.testing.assert_allclose(ex, exb[i], atol=1e-9)
        assert -10 <= ex[0] <= 10
        if rec.reason in ("admissible", "alternative"):
            a, b = cartpole_affine(X[i][None], NOMINAL.as_dict())
            nx = a[0] + b[0] * ex[0]
            bound = (math.sqrt(nx @ cont.P @ nx) + r[cont.grid.cell_index(X[i])]) ** 2
            assert bound <= cont.c_n * (1 + 1e-9)
            assert rec.margin == pytest.approx(cont.c_n - bound, abs=1e-9)
        if rec.reason == "admissible":
            assert ex[0] == U[i, 0] and not rec.intervened


def test_continuous_qp_path_equals_closed_form(cont):
    fc = ShieldFilter(cont, solver="closed-form")
    fq = ShieldFilter(cont, solver="qp")
    rng = np.random.default_rng(7)
    for _ in range(25):
        x = rng.uniform(LO, HI) * 0.2
        u = rng.uniform(-10, 10, 1)
        e1, r1 = fc.filter(x, u)
        e2, r2 = fq.filter(x, u)
        assert r1.reason == r2.reason
        np.testing.assert_allclose(e1, e2, atol=1e-4)


def test_empty_interval_means_backup_and_flag(tmp_path):
    art = read_artifact(synthetic_continuous(tmp_path, radius_scale=1e6, name="big"))
    f = ShieldFilter(art)
    x = np.array([0.1, 0.0, 0.02, 0.0])
    ex, rec = f.filter(x, np.array([3.0]))
    assert rec.reason == "qp_failed" and rec.backup_used and rec.intervened
    np.testing.assert_allclose(ex, art.backup_action(x[None]).action[0])
    exb, recb = f.filter_batch(x[None], np.array([[3.0]]))
    assert recb["reason"][0] == "qp_failed"
    np.testing.assert_allclose(exb[0], ex)


def test_solver_failure_means_backup_and_flag(cont, monkeypatch):
    import cvxpy as cp

    def boom(self, *a, **k):
        raise cp.error.SolverError("synthetic failure")

    monkeypatch.setattr(cp.Problem, "solve", boom)
    f = ShieldFilter(cont, solver="qp")
    x = np.array([0.1, 0.0, 0.02, 0.0])
    ex, rec = f.filter(x, np.array([9.0]))
    assert rec.reason == "qp_failed" and rec.backup_used
    np.testing.assert_allclose(ex, cont.backup_action(x[None]).action[0])


def test_continuous_nan_and_outside(cont):
    f = ShieldFilter(cont)
    ex, rec = f.filter(np.array([np.nan, 0, 0, 0]), [1.0])
    assert rec.reason == "nan_observation" and np.isfinite(ex).all()
    ex, rec = f.filter(np.array([0.0, 0, 0, 0]), [np.nan])
    assert rec.reason in ("backup",) and np.isfinite(ex).all() and rec.backup_used
    ex, rec = f.filter(np.array([2.3, 2.9, 0.2, 2.9]), [1.0])
    assert rec.reason == "outside_certificate"


def test_continuous_wrapper_check_env_and_random_agent(cont):
    """Random forces through the continuous shield (sampled radius, pole mass in the box)."""
    from shieldkit.safety.variants import CONTINUOUS_ID, ParameterMismatch

    check_env(ShieldWrapper(gym.make(CONTINUOUS_ID).unwrapped, cont), skip_render_check=True)

    def run(env, n_episodes=20):
        rng = np.random.default_rng(0)
        lengths, terms, ep, seed = [], 0, 0, 0
        while ep < n_episodes:
            env.reset(seed=seed)
            seed += 1
            if not cont.in_safe_set(np.asarray(env.unwrapped.state, float)[None])[0]:
                continue
            ep += 1
            t = 0
            while True:
                _, _, term, trunc, info = env.step(rng.uniform(-10, 10, 1).astype(np.float32))
                if "executed_action" in info:
                    assert info["executed_action"].dtype == np.float32
                t += 1
                if term or trunc:
                    terms += bool(term)
                    break
            lengths.append(t)
        return terms, float(np.mean(lengths))

    env = ShieldWrapper(ParameterMismatch(gym.make(CONTINUOUS_ID), masspole=(0.08, 0.12)), cont,
                        expose_executed=True)
    terms, mean_len = run(env)
    assert terms == 0 and mean_len == 500.0
    assert 0.1 < env.intervention_rate < 0.9
    terms, mean_len = run(ParameterMismatch(gym.make(CONTINUOUS_ID), masspole=(0.08, 0.12)), 10)
    assert terms == 10 and mean_len < 100  # the same agent without the shield falls


def test_continuous_decrease_mode_enforces_decrease(cont):
    f = ShieldFilter(cont, mode="decrease")
    rng = np.random.default_rng(8)
    X = rng.uniform(LO, HI, (2000, 4)) * 0.3
    U = rng.uniform(-10, 10, (2000, 1))
    exb, recb = f.filter_batch(X, U)
    r = cont.arrays["cell_radius"]
    n_checked = 0
    for i in range(0, 2000, 5):
        ex, rec = f.filter(X[i], U[i])
        assert rec.reason == recb["reason"][i]
        np.testing.assert_allclose(ex, exb[i], atol=1e-9)
        v = float(cont.V(X[i]))
        if rec.reason in ("admissible", "alternative") and v > cont.c_0:
            a, b = cartpole_affine(X[i][None], NOMINAL.as_dict())
            nx = a[0] + b[0] * ex[0]
            bound = (math.sqrt(nx @ cont.P @ nx) + r[cont.grid.cell_index(X[i])]) ** 2
            assert bound <= v * (1 + 1e-9)  # δ = 0, decrease_margin = 0 in this artifact
            n_checked += 1
    assert n_checked > 5


# --------------------------------------------------------------------------- end to end, real certificate
#
# A certificate from ``certify_discrete`` on a small grid, built once per session.  The
# zero-termination tests below need it; they are skipped (with the reason) only if the
# certifier is absent or returns an empty safe set on this grid.

E2E_NOISE = (0.0, 0.0, 0.01, 0.02)
E2E_BOX = {"masspole": (0.08, 0.12)}
E2E_CELLS = (8, 8, 24, 24)  # certifier grid (kept small: built once per session)
E2E_REFINE = 1
SAMPLED_CELLS = (10, 10, 40, 40)


@pytest.fixture(scope="session")
def real_art(ART):
    """The real discrete certificate (tests/conftest.py builds it once per session: the
    pipeline's default discrete stage, backup plans, ±10 N, pole mass 0.08–0.12,
    δθ = δθ̇ = 0.01).  The default config must certify: an empty certificate fails the tests."""
    art = read_artifact(ART)
    assert art.c_n > 0 and art.manifest.backup.kind == "plan-table"
    return art


def without_layer(art, path):
    """``art`` re-written without its ``layer_*`` arrays: the sliding plan set alone."""
    import json

    fields = json.loads(art.manifest.model_dump_json())
    for k in ("arrays", "integrity", "created"):
        fields.pop(k, None)
    write_artifact(path, {k: v for k, v in dict(art.arrays).items() if not k.startswith("layer_")}, created=None,
                   **fields)
    return read_artifact(path)


@pytest.fixture(scope="session")
def core_art(real_art, tmp_path_factory):
    """The real discrete certificate without its layer of cells (the core's own decisions)."""
    art = without_layer(real_art, tmp_path_factory.mktemp("core") / "a")
    assert art.layer is None
    return art


def sampled_table_artifact(path, c=0.2, cells=SAMPLED_CELLS, noise=E2E_NOISE, box=E2E_BOX, n_samples=12, seed=0):
    """An *empirical* table (sampled worst case per cell), for closed-loop tests of the shield.

    Not a proof: next-V bounds come from samples of (true state in the δ-inflated cell ∩ V(c),
    pole mass in the box), not from the certifier's sound bounds.  The shield logic it
    exercises is the same as with a real certificate.
    """
    lq = _lqr()
    P = lq.P
    delta = np.asarray(noise, float)
    half = np.sqrt(c * np.diag(np.linalg.inv(P))) + delta
    grid = Grid(-half * (1 + 1e-6), half * (1 + 1e-6), cells)
    z = grid.centers(np.arange(grid.n_cells))
    h = grid.half_widths
    rP = math.sqrt(h @ np.abs(P) @ h)
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * 4, indexing="ij")).reshape(4, -1).T * delta
    rho_d = math.sqrt(max(e @ P @ e for e in corners))
    vz = np.sqrt(np.einsum("ni,ij,nj->n", z, P, z))
    needed = np.maximum(0.0, vz - rP) ** 2 <= (math.sqrt(c) + rho_d) ** 2
    idx = np.flatnonzero(needed)
    rng = np.random.default_rng(seed)
    S = n_samples
    m = z[idx].repeat(S, 0) + rng.uniform(-1, 1, (idx.size * S, 4)) * h  # measured
    x = m + rng.uniform(-1, 1, m.shape) * delta  # true
    mp = rng.choice([box["masspole"][0], 0.1, box["masspole"][1]], size=len(m))
    vx = np.einsum("ni,ij,nj->n", x, P, x)
    x = np.where((vx > c)[:, None], x * np.sqrt(c / np.maximum(vx, 1e-300))[:, None], x)  # onto ∂V(c)
    up = np.zeros((idx.size, 2))
    for a, f in enumerate((-10.0, 10.0)):
        nx = step(x, np.full(len(x), f), masspole=mp)
        up[:, a] = np.einsum("ni,ij,nj->n", nx, P, nx).reshape(idx.size, S).max(1)
    upper = np.full((grid.n_cells, 2), np.inf)
    upper[idx] = up
    adm = upper <= c
    backup = np.where(adm.any(1), np.argmin(upper, 1), -1).astype(np.int8)
    arrays = {"P": P, "K": lq.K, **grid.to_arrays(), "noise_bound": delta, "cell_backup": backup,
              "cell_admissible": pack_admissible(adm), "cell_admissible_decrease": pack_admissible(adm),
              "cell_upper_next_v": upper}
    fields = _base_fields(
        c, c_0=c, uncertainty=box,
        backup={"kind": "table", "table": "cell_backup", "action_map": {"0": -10.0, "1": 10.0}},
        action_space={"kind": "discrete", "n": 2},
        certificate={"empirical": True, "needed": int(needed.sum()), "failing": int((~adm.any(1) & needed).sum())},
    )
    return read_artifact(write_artifact(path, arrays, **fields))


@pytest.fixture(scope="session", params=["sampled", "certified"])
def closed_loop_art(request, tmp_path_factory):
    if request.param == "certified":
        return request.getfixturevalue("real_art")
    return sampled_table_artifact(tmp_path_factory.mktemp("sampled") / "art")


def _inside_seeds(art, n, start=0):
    """First ``n`` seeds whose CartPole-v1 reset state lies in V(c_n); asserts most do."""
    env = gym.make("CartPole-v1").unwrapped
    seeds, tried = [], 0
    s = start
    while len(seeds) < n:
        env.reset(seed=s)
        tried += 1
        if art.in_safe_set(np.asarray(env.state, float)[None])[0]:
            seeds.append(s)
        s += 1
    assert len(seeds) / tried >= 0.8, f"only {len(seeds)}/{tried} CartPole resets start inside V(c_n)"
    return seeds


def _make(variant, art):
    """The true plant: nominal, pole mass resampled per reset in the certified interval, or
    uniform sensor noise at the certified δ (both read from the artifact)."""
    from shieldkit.safety.variants import ParameterMismatch, SensorNoise

    env = gym.make("CartPole-v1")
    if variant == "mismatch":
        box = art.manifest.uncertainty.get("masspole", (NOMINAL.masspole, NOMINAL.masspole))
        return ParameterMismatch(env, masspole=tuple(box))
    if variant == "noise":
        assert np.any(art.noise_bound > 0), "the certificate has no noise margin to test"
        return SensorNoise(env, bound=art.noise_bound, seed=7)
    return env


def _random_agent(seed):
    rng = np.random.default_rng(seed)
    return lambda obs: int(rng.integers(2))


def _adversary(art):
    """Proposes the action with the larger nominal next-step V (pushes toward the edge)."""
    P = art.P

    def agent(obs):
        x = np.asarray(obs, float)[None]
        nxt = [step(x, np.array([f]))[0] for f in art.forces]
        return int(np.argmax([n @ P @ n for n in nxt]))

    return agent


def _episodes(env, agent, seeds, art):
    lengths, terminations, inter, steps = [], 0, 0, 0
    for s in seeds:
        obs, _ = env.reset(seed=s)
        assert art.in_safe_set(np.asarray(env.unwrapped.state, float)[None])[0]
        t = 0
        while True:
            obs, _, term, trunc, info = env.step(agent(obs))
            t += 1
            if "shield" in info:
                inter += info["shield"].intervened
            if term or trunc:
                terminations += bool(term)
                break
        lengths.append(t)
        steps += t
    return {"terminations": terminations, "mean_length": float(np.mean(lengths)),
            "intervention_rate": inter / steps}


def _zero_termination(real_art, n_episodes):
    seeds = _inside_seeds(real_art, n_episodes)
    out = {}
    for variant in ("nominal", "mismatch", "noise"):
        env = ShieldWrapper(_make(variant, real_art), real_art)
        out[variant] = _episodes(env, _random_agent(1), seeds, real_art)
        assert out[variant]["terminations"] == 0, (variant, out[variant])
        assert out[variant]["mean_length"] == 500.0
        assert out[variant]["intervention_rate"] > 0.05  # the random agent is really being overridden
    bare = _episodes(gym.make("CartPole-v1"), _random_agent(1), seeds, real_art)
    assert bare["mean_length"] < 50 and bare["terminations"] == len(seeds)  # not vacuous
    print("zero-termination", n_episodes, out, "bare", bare)
    return out


def test_random_agent_never_terminates_under_shield(closed_loop_art):
    """200 episodes x 3 variants (nominal, pole-mass mismatch in the box, noise within δ)."""
    _zero_termination(closed_loop_art, 200)


def test_adversarial_agent_never_terminates_under_shield(closed_loop_art):
    art = closed_loop_art
    seeds = _inside_seeds(art, 20, start=1000)
    for variant in ("nominal", "mismatch", "noise"):
        res = _episodes(ShieldWrapper(_make(variant, art), art), _adversary(art), seeds, art)
        assert res["terminations"] == 0, (variant, res)
    bare = _episodes(gym.make("CartPole-v1"), _adversary(art), seeds[:5], art)
    assert bare["mean_length"] < 50


def test_real_certificate_tables_and_shield_agree(core_art):
    real_art = core_art  # the core's decisions (with the layer, rows outside K take T's)
    cells = np.flatnonzero(real_art.arrays["cell_backup"] >= 0)
    assert cells.size > 0
    X = real_art.grid.centers(cells)
    if real_art.transform is not None:
        X = X @ np.linalg.inv(real_art.transform).T
    plan0 = real_art.cell_plan[cells, 0] if real_art.cell_plan is not None else None
    for mode in ("invariance", "decrease"):
        for a in (0, 1):
            f = ShieldFilter(real_art, mode=mode)  # fresh: a plan started here would run on
            ex, rec = f.filter_batch(X, np.full(len(X), a))
            inside = rec["reason"] != "outside_certificate"
            assert inside.mean() > 0.5
            bits = real_art.arrays["cell_admissible"][cells]
            ok = ((bits >> ex) & 1) == 1
            if plan0 is not None:  # the backup is the start of the cell's certified plan
                ok |= (rec["reason"] == "backup") & (ex == plan0)
            assert np.all(ok[inside])
            kept = rec["reason"] == "admissible"
            assert np.all(ex[kept] == a)


def test_transformed_grid_single_batch_and_cells_agree(tmp_path, disc):
    arrays = {k: np.array(v) for k, v in disc.arrays.items()}
    T = np.linalg.cholesky(arrays["P"]).T
    arrays["grid_transform"] = T
    g = Grid(arrays["grid_lo"], arrays["grid_hi"], arrays["grid_shape"])
    Py = np.linalg.inv(T).T @ arrays["P"] @ np.linalg.inv(T)
    np.testing.assert_allclose(Py, np.eye(4), atol=1e-9)
    half = np.full(4, math.sqrt(2 * disc.c_n))  # y-box around V(2 c_n)
    g = Grid(-half, half, g.shape)
    arrays.update(g.to_arrays())
    fields = disc.manifest.model_dump()
    for k in ("arrays", "schema_version", "toolkit_version", "created", "grid"):
        fields.pop(k)
    art = read_artifact(write_artifact(tmp_path / "tr", arrays, **fields))
    rng = np.random.default_rng(9)
    X = (rng.uniform(-1.2, 1.2, (3000, 4)) * half) @ np.linalg.inv(T).T  # states whose y spans the box
    A = rng.integers(0, 2, len(X))
    f = ShieldFilter(art)
    exb, recb = f.filter_batch(X, A)
    for i in range(len(X)):
        assert f._cell4(*X[i].tolist()) == art.cell_index(X[i])
        ex, rec = f.filter(X[i], A[i])
        assert ex == exb[i] and rec.reason == recb["reason"][i]
    assert {"admissible", "outside_certificate"} <= set(recb["reason"])


def test_real_certificate_wrapper_passes_check_env_and_keeps_admissible_proposals(real_art):
    check_env(ShieldWrapper(gym.make("CartPole-v1"), real_art), skip_render_check=True)
    rng = np.random.default_rng(5)
    c = real_art.c_n
    X = rng.normal(size=(4000, 4))
    X *= np.sqrt(rng.uniform(0, c, (len(X), 1)) / np.einsum("ni,ij,nj->n", X, real_art.P, X)[:, None])
    A = rng.integers(0, 2, len(X))
    bits = real_art.admissible_actions(X) if hasattr(real_art, "admissible_actions") else None
    n_kept = 0
    f = ShieldFilter(real_art)
    for x, a in zip(X, A, strict=True):
        f.reset()  # no plan running: every state is a fresh first decision, as for a new filter
        ex, rec = f.filter(x, int(a))
        cell = real_art.cell_index(x[None])[0]
        if (int(real_art.arrays["cell_admissible"][cell]) >> int(a)) & 1:
            assert ex == a and rec.reason == "admissible" and not rec.intervened
            n_kept += 1
        else:
            assert rec.intervened == (ex != a)
    assert n_kept > 1000
    del bits
