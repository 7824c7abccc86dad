"""The k-step Lyapunov decrease of the plan certificate (issue 8 §4): V(x_k) ≤ (1 − ε) V(x_0)
for every true start with c_0 < V(x_0) ≤ c, where k is the length of the plan of the cell the
start is measured in.  Closed-form cases for the bound, then simulation on the real kernel."""

import numpy as np
import pytest

from shieldkit.safety.plan_bounds import SLACK, decrease_requirement
from shieldkit.safety.plans import PLAN_P, certify_backup_plans
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, step
from shieldkit.verify.falsify import sample_ellipsoid

BOX = {"masspole": (0.08, 0.12)}
NOISE = np.array([0.0, 0.0, 0.01, 0.01])


def _linear(a2, vmin, vmax):
    """The exact node figures of x ↦ a x, V = x², on the start set vmin ≤ V ≤ vmax."""
    return (a2 - 1.0) * vmin, a2 * vmax  # sup V(x_k) − V(x_0), sup V(x_k)


@pytest.mark.parametrize("a2", [0.25, 0.81, 0.95])
def test_a_linear_contraction_decreases_by_exactly_one_minus_a_squared(a2):
    """A point start set of x ↦ a x: V(x_k) = a² V(x_0), so the largest ε is 1 − a² in closed form."""
    v, c = 0.3, 1.0
    inc, nxt = _linear(a2, v, v)
    eps_star = 1.0 - a2
    assert decrease_requirement(inc, nxt, v, v, eps_star - 1e-6, c) == 0.0
    need = decrease_requirement(inc, nxt, v, v, eps_star + 1e-6, c)
    # no ε-decrease: the start is exempt only when c_0 ≥ its V (the start set lies in V(c_0))
    assert need == pytest.approx(v, rel=1e-5)


def test_a_thick_start_set_uses_the_better_of_the_two_sufficient_tests():
    # vmin = 0.5, vmax = 1, a² = 0.4: V(x_k) − V(x_0) ≤ −0.3, V(x_k) ≤ 0.4
    inc, nxt = _linear(0.4, 0.5, 1.0)
    assert decrease_requirement(inc, nxt, 1.0, 0.5, 0.29, 2.0) == 0.0  # increment test: −0.3 + ε·1 ≤ 0
    assert decrease_requirement(inc, nxt, 1.0, 0.5, 0.35, 2.0) == pytest.approx(0.4 / 0.65, rel=1e-8)
    # vmin = 0.2: the increment test fails (−0.12 + 0.15 > 0), so does the end test (0.4 > 0.85·0.2);
    # c_0 ≥ 0.4 / 0.85 makes (1 − ε) V(x_0) > 0.4 ≥ V(x_k) for every start it covers
    inc2, _ = _linear(0.4, 0.2, 1.0)
    assert decrease_requirement(inc2, nxt, 1.0, 0.2, 0.15, 2.0) == pytest.approx(0.4 / 0.85 / (1 - SLACK), rel=1e-12)


def test_starts_beyond_c_are_outside_the_claim_and_ones_below_c0_are_exempt():
    inc, nxt = _linear(1.2, 0.5, 0.6)  # V grows
    assert decrease_requirement(inc, nxt, 0.6, 0.5, 0.05, 0.4) == 0.0  # vmin > c: no start with V ≤ c
    assert decrease_requirement(inc, nxt, 0.6, 0.5, 0.05, 1.0) == 0.6  # exempt only for c_0 ≥ V_max
    assert decrease_requirement(inc, nxt, 0.6, 0.5, 0.05, 0.55) == 0.55  # at most c: c_0 = c claims nothing
    with pytest.raises(ConfigError, match="decrease_epsilon"):
        decrease_requirement(inc, nxt, 0.6, 0.5, 1.0, 1.0)
    with pytest.raises(ConfigError, match="decrease_epsilon"):
        certify_backup_plans(PLAN_P, cells=4, decrease_epsilon=-0.1)
    with pytest.raises(ConfigError, match="decrease_c0"):
        certify_backup_plans(PLAN_P, cells=4, decrease_c0=1.5)


KW = dict(cells=8, horizon=4, param_box=BOX, noise=NOISE, level_fractions=(0.5,), n_workers=1, max_split=1,
          decrease_epsilon=0.05)


@pytest.fixture(scope="module")
def certs():
    return certify_backup_plans(PLAN_P, **KW), certify_backup_plans(PLAN_P, decrease_c0=0.5, **KW)


