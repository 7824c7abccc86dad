"""Steps inside the recovery layer T (safety/layer_steps.py, safety/shield_layer.py): sampled true
successors stay in T, the arrays' check, the shield's T decisions (kept, alternative, plan, entry
from the core; batch and single row agree) and the falsifier from K and from T through the real shield."""

from __future__ import annotations

import numpy as np
import pytest
from test_plan_layer import BOX, NOISE, TH, _with_layer
from test_shield import real_art  # noqa: F401  (the session fixture)

from shieldkit.safety.plan_layer import PlanLayer, certify_layer
from shieldkit.safety.shield import ShieldFilter
from shieldkit.synthesis.errors import ArtifactError
from shieldkit.synthesis.plant import step
from shieldkit.verify.falsify_shield import falsify_shield, sample_layer


@pytest.fixture(scope="module")
def step_layer(real_art):  # noqa: F811
    """A robust layer fine enough (16 x 48 x 32 over a box around the default core's shadow) that
    thousands of its cells certify one-step moves inside T, with a second level of plans into T."""
    return certify_layer(real_art.P, real_art.c_n, real_art.x_shift_max, cells=(16, 48, 32),
                         box=[(-1.0, 1.0), (-0.12, 0.12), (-1.2, 1.2)], horizon=8, levels=2, param_box=BOX,
                         noise=NOISE, n_workers=1)


@pytest.fixture(scope="module")
def step_art(real_art, step_layer, tmp_path_factory):  # noqa: F811
    return _with_layer(real_art, step_layer, tmp_path_factory.mktemp("steps") / "a")


def _steps(lay):
    iv = lay.step_xrange
    return np.argwhere(~np.isnan(iv[..., 0]))  # (n, 2) (cell, action) with an interval


def test_intervals_lie_in_good_cells_and_their_x_ranges(step_layer):
    lay = step_layer
    ca = _steps(lay)
    assert ca.shape[0] > 1000
    assert np.all(lay.good[ca[:, 0]])
    iv = lay.step_xrange[ca[:, 0], ca[:, 1]]
    xr = lay.xrange[ca[:, 0]]
    assert np.all((xr[:, 0] <= iv[:, 0]) & (iv[:, 0] <= iv[:, 1]) & (iv[:, 1] <= xr[:, 1]))
    assert lay.stats["cells_with_a_step"] == np.unique(ca[:, 0]).size


def test_sampled_true_successors_are_in_T(step_layer):
    """For every (cell, action) with an interval: true states measured in the cell (noise corners
    included), x̂0 at the interval's ends and middle, pole masses in the box: the true successor has
    every measurement covered (PlanLayer.contains) and is alive."""
    lay = step_layer
    ca = _steps(lay)
    rng = np.random.default_rng(11)
    n_rep = 4
    cells, act = np.repeat(ca[:, 0], n_rep), np.repeat(ca[:, 1], n_rep)
    c, h = lay.grid.centers(cells), lay.grid.half_widths
    y = c + rng.uniform(-1, 1, c.shape) * h  # the measurement, in the cell
    nz = rng.uniform(-1, 1, (cells.size, 2)) * 0.01
    nz[::2] = np.sign(nz[::2]) * 0.01  # noise corners
    iv = lay.step_xrange[cells, act]
    x0 = np.choose(rng.integers(0, 3, cells.size), [iv[:, 0], iv[:, 1], iv.mean(axis=1)])
    true = np.column_stack([x0, y])
    true[:, 2:] -= nz
    live = np.abs(true[:, 2]) <= TH
    true, act = true[live], act[live]
    m = rng.uniform(*BOX["masspole"], act.size)
    nxt = step(true, np.where(act == 1, 10.0, -10.0), masspole=m)
    assert np.all(np.abs(nxt[:, 2]) <= TH) and np.all(np.abs(nxt[:, 0]) <= 2.4)
    assert lay.contains(nxt).all()


def test_level_two_plans_end_with_every_measurement_in_a_level_one_cell(step_layer):
    """Sampled true starts of every level-2 cell (noise corners, pole masses in the box, x̂0 at the
    x range's ends and middle) run their plan: alive throughout, inside the drift, and the end state
    has every measurement in a level-1 cell within its x range."""
    lay = step_layer
    two = np.flatnonzero(lay.level == 2)
    assert two.size > 200 and lay.stats["new_per_level"][1] == two.size
    first = PlanLayer(lay.grid, lay.plan, np.where(lay.level == 1, lay.length, 0), lay.shift, lay.drift,
                      lay.level, lay.xrange, lay.P, lay.c, lay.x_shift_max, lay.drift_bound, lay.noise, lay.params)
    rng = np.random.default_rng(12)
    cells = np.repeat(two, 4)
    c, h = lay.grid.centers(cells), lay.grid.half_widths
    y = c + rng.uniform(-1, 1, c.shape) * h
    y[::2, 1:] = c[::2, 1:] + np.sign(rng.uniform(-1, 1, (cells[::2].size, 2))) * (h[1:] + 0.01)  # corners
    xr = lay.xrange[cells]
    x0 = np.choose(rng.integers(0, 3, cells.size), [xr[:, 0], xr[:, 1], xr.mean(axis=1)])
    z = np.column_stack([x0, y])
    live = np.abs(z[:, 2]) <= TH
    z, cells, x0 = z[live], cells[live], x0[live]
    m = rng.uniform(*BOX["masspole"], cells.size)
    L, plan = lay.length[cells], lay.plan[cells]
    for j in range(int(L.max())):
        act = j < L
        z = np.where(act[:, None], step(z, np.where(plan[:, j] == 1, 10.0, -10.0), masspole=m), z)
        assert np.all(np.abs(z[act, 2]) <= TH)
        d = lay.drift[cells[act]]
        rel = z[act, 0] - x0[act]
        assert np.all((d[:, 0] <= rel) & (rel <= d[:, 1]))
    assert first.contains(z).all()


