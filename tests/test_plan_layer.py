"""The recovery layer (safety/plan_layer.py): the shift and x range by hand, sampled true
trajectories inside the certified enclosures, the arrays' checks, the shield's layer decisions,
and the falsifier through the real shield with starts in the layer's set T."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_shield import core_art, real_art  # noqa: F401  (the session fixtures)

from shieldkit.config import parse_config
from shieldkit.safety.artifact import read_artifact, write_artifact
from shieldkit.safety.grid import Grid
from shieldkit.safety.plan_bounds import SLACK
from shieldkit.safety.plan_layer import PlanLayer, _row_shift, certify_layer, core_xrange
from shieldkit.safety.shield import ShieldFilter
from shieldkit.synthesis.errors import ArtifactError, ConfigError
from shieldkit.synthesis.plant import NOMINAL, step
from shieldkit.verify.falsify_shield import falsify_shield, sample_layer

TH = NOMINAL.theta_threshold
BOX = {"masspole": (0.08, 0.12)}
NOISE = (0.0, 0.0, 0.01, 0.01)


def _hand_layer(shift=0.5, drift=(-0.1, 0.3)):
    grid = Grid(np.array([-1.0, -0.1, -1.0]), np.array([1.0, 0.1, 1.0]), np.array([2, 2, 2]))
    plan = np.full((8, 3), -1, np.int8)
    length = np.zeros(8, np.int8)
    plan[0, :2], length[0] = (1, 0), 2
    sh = np.full(8, np.nan)
    sh[0] = shift
    dr = np.full((8, 2), np.nan)
    dr[0] = drift
    level = (length > 0).astype(np.int8)
    xr = np.full((8, 2), np.nan)
    xr[0] = core_xrange(sh[:1], dr[:1], 2.0, 2.4)[0]
    return PlanLayer(grid, plan, length, sh, dr, level, xr, np.eye(4), 1.0, 2.0, 2.4, np.zeros(4))


def test_the_shift_minimises_V_at_the_mean_end_centre():
    P = np.array([[2.0, 1.0, 0, 0], [1.0, 3.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    # two sub-boxes with end centres (1, 2, 0, 0) and (3, 2, 0, 0): the mean (2, 2, 0, 0);
    # d/dt V(z - t e1) = 0 <=> 2 (2 - t) + 2 = 0 <=> t = 3
    z = np.array([[[1.0, 2.0, 0, 0], [3.0, 2.0, 0, 0]]])
    assert _row_shift(P, z)[0] == 3.0


def test_x_range_by_hand_and_the_decision():
    lay = _hand_layer()
    lo, hi = lay.x_range(np.array([0, 1]))
    # |x̂0 + drift| <= 2.4 and |x̂0 + t| <= 2.0: lo = max(-2.4 + 0.1, -2.0 - 0.5), hi = min(2.4 - 0.3, 2.0 - 0.5)
    assert lo[0] == pytest.approx(-2.3, abs=1e-8) and hi[0] == pytest.approx(1.5, abs=1e-8)
    assert lo[0] > -2.3 and hi[0] < 1.5  # the slack keeps both strictly inside
    assert lo[1] > hi[1]  # no plan: an empty range
    X = np.array([[1.4, -0.5, -0.05, -0.5], [1.6, -0.5, -0.05, -0.5], [0.0, 0.5, -0.05, -0.5],
                  [np.nan, -0.5, -0.05, -0.5], [0.0, -0.5, -0.2, -0.5]])
    cell, s = lay.decide(X)
    assert cell.tolist() == [0, -1, -1, -1, -1]
    assert s[0] == 1.4 + 0.5 and np.isnan(s[1:]).all()


def test_contains_needs_every_measurement_covered():
    lay = _hand_layer()
    lay = PlanLayer(lay.grid, lay.plan, lay.length, lay.shift, lay.drift, lay.level, lay.xrange, lay.P, 1.0, 2.0,
                    2.4, np.array([0.0, 0.0, 0.01, 0.01]))
    # cell 0 is x_dot in [-1, 0], theta in [-0.1, 0], theta_dot in [-1, 0]
    inside = np.array([[0.0, -0.5, -0.05, -0.5]])
    near_edge = np.array([[0.0, -0.5, -0.005, -0.5]])  # theta + 0.01 reaches the next cell (no plan)
    assert lay.contains(inside).tolist() == [True]
    assert lay.contains(near_edge).tolist() == [False]
    assert lay.contains(np.array([[1.6, -0.5, -0.05, -0.5]])).tolist() == [False]  # beyond the x range


@pytest.fixture(scope="module")
def small_layer(real_art):  # noqa: F811
    """A coarse robust layer (parameter box only, no GP band) into the real sliding plan set."""
    # a box around the default core's shadow (extents 1.27, 0.187, 1.69): its cells are fine enough
    # steps=False: T as a recovery set only (the step tests use step_layer below)
    return certify_layer(real_art.P, real_art.c_n, real_art.x_shift_max, cells=(10, 24, 24),
                         box=[(-1.0, 1.0), (-0.12, 0.12), (-1.2, 1.2)], horizon=8, param_box=BOX, noise=NOISE,
                         steps=False, n_workers=1)


def test_sampled_true_trajectories_stay_inside_the_certified_enclosures(small_layer):
    lay = small_layer
    good = np.flatnonzero(lay.good)
    assert good.size > 300
    rng = np.random.default_rng(3)
    n_rep = 6
    cells = np.repeat(good, n_rep)
    c, h = lay.grid.centers(cells), lay.grid.half_widths
    y = c + rng.uniform(-1, 1, c.shape) * h
    y[:, 1:] += rng.uniform(-1, 1, (cells.size, 2)) * 0.01  # the noise: true = measured - n
    y[::2, 1:] = c[::2, 1:] + np.sign(rng.uniform(-1, 1, (cells[::2].size, 2))) * (h[1:] + 0.01)  # corners
    ok = np.abs(y[:, 1]) <= TH  # a live true state
    z = np.column_stack([np.zeros(cells.size), y])[ok]
    cells = cells[ok]
    m = rng.uniform(*BOX["masspole"], cells.size)
    L, plan = lay.length[cells], lay.plan[cells]
    for j in range(int(L.max())):
        act = j < L
        f = np.where(plan[:, j] == 1, 10.0, -10.0)
        z = np.where(act[:, None], step(z, f, masspole=m), z)
        assert np.all(np.abs(z[act, 2]) <= TH)
        d = lay.drift[cells[act]]
        assert np.all((d[:, 0] <= z[act, 0]) & (z[act, 0] <= d[:, 1]))
    zt = z - np.outer(lay.shift[cells], np.eye(4)[0])
    v = np.einsum("ni,ij,nj->n", zt, lay.P, zt)
    assert v.max() <= lay.c


def _with_layer(art, layer, path, arrays_over=None, **field_over):
    fields = json.loads(art.manifest.model_dump_json())
    for k in ("arrays", "integrity", "created"):
        fields.pop(k, None)
    fields.update(field_over)
    base = {k: v for k, v in dict(art.arrays).items() if not k.startswith("layer_")}  # the default's own layer out
    arrays = {**base, **(layer.to_arrays() if layer is not None else {}), **(arrays_over or {})}
    write_artifact(path, arrays, created=None, **fields)
    return read_artifact(path)


@pytest.fixture(scope="module")
def layer_art(real_art, small_layer, tmp_path_factory):  # noqa: F811
    return _with_layer(real_art, small_layer, tmp_path_factory.mktemp("layer") / "a")


def test_the_arrays_round_trip(layer_art, small_layer):
    lay = layer_art.layer
    assert np.array_equal(lay.plan, small_layer.plan) and np.array_equal(lay.length, small_layer.length)
    assert np.array_equal(lay.shift, small_layer.shift, equal_nan=True)
    assert lay.c == small_layer.c and lay.x_shift_max == small_layer.x_shift_max


@pytest.mark.parametrize("name,bad", [
    ("layer_plan", lambda a: a["layer_plan"] + np.int8(3) * (a["layer_plan"] >= 0)),
    ("layer_shift", lambda a: np.where(a["layer_length"] > 0, np.nan, a["layer_shift"])),
    ("layer_drift", lambda a: a["layer_drift"][:, ::-1].copy()),
    ("layer_P", lambda a: a["layer_P"] * 1.01),
    ("layer_core", lambda a: a["layer_core"] * np.array([1.0, 2.0, 1.0, 1.0])),
    ("layer_length", lambda a: a["layer_length"][:-1].copy()),
])
def test_an_inconsistent_layer_is_refused_naming_the_array(real_art, small_layer, tmp_path, name, bad):  # noqa: F811
    arrays = small_layer.to_arrays()
    with pytest.raises(ArtifactError, match=name):
        _with_layer(real_art, small_layer, tmp_path / "bad", {name: bad(arrays)})


def test_a_layer_needs_the_sliding_plan_table(real_art, small_layer, tmp_path):  # noqa: F811
    with pytest.raises(ArtifactError, match="plans_x_shift_max"):
        _with_layer(real_art, small_layer, tmp_path / "noslide", plans_x_shift_max=0.0)
    with pytest.raises(ArtifactError, match="layer_noise"):
        _with_layer(real_art, small_layer, tmp_path / "nan", {"layer_noise": np.full(4, np.nan)})


def test_a_lost_row_takes_the_layer_plan_then_the_core(layer_art):
    lay = layer_art.layer
    # states of T (every measurement in a good cell within its x range); lost rows take the layer
    # even where the core would decide (this coarse test layer's T lies inside the core)
    X = sample_layer(lay, 20, np.random.default_rng(0))
    cell, s = lay.decide(X)
    assert np.all(cell >= 0)
    sh = ShieldFilter(layer_art)
    sh.mark_lost_batch(None, n=len(X))
    ex, rec = sh.filter_batch(X, np.zeros(len(X), np.int64))
    assert set(rec["reason"].tolist()) == {"layer_plan"}
    assert np.array_equal(ex, lay.plan[cell, 0])
    np.testing.assert_array_equal(rec["shift"], s)
    # the single-row path decides the same
    for i in range(len(X)):
        one = ShieldFilter(layer_art)
        one.mark_lost()
        e1, r1 = one.filter(X[i], 0)
        assert (e1, r1.reason) == (int(ex[i]), "layer_plan") and one.shift == s[i]
        for _ in range(int(lay.length[cell[i]]) - 1):
            assert one.filter(np.full(4, np.nan), 1)[1].reason == "backup_plan"
        assert not one.plan_running
    # an uncovered lost row is flagged and stays lost
    far = np.array([[0.0, 1.9, 0.2, 1.9]])
    assert lay.decide(far)[0][0] == -1
    sh2 = ShieldFilter(layer_art)
    sh2.mark_lost()
    assert sh2.filter(far[0], 0)[1].reason == "outside_certificate"
    assert sh2.filter(far[0], 0)[1].reason == "outside_certificate"


def test_mark_lost_needs_a_layer(core_art):  # noqa: F811
    assert core_art.layer is None
    with pytest.raises(ConfigError, match="recovery layer"):
        ShieldFilter(core_art).mark_lost()


@pytest.mark.parametrize("agent,noise", [("backup", "uniform"), ("random", "uniform"), ("adversarial", "vertex")])
def test_falsify_from_the_layer_through_the_real_shield(layer_art, agent, noise):
    rep = falsify_shield(layer_art, agent=agent, n_starts=10_000, horizon=60, seed=5, noise_mode=noise,
                         start_set="layer", band=None, decrease=None)
    assert rep.n_starts == 10_000
    assert (rep.n_terminated, rep.n_decision_exits, rep.n_outside_decisions) == (0, 0, 0)
    assert rep.reasons["layer_plan"] == 10_000  # every row found its layer plan once, then stayed in the core


def test_falsify_refuses_layer_starts_without_a_layer(core_art):  # noqa: F811
    with pytest.raises(ConfigError, match="no recovery layer"):
        falsify_shield(core_art, n_starts=10, horizon=5, start_set="layer")


def test_the_layer_config_needs_the_sliding_plans():
    with pytest.raises(Exception, match="certify.layer"):
        parse_config({"certify": {"layer": True, "x_shift_max": 0.0}})
    # on by default: without the sliding set it is skipped, not refused
    assert parse_config({"certify": {"x_shift_max": 0.0}}).certify.layer
    assert parse_config({"certify": {"discrete_backup": "table"}}).certify.discrete_backup == "table"
    cfg = parse_config({"certify": {"layer": True}})
    assert cfg.certify.layer and cfg.certify.layer_cells == (40, 84, 80)
    assert SLACK > 0


def test_a_higher_level_plan_leaves_the_row_lost(real_art, small_layer, tmp_path):  # noqa: F811
    """A level-2 cell (hand-made: its plan ends in lower-level cells, not in the core) starts its plan
    but sets no shift: the row stays lost, and its next decision takes the layer again."""
    a = small_layer.to_arrays()
    free = int(np.flatnonzero(a["layer_length"] == 0)[0])
    for k, v in (("layer_plan", np.r_[1, 0, -1, -1, -1, -1, -1, -1]), ("layer_length", 2), ("layer_level", 2),
                 ("layer_drift", (-0.1, 0.1)), ("layer_xrange", (-1.0, 1.0))):
        a[k] = a[k].copy()
        a[k][free] = v
    art = _with_layer(real_art, small_layer, tmp_path / "l2", a)
    y = art.layer.grid.centers(np.array([free]))[0]
    x = np.r_[0.5, y]
    assert art.layer.decide(x[None])[0][0] == free
    sh = ShieldFilter(art)
    sh.mark_lost()
    ex, rec = sh.filter(x, 0)
    assert (ex, rec.reason) == (1, "layer_plan") and sh.shift == 0.0
    assert sh.filter(x, 0)[1].reason == "backup_plan"
    assert sh._plan1.lost[0]  # still lost: the next decision takes the layer again
    assert sh.filter(x, 0)[1].reason == "layer_plan"
    bad = dict(a)
    bad["layer_xrange"] = a["layer_xrange"].copy()
    bad["layer_xrange"][free] = (-2.39, 1.0)  # past the track with the plan's drift -0.1
    with pytest.raises(ArtifactError, match="layer_xrange"):
        _with_layer(real_art, small_layer, tmp_path / "l2bad", bad)


def test_the_vertex_bound_is_exact_on_a_hand_zonotope_and_encloses_samples():
    """P = diag(1, 2, 1, 1), z = (1, 0, 0, 0), generators (0.5, 0, 0, 0) and (0, 0.5, 0, 0), no ε: the
    largest V on the zonotope is at the vertex (1.5, ±0.5): 2.25 + 0.5 = 2.75 (the direct form's
    box sup counts |cross terms| and gives more)."""
    from shieldkit.safety.plan_layer import _vertex_bound

    P = np.diag([1.0, 2.0, 1.0, 1.0])
    z = np.array([[[1.0, 0.0, 0.0, 0.0]]])
    MG = np.zeros((1, 1, 4, 2))
    MG[0, 0, 0, 0], MG[0, 0, 1, 1] = 0.5, 0.5
    e = np.zeros((1, 1, 4))

    class Ctx:
        pass

    ctx = Ctx()
    ctx.P, ctx.absP, ctx.c = P, np.abs(P), 3.0
    b = _vertex_bound(ctx, z, MG, e)[0]
    assert b == pytest.approx(2.75, rel=1e-12) and b >= 2.75
    # with an error box e the bound grows by the norm of e and still encloses dense samples
    e2 = np.full((1, 1, 4), 0.01)
    b2 = _vertex_bound(ctx, z, MG, e2)[0]
    rng = np.random.default_rng(0)
    d = rng.uniform(-1, 1, (20000, 2))
    d[::2] = np.sign(d[::2])  # half of them at the vertices, where V peaks
    eps = rng.uniform(-0.01, 0.01, (20000, 4))
    eps[::4] = 0.01 * np.sign(eps[::4])
    X = z[0, 0] + d @ MG[0, 0].T + eps
    assert b2 >= np.einsum("ni,ij,nj->n", X, P, X).max() > 2.75