def _run_plans(cert, n, seed, plans=None):
    """True starts in V(c) measured with noise; each runs its cell's plan on a random pole mass."""
    rng = np.random.default_rng(seed)
    X = sample_ellipsoid(cert.P, cert.c_tried, n, rng)
    cell = cert.cell_of(X + rng.uniform(-1, 1, X.shape) * cert.noise)
    sel = cert.plan_length[cell] > 0
    X, cell = X[sel], cell[sel]
    mass = rng.uniform(*BOX["masspole"], X.shape[0])
    plan = cert.plan[cell] if plans is None else plans[cell]
    x = X.copy()
    for j in range(cert.horizon):
        run = cert.plan_length[cell] > j
        x = np.where(run[:, None], step(x, cert.forces[np.maximum(plan[:, j], 0)], NOMINAL, masspole=mass), x)
    v0 = np.einsum("ni,ij,nj->n", X, cert.P, X)
    vk = np.einsum("ni,ij,nj->n", x, cert.P, x)
    return v0, vk, cell


def test_plans_decrease_v_outside_each_cells_c0_need(certs):
    for cert in certs:
        v0, vk, cell = _run_plans(cert, 40_000, seed=11)
        claimed = v0 > cert.c0_need[cell]
        assert claimed.sum() > 1000  # the test is not vacuous
        assert np.all(vk[claimed] <= (1 - cert.decrease_epsilon) * v0[claimed])


def test_the_simulation_catches_a_false_decrease_claim(certs):
    """Claiming the decrease everywhere (c_0 = 0) fails: near the switching surface the
    chattering kick beats any ε-decrease of the short plans."""
    cert = certs[0]
    v0, vk, _ = _run_plans(cert, 40_000, seed=12)
    assert np.any(vk > (1 - cert.decrease_epsilon) * v0)


def test_preferring_decreasing_plans_lowers_c0_and_reports_the_tradeoff(certs):
    first, prefer = certs
    assert np.array_equal(first.plan_length > 0, prefer.plan_length > 0)  # the same cells get plans
    # finer splits (for the cells that look further) may find a cell holds no state of S
    assert np.all(first.needed | ~prefer.needed)
    has = prefer.needed & (prefer.plan_length > 0)
    assert np.all(prefer.c0_need[has] <= first.c0_need[has])
    assert (prefer.c0_need[has] < first.c0_need[has]).any()
    target = 0.5 * prefer.c_tried
    assert (prefer.c0_need[has] <= target).sum() > (first.c0_need[has] <= target).sum()
    for cert in certs:
        mine = cert.needed & (cert.plan_length > 0)
        assert cert.c_0 == pytest.approx(min(cert.c_tried, cert.c0_need[mine].max())) or not cert.certified
        t = cert.decrease_tradeoff
        assert list(t) == ["0.0", "0.01", "0.02", "0.05", "0.1", "0.2"]
        vals = list(t.values())
        assert all(a <= b for a, b in zip(vals, vals[1:], strict=False))  # a larger ε needs a larger c_0


# ----------------------------------------------------------------- the exact ε-increment, by hand


def _lin_ctx(G, eps):
    from shieldkit.safety.grid import Grid
    from shieldkit.safety.plan_bounds import _PlanCtx

    grid = Grid(lo=-np.ones(4), hi=np.ones(4), shape=(4, 4, 4, 4))
    return _PlanCtx(P=np.eye(4), absP=np.eye(4), c=10.0, grid=grid, Tinv=np.eye(4), G=G,
                    forces=np.array([-10.0, 10.0]), params=NOMINAL, S=np.array([[0.1, 0.5, 1.0, 1.0]]),
                    pidx=np.zeros(0, int), rp=np.zeros(0), H1=np.zeros((2, 2)), H3=np.zeros((2, 2)),
                    bound=np.full(4, np.inf), valid=np.full(4, np.inf), sb=np.full(4, 10.0), horizon=3,
                    decrease_eps=eps)


@pytest.mark.parametrize("a", [0.9, 0.97, 0.99, 1.02])
def test_the_epsilon_increment_of_a_linear_map_matches_the_hand_computation(a):
    """x ↦ a x, V = |x|², start box x_c + diag(g) d: V(x_k) − (1 − ε) V(x_0) = κ |x_0|² with
    κ = a² − 1 + ε.  κ > 0: the sup is κ Σ (|x_c,i| + g_i)² (a vertex), exactly; κ < 0: the bound
    is κ (|x_c|² − 2 Σ |x_c,i| g_i) (linear part by its ℓ1 norm, the negative quadratic by 0)."""
    from shieldkit.safety.plan_bounds import _node_checks

    eps = 0.05
    g = np.array([0.01, 0.02, 0.005, 0.01])
    xc = np.array([0.3, -0.2, 0.1, 0.4])
    ctx = _lin_ctx(np.diag(g), eps)
    z = (a * xc)[None, None]
    MG = (a * np.diag(g))[None, None]
    v = _node_checks(ctx, xc[None], z, MG, np.zeros((1, 1, 4)), np.array([10.0]))
    kappa = a * a - 1 + eps
    hand = kappa * np.sum((np.abs(xc) + g) ** 2) if kappa > 0 else kappa * (xc @ xc - 2 * np.abs(xc) @ g)
    assert v.increment_eps[0] == pytest.approx(hand, rel=1e-12, abs=1e-15)
    # the decrease holds for every start exactly when a² ≤ 1 − ε (here: a = 0.9, 0.97)
    holds = a * a <= 1 - eps
    need = decrease_requirement(v.increment, v.next_v, np.array([10.0]), np.array([0.0]), eps, 10.0,
                                v.increment_eps)
    assert bool(need[0] == 0.0) is holds
    if not holds:  # and a simulated vertex start shows the claim would be false
        x0 = xc + np.sign(xc) * g
        assert (a * x0) @ (a * x0) > (1 - eps) * (x0 @ x0)