def test_target_query_equals_a_brute_force_loop():
    """The level and step containment (prefix sums + the x-range scan) against a loop over the
    cells of every index box, on a tiny 4 x 5 x 3 grid with random good cells and x ranges."""
    from types import SimpleNamespace

    from shieldkit.safety.cells import prefix_sums
    from shieldkit.safety.grid import Grid
    from shieldkit.safety.layer_bounds import _Target, _target_query
    from shieldkit.safety.plan_bounds import SLACK
    from shieldkit.synthesis.plant import NOMINAL

    rng = np.random.default_rng(3)
    grid = Grid(np.zeros(3), np.ones(3), np.array([4, 5, 3]))
    good = rng.random(grid.n_cells) < 0.8
    xr = np.sort(rng.uniform(-2.4, 2.4, (grid.n_cells, 2)), axis=1)
    xr[~good] = np.nan
    target = _Target(prefix_sums(good.reshape(4, 5, 3)), xr, np.zeros(4))
    ctx = SimpleNamespace(grid=grid, params=NOMINAL)
    m = 400
    il = np.column_stack([rng.integers(0, n, m) for n in (4, 5, 3)])
    ih = np.minimum(il + rng.integers(0, 3, (m, 3)), np.array([3, 4, 2]))
    xlo, xhi = -rng.uniform(0, 0.3, m), rng.uniform(0, 0.3, m)
    dlo, dhi = -rng.uniform(0, 1, m), rng.uniform(0, 1, m)
    ok, got = _target_query(ctx, target, np.ones(m, bool), il, ih, xlo, xhi, dlo, dhi)
    xt = NOMINAL.x_threshold * (1 - SLACK)
    n_ok = 0
    for r in range(m):
        box = [np.ravel_multi_index((i, j, k), (4, 5, 3)) for i in range(il[r, 0], ih[r, 0] + 1)
               for j in range(il[r, 1], ih[r, 1] + 1) for k in range(il[r, 2], ih[r, 2] + 1)]
        if not good[box].all():
            assert not ok[r]
            continue
        lo = max(xr[box, 0].max() - xlo[r], -xt - dlo[r])
        hi = min(xr[box, 1].min() - xhi[r], xt - dhi[r])
        lo, hi = lo + SLACK * (1 + abs(lo)), hi - SLACK * (1 + abs(hi))
        assert ok[r] == (lo <= hi)
        if ok[r]:
            n_ok += 1
            np.testing.assert_allclose(got[r], [lo, hi], rtol=0, atol=1e-15)
    assert 0 < n_ok < m  # both outcomes occur