def test_the_epsilon_form_certifies_where_increment_plus_eps_vmax_cannot():
    """A thick start set: V(x_0) from ~0.05 to ~0.2; x ↦ 0.95 x decreases every start by
    1 − 0.9025 ≈ 9.75 %, so ε = 0.05 holds pointwise.  The exact ε form proves it; the test
    inc + ε·V_max ≤ 0 does not (ε·V_max > |inc| near the small starts)."""
    from shieldkit.safety.plan_bounds import _node_checks

    eps, a = 0.05, 0.95
    g = np.array([0.05, 0.05, 0.05, 0.05])
    xc = np.array([0.2, 0.2, 0.1, 0.1])
    ctx = _lin_ctx(np.diag(g), eps)
    v = _node_checks(ctx, xc[None], (a * xc)[None, None], (a * np.diag(g))[None, None], np.zeros((1, 1, 4)),
                     np.array([10.0]))
    vmax = np.sum((np.abs(xc) + g) ** 2)
    assert v.increment[0] + eps * vmax > 0  # test (a) fails
    assert v.increment_eps[0] <= -SLACK * ctx.c  # test (a') holds
    assert decrease_requirement(v.increment, v.next_v, np.array([vmax]), np.array([0.0]), eps, 10.0)[0] > 0
    assert decrease_requirement(v.increment, v.next_v, np.array([vmax]), np.array([0.0]), eps, 10.0,
                                v.increment_eps)[0] == 0.0


# ------------------------------------------------------------------------ the decrease phase


# a grid that certifies in a second: no sensor noise, no reset box, the pole-mass box
KW2 = dict(cells=12, horizon=5, param_box=BOX, noise=np.zeros(4), level_fractions=(0.5,), n_workers=1, max_split=1,
           reset_box=0.0, decrease_epsilon=0.02)


@pytest.fixture(scope="module")
def phased():
    first = certify_backup_plans(PLAN_P, **KW2)
    return first, certify_backup_plans(PLAN_P, decrease_levels=(0.9, 0.7, 0.5, 0.4, 0.3), decrease_split=2,
                                       decrease_search_split=2, **KW2)


def test_the_decrease_phase_states_a_decrease_that_simulation_confirms(phased):
    first, cert = phased
    assert first.certified and not first.decrease_certified  # first returning plans: no decrease
    assert cert.certified and cert.c == first.c  # invariance: the same set
    assert np.array_equal(cert.needed, first.needed)
    assert cert.decrease_certified and cert.c_0 < 0.9 * cert.c
    log = cert.levels_tried[-1]["decrease_phase"]
    assert log[0]["n_above"] == 0 and log[-1]["c_0"] == cert.c_0
    v0, vk, cell = _run_plans(cert, 40_000, seed=21)
    # every plan still returns (invariance unchanged by the phase) ...
    assert np.all(vk <= cert.c)
    # ... and every start beyond c_0 decreases by ε at its plan's end
    claimed = (v0 > cert.c_0) & (v0 <= cert.c)
    assert claimed.sum() > 1000
    assert np.all(vk[claimed] <= (1 - cert.decrease_epsilon) * v0[claimed])
    # the figures are not vacuous: a larger ε is refuted by the same simulation
    assert np.any(vk[claimed] > (1 - 0.2) * v0[claimed])


def test_decrease_phase_arguments_are_checked():
    for kw, field in (({"decrease_levels": (0.3, 0.5)}, "decrease_levels"),
                      ({"decrease_horizon": 3, "horizon": 4}, "decrease_horizon"),
                      ({"decrease_split": 9}, "decrease_split")):
        with pytest.raises(ConfigError, match=field):
            certify_backup_plans(PLAN_P, cells=4, **kw)