def test_cached_levels_equal_a_search_per_level(real_art):  # noqa: F811
    """The levels k >= 2 from one walk of the beam and a query per level (safety/layer_levels.py)
    are exactly the plans a search per level finds."""
    kw = dict(cells=(16, 48, 32), box=[(-1.0, 1.0), (-0.12, 0.12), (-1.2, 1.2)], horizon=8, levels=3,
              param_box=BOX, noise=NOISE, n_workers=1, steps=False)
    a = certify_layer(real_art.P, real_art.c_n, real_art.x_shift_max, level_search="cached", **kw)
    b = certify_layer(real_art.P, real_art.c_n, real_art.x_shift_max, level_search="per_level", **kw)
    assert a.stats["new_per_level"] == b.stats["new_per_level"] and len(a.stats["new_per_level"]) >= 3
    assert all(v > 0 for v in a.stats["new_per_level"][:3])
    for f in ("plan", "length", "level", "xrange", "drift", "shift"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_a_bad_step_interval_is_refused(real_art, step_layer, tmp_path):  # noqa: F811
    a = step_layer.to_arrays()
    bad = a["layer_step_xrange"].copy()
    c, k = _steps(step_layer)[0]
    bad[c, k] = (bad[c, k, 1] + 1.0, bad[c, k, 1] + 2.0)  # past the cell's x range
    with pytest.raises(ArtifactError, match="layer_step_xrange"):
        _with_layer(real_art, step_layer, tmp_path / "b1", {"layer_step_xrange": bad})
    free = int(np.flatnonzero(~step_layer.good)[0])
    bad2 = a["layer_step_xrange"].copy()
    bad2[free, 0] = (0.0, 0.1)  # a cell without a plan has no fallback
    with pytest.raises(ArtifactError, match="layer_step_xrange"):
        _with_layer(real_art, step_layer, tmp_path / "b2", {"layer_step_xrange": bad2})
    with pytest.raises(ArtifactError, match="layer_step_xrange"):
        _with_layer(real_art, step_layer, tmp_path / "b3", {"layer_step_xrange": bad[:, :1].copy()})


def _lost_decision(art, x, a):
    sh = ShieldFilter(art)
    sh.mark_lost()
    return sh, sh.filter(x, a)


def test_a_lost_row_keeps_an_admissible_proposal_else_an_alternative_else_the_plan(step_art):
    lay = step_art.layer
    iv = lay.step_xrange
    has = ~np.isnan(iv[..., 0])
    one = np.flatnonzero(has[:, 1] & ~has[:, 0])  # only action 1 steps in T
    none = np.flatnonzero(lay.good & ~has.any(axis=1))
    assert one.size and none.size
    c = int(one[0])
    x = np.r_[iv[c, 1].mean(), lay.grid.centers(np.array([c]))[0]]
    sh, (ex, rec) = _lost_decision(step_art, x, 1)
    assert (ex, rec.reason, rec.intervened) == (1, "layer_admissible", False)
    assert sh._plan1.lost[0] and not sh.plan_running  # still in T, no plan started
    _, (ex, rec) = _lost_decision(step_art, x, 0)
    assert (ex, rec.reason, rec.intervened) == (1, "layer_alternative", True)
    # x̂0 outside the interval but inside the cell's x range: the plan
    lo, hi = lay.xrange[c]
    if iv[c, 1, 1] < hi:
        x2 = np.r_[0.5 * (iv[c, 1, 1] + hi), x[1:]]
        assert _lost_decision(step_art, x2, 1)[1][1].reason == "layer_plan"
    d = int(none[0])
    xd = np.r_[lay.xrange[d].mean(), lay.grid.centers(np.array([d]))[0]]
    sh, (ex, rec) = _lost_decision(step_art, xd, 1)
    assert (ex, rec.reason) == (int(lay.plan[d, 0]), "layer_plan") and sh.plan_running


def test_batch_and_single_row_decide_alike_in_T(step_art):
    lay = step_art.layer
    X = sample_layer(lay, 300, np.random.default_rng(2))
    A = np.random.default_rng(3).integers(0, 2, len(X))
    sh = ShieldFilter(step_art)
    sh.mark_lost_batch(None, n=len(X))
    ex, rec = sh.filter_batch(X, A)
    reasons = set(rec["reason"].tolist())
    assert {"layer_admissible", "layer_plan"} <= reasons
    for i in range(len(X)):
        _, (e1, r1) = _lost_decision(step_art, X[i], int(A[i]))
        assert (e1, r1.reason) == (int(ex[i]), rec["reason"][i])


def test_a_core_row_steps_into_T_only_when_the_core_would_override(step_art):
    """From the core (shift 0, no plan): a proposal the core rejects but T admits is kept and the row
    is lost afterwards; a proposal the core admits is decided by the core."""
    rng = np.random.default_rng(4)
    lay = step_art.layer
    X = sample_layer(lay, 20_000, rng)
    X = X[np.einsum("ni,ij,nj->n", X, step_art.P, X) <= step_art.c_n]  # in E_0 = V(c_n): the core decides
    sh = ShieldFilter(step_art)
    sh.set_shift_batch(np.zeros(len(X)))
    A = rng.integers(0, 2, len(X))
    ex, rec = sh.filter_batch(X, A)
    r = rec["reason"]
    entered = r == "layer_admissible"
    assert entered.any() and np.array_equal(ex[entered], A[entered])
    assert np.array_equal(sh._planN.lost, entered)
    assert not np.isin(r, ["layer_alternative", "layer_plan"]).any()


@pytest.mark.parametrize("start_set", ["core", "layer"])
@pytest.mark.parametrize("agent,noise", [("random", "uniform"), ("adversarial", "vertex"), ("wrong-sign", "vertex")])
def test_falsify_with_steps_in_T_through_the_real_shield(step_art, start_set, agent, noise):
    rep = falsify_shield(step_art, agent=agent, n_starts=10_000, horizon=60, seed=6, noise_mode=noise,
                         start_set=start_set, band=None, decrease=None)
    assert (rep.n_terminated, rep.n_decision_exits, rep.n_outside_decisions) == (0, 0, 0)
    assert rep.reasons.get("layer_admissible", 0) > 0  # the agents did roam in T
