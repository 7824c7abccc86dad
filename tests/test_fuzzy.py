"""IT2 sets from input uncertainty and type reduction (DESIGN §4)."""

import itertools
import warnings

import numpy as np
import pyit2fls
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.fuzzy import (
    IT2RuleBase,
    IT2Set,
    ShoulderLeft,
    ShoulderRight,
    Tri,
    exact_interval,
    nie_tan,
    sampled_offsets,
    sampled_output,
    weighted_average,
)

FAST = settings(max_examples=150, deadline=None)
finite = st.floats(-5, 5, allow_nan=False, allow_infinity=False)


@st.composite
def mfs(draw):
    kind = draw(st.sampled_from(["tri", "left", "right"]))
    n = 3 if kind == "tri" else 2
    gaps = draw(st.lists(st.floats(0.05, 3.0), min_size=n - 1, max_size=n - 1))
    start = draw(st.floats(-3, 3))
    pts = np.concatenate([[start], start + np.cumsum(gaps)])
    return {"tri": Tri, "left": ShoulderLeft, "right": ShoulderRight}[kind](*pts)


# --------------------------------------------------------------------------- type-1 sets


def test_type1_shapes_by_hand():
    v = np.array([-1.0, -0.5, 0.0, 0.25, 1.0, 2.0])
    np.testing.assert_allclose(Tri(-1, 0, 1)(v), [0, 0.5, 1, 0.75, 0, 0])
    np.testing.assert_allclose(ShoulderLeft(-0.5, 0.5)(v), [1, 1, 0.5, 0.25, 0, 0])
    np.testing.assert_allclose(ShoulderRight(-0.5, 0.5)(v), [0, 0, 0.5, 0.75, 1, 1])


@pytest.mark.parametrize("bad", [lambda: Tri(0, 0, 1), lambda: Tri(1, 0, 2),
                                 lambda: ShoulderLeft(1, 1), lambda: ShoulderRight(0, np.nan),
                                 lambda: IT2Set(Tri(-1, 0, 1), -0.1)])
def test_invalid_sets_raise_config_error(bad):
    with pytest.raises(ConfigError):
        bad()


# --------------------------------------------------------------------------- IT2 sets


@FAST
@given(mf=mfs(), delta=st.floats(0, 1.0), v=st.lists(finite, min_size=1, max_size=20))
def test_it2_bounds_ordered_in_unit_interval_and_bracket_mu(mf, delta, v):
    v = np.array(v)
    s = IT2Set(mf, delta)
    lo, up = s.lower(v), s.upper(v)
    mu = mf(v)
    assert np.all((lo >= 0) & (lo <= 1) & (up >= 0) & (up <= 1))
    assert np.all(lo <= up)
    assert np.all(lo <= mu + 1e-15) and np.all(mu <= up + 1e-15)


@FAST
@given(mf=mfs(), v=st.lists(finite, min_size=1, max_size=20))
def test_it2_with_zero_delta_equals_type1(mf, v):
    v = np.array(v)
    s = IT2Set(mf, 0.0)
    np.testing.assert_array_equal(s.lower(v), mf(v))
    np.testing.assert_array_equal(s.upper(v), mf(v))


@FAST
@given(mf=mfs(), delta=st.floats(0.001, 1.0), v=st.lists(finite, min_size=1, max_size=10))
def test_it2_bounds_are_the_exact_extrema_over_the_interval(mf, delta, v):
    """Dense sampling of [v-δ, v+δ] (plus the breakpoints inside) never beats the
    closed form, and gets within the grid's resolution of it."""
    v = np.array(v)
    s = IT2Set(mf, delta)
    t = np.linspace(-1, 1, 2001)
    w = v[:, None] + delta * t[None, :]
    vals = mf(w)
    # add the breakpoints inside each interval: the true extrema are attained there
    bp = np.array(mf.breakpoints)
    inside = (bp[None, :] >= v[:, None] - delta) & (bp[None, :] <= v[:, None] + delta)
    bpv = np.where(inside, mf(bp)[None, :], np.nan)
    dense_max = np.fmax(vals.max(1), np.nanmax(np.c_[bpv, np.full(len(v), np.nan)], axis=1))
    dense_min = np.fmin(vals.min(1), np.nanmin(np.c_[bpv, np.full(len(v), np.nan)], axis=1))
    np.testing.assert_allclose(s.upper(v), dense_max, atol=1e-12)
    np.testing.assert_allclose(s.lower(v), dense_min, atol=1e-12)


@FAST
@given(mfs=st.lists(mfs(), min_size=1, max_size=4), delta=st.floats(0, 1.0),
       v=st.lists(finite, min_size=1, max_size=20))
def test_rulebase_compiled_bounds_equal_it2set(mfs, delta, v):
    """The rule base's compiled membership bounds equal IT2Set's (breakpoint rule)."""
    rb = IT2RuleBase(sets=(tuple(mfs),), antecedents=[[k] for k in range(len(mfs))],
                     consequents=np.zeros(len(mfs)), delta=[delta])
    x = np.array(v)[:, None]
    lower, upper = rb.membership_bounds(x)
    for k, mf in enumerate(mfs):
        s = IT2Set(mf, delta)
        np.testing.assert_allclose(lower[:, k], s.lower(x[:, 0]), rtol=0, atol=1e-15)
        np.testing.assert_allclose(upper[:, k], s.upper(x[:, 0]), rtol=0, atol=1e-15)
    fl, fu = rb.firing_interval(x)
    np.testing.assert_array_equal(fl, lower)
    np.testing.assert_array_equal(fu, upper)
    np.testing.assert_allclose(rb.memberships(x), np.stack([m(x[:, 0]) for m in mfs], 1),
                               rtol=0, atol=1e-15)


def test_it2_tri_by_hand():
    s = IT2Set(Tri(-1, 0, 1), 0.1)
    v = np.array([-1.2, -1.05, 0.0, 0.05, 0.5, 1.1])
    np.testing.assert_allclose(s.upper(v), [0, 0.05, 1, 1, 0.6, 0], atol=1e-15)
    np.testing.assert_allclose(s.lower(v), [0, 0, 0.9, 0.85, 0.4, 0], atol=1e-15)


def test_it2_upper_uses_the_peak_inside_the_interval():
    # endpoints alone would give max(mu(-0.1), mu(0.1)) = 0.9; the peak at 0 gives 1
    s = IT2Set(Tri(-1, 0, 1), 0.1)
    assert s.upper(np.array([0.0]))[0] == 1.0
    # shoulder: min over [0.9, 1.1] of a shoulder falling 1 -> 0 on [0, 1] is 0
    sl = IT2Set(ShoulderLeft(0, 1), 0.1)
    assert sl.lower(np.array([1.0]))[0] == 0.0 and sl.upper(np.array([1.0]))[0] == pytest.approx(0.1)


# --------------------------------------------------------------------------- type reduction


@st.composite
def firing(draw, max_rules=9):
    r = draw(st.integers(1, max_rules))
    n = draw(st.integers(1, 6))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 1, (n, r))
    b = rng.uniform(0, 1, (n, r))
    # some exact zeros and some degenerate (lower == upper) intervals
    a[rng.uniform(size=(n, r)) < 0.2] = 0.0
    fl, fu = np.minimum(a, b), np.maximum(a, b)
    eq = rng.uniform(size=(n, r)) < 0.1
    fl[eq] = fu[eq]
    y = rng.uniform(-2, 2, r)
    if draw(st.booleans()) and r > 1:
        y[rng.integers(r)] = y[0]  # tied consequents
    return fl, fu, y


def _vertex_interval(fl, fu, y):
    """Brute force over all 2^R vertices of the firing box (exact for a ratio of
    linear functions, whose extrema over a box are at vertices)."""
    best_l, best_r = np.inf, -np.inf
    for choice in itertools.product((0, 1), repeat=len(y)):
        f = np.where(np.array(choice, bool), fu, fl)
        if f.sum() > 0:
            val = (f * y).sum() / f.sum()
            best_l, best_r = min(best_l, val), max(best_r, val)
    return (0.0, 0.0) if not np.isfinite(best_l) else (best_l, best_r)


@FAST
@given(firing(max_rules=8))
def test_exact_interval_equals_vertex_enumeration(sys_):
    fl, fu, y = sys_
    y_l, y_r = exact_interval(fl, fu, y)
    for i in range(fl.shape[0]):
        bl, br = _vertex_interval(fl[i], fu[i], y)
        assert y_l[i] == pytest.approx(bl, abs=1e-12)
        assert y_r[i] == pytest.approx(br, abs=1e-12)


@FAST
@given(firing())
def test_exact_interval_and_nie_tan_match_pyit2fls_km_and_nt(sys_):
    fl, fu, y = sys_
    y_l, y_r = exact_interval(fl, fu, y)
    nt = nie_tan(fl, fu, y)
    for i in range(fl.shape[0]):
        if fu[i].sum() == 0:  # pyit2fls returns (0, 0) / 0 here as well, via trim()
            continue
        iv = np.c_[y, y, fl[i], fu[i]]
        assert nt[i] == pytest.approx(pyit2fls.NT_algorithm(iv.copy()), abs=1e-6)
        if len(y) == 1:
            # pyit2fls's KM returns NaN for y_r of a single rule with zero lower firing
            continue
        kl, kr = pyit2fls.KM_algorithm(iv.copy())
        assert y_l[i] == pytest.approx(kl, abs=1e-6) and y_r[i] == pytest.approx(kr, abs=1e-6)


@FAST
@given(firing())
def test_pyit2fls_ekm_result_lies_inside_the_exact_interval(sys_):
    """pyit2fls 0.9's EKM_algorithm is not always optimal (about 1 in 3 random systems
    it stops at a sub-optimal switch point, e.g. y_l 0.54355 vs the true 0.54225); its
    answer is still a feasible weighted average, so it must lie inside ours."""
    fl, fu, y = sys_
    y_l, y_r = exact_interval(fl, fu, y)
    for i in range(fl.shape[0]):
        if fu[i].sum() == 0 or len(y) == 1:
            continue
        el, er = pyit2fls.EKM_algorithm(np.c_[y, y, fl[i], fu[i]])
        assert y_l[i] <= el + 1e-9 and er <= y_r[i] + 1e-9


def test_pyit2fls_ekm_suboptimal_case_ours_matches_km_and_vertices():
    fl = np.array([0.60663578, 0.0, 0.54362499])
    fu = np.array([0.63696169, 0.72949656, 0.54362499])
    y = np.array([0.46154045, -0.46528978, 1.98883974])
    y_l, y_r = exact_interval(fl, fu, y)
    bl, br = _vertex_interval(fl, fu, y)
    kl, kr = pyit2fls.KM_algorithm(np.c_[y, y, fl, fu])
    assert float(y_l) == pytest.approx(bl, abs=1e-12) == pytest.approx(kl, abs=1e-9)
    assert float(y_r) == pytest.approx(br, abs=1e-12) == pytest.approx(kr, abs=1e-9)


@FAST
@given(firing(), st.integers(0, 10_000))
def test_nie_tan_and_any_type1_weighting_lie_inside_interval(sys_, seed):
    fl, fu, y = sys_
    y_l, y_r = exact_interval(fl, fu, y)
    nt = nie_tan(fl, fu, y)
    fired = fu.sum(1) > 0
    assert np.all(y_l <= y_r)
    assert np.all(nt[fired] >= y_l[fired] - 1e-12) and np.all(nt[fired] <= y_r[fired] + 1e-12)
    w = fl + np.random.default_rng(seed).uniform(size=fl.shape) * (fu - fl)
    t1 = weighted_average(w, y)
    ok = w.sum(1) > 0
    assert np.all(t1[ok] >= y_l[ok] - 1e-12) and np.all(t1[ok] <= y_r[ok] + 1e-12)


def test_zero_firing_gives_zero_without_nan_or_warning():
    fl = np.zeros((3, 4))
    fu = np.zeros((3, 4))
    fu[1] = [0, 0.5, 0, 0]
    y = np.array([-1.0, 0.5, 2.0, 3.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        y_l, y_r = exact_interval(fl, fu, y)
        nt = nie_tan(fl, fu, y)
    np.testing.assert_array_equal(y_l, [0, 0.5, 0])
    np.testing.assert_array_equal(y_r, [0, 0.5, 0])
    np.testing.assert_array_equal(nt, [0, 0.5, 0])


def test_interval_by_hand():
    # two rules, y = (0, 1); f1 in [1, 1], f2 in [0, 1]: y_l = 0, y_r = 1/2
    y_l, y_r = exact_interval(np.array([[1.0, 0.0]]), np.array([[1.0, 1.0]]), np.array([0.0, 1.0]))
    assert (y_l[0], y_r[0]) == (0.0, 0.5)
    assert nie_tan(np.array([[1.0, 0.0]]), np.array([[1.0, 1.0]]), np.array([0.0, 1.0]))[0] == 1 / 3


# --------------------------------------------------------------------------- rule bases


def random_rulebase(seed: int, delta_scale: float = 0.3) -> IT2RuleBase:
    rng = np.random.default_rng(seed)
    d = int(rng.integers(1, 4))
    sets = []
    for _ in range(d):
        k = int(rng.integers(1, 4))
        var = []
        for _ in range(k):
            kind = rng.integers(3)
            pts = np.sort(rng.uniform(-2, 2, 3))
            pts = pts + np.array([0.0, 0.05, 0.1])  # strictly increasing
            var.append(Tri(*pts) if kind == 0 else ShoulderLeft(*pts[:2]) if kind == 1
                       else ShoulderRight(*pts[:2]))
        sets.append(tuple(var))
    r = int(rng.integers(1, 10))
    ante = np.stack([rng.integers(0, len(s), r) for s in sets], axis=1)
    return IT2RuleBase(sets=tuple(sets), antecedents=ante, consequents=rng.uniform(-1, 1, r),
                       delta=rng.uniform(0, delta_scale, d))


@pytest.mark.parametrize("seed", range(40))
def test_sampled_output_lies_inside_interval_on_random_systems(seed):
    rb = random_rulebase(seed)
    x = np.random.default_rng(1000 + seed).uniform(-2.5, 2.5, (200, rb.n_inputs))
    y_l, y_r = rb.interval(x)
    for shared in (True, False):
        s = sampled_output(rb, x, n_samples=20, rng=seed, shared=shared)
        assert np.all(np.isfinite(s))
        assert np.all(s >= y_l - 1e-12) and np.all(s <= y_r + 1e-12)
    nt = rb.output(x, "nie-tan")
    assert np.all(nt >= y_l - 1e-12) and np.all(nt <= y_r + 1e-12)
    ex = rb.output(x, "exact")
    np.testing.assert_allclose(ex, 0.5 * (y_l + y_r))


def test_sampled_output_is_deterministic_given_seed_and_generator():
    rb = random_rulebase(3)
    x = np.random.default_rng(0).uniform(-2, 2, (50, rb.n_inputs))
    a = sampled_output(rb, x, rng=7)
    b = sampled_output(rb, x, rng=7)
    c = sampled_output(rb, x, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    assert not np.array_equal(a, sampled_output(rb, x, rng=8))


def test_sampled_offsets_bounds_and_antithetic_mean_zero():
    d = np.array([0.05, 0.02])
    off = sampled_offsets(d, 20, rng=0)
    assert off.shape == (20, 2) and np.all(np.abs(off) <= d)
    anti = sampled_offsets(d, 20, rng=0, antithetic=True)
    assert np.all(np.abs(anti) <= d)
    np.testing.assert_allclose(anti.mean(0), 0.0, atol=1e-17)
    assert sampled_offsets(d, 5, rng=0, batch=3).shape == (3, 5, 2)
    with pytest.raises(ConfigError):
        sampled_offsets(d, 0)


def test_sampled_output_equals_hand_average_of_type1_outputs():
    rb = random_rulebase(5)
    x = np.random.default_rng(2).uniform(-1, 1, (4, rb.n_inputs))
    off = sampled_offsets(rb.delta, 20, rng=11)
    got = sampled_output(rb, x, offsets=off)
    for i in range(4):
        t1 = rb.type1_output(x[i] + off)
        fired = rb.firing(x[i] + off).sum(1) > 0
        if fired.any():
            assert got[i] == pytest.approx(t1[fired].mean(), abs=1e-12)


def test_sampled_output_falls_back_to_nie_tan_when_no_sample_fires():
    # one rule on tri(0, 1, 2); at v = -0.01 with delta 0.05 the FOU fires (upper 0.04)
    # but offsets all pointing left fire nothing
    rb = IT2RuleBase(sets=((Tri(0, 1, 2),),), antecedents=[[0]], consequents=[0.7], delta=[0.05])
    x = np.array([[-0.01]])
    off = -np.full((20, 1), 0.04)
    assert sampled_output(rb, x, offsets=off)[0] == pytest.approx(0.7)
    assert sampled_output(rb, np.array([[-5.0]]), offsets=off)[0] == 0.0


@pytest.mark.parametrize("method", ["nie-tan", "exact", "sampled"])
def test_batched_equals_per_sample(method):
    rb = random_rulebase(9)
    x = np.random.default_rng(3).uniform(-2, 2, (64, rb.n_inputs))
    batch = rb.output(x, method, rng=5)
    single = np.array([rb.output(x[i : i + 1], method, rng=5)[0] for i in range(64)])
    np.testing.assert_allclose(batch, single, rtol=0, atol=1e-12)


@pytest.mark.parametrize("method", ["nie-tan", "exact"])
def test_large_batches_are_chunked_transparently(method):
    rb = random_rulebase(21)
    n = 2 * IT2RuleBase.CHUNK + 37
    x = np.random.default_rng(6).uniform(-2, 2, (n, rb.n_inputs))
    whole = rb.output(x, method)
    pieces = np.concatenate([rb.output(x[i : i + 300], method) for i in range(0, n, 300)])
    np.testing.assert_allclose(whole, pieces, rtol=0, atol=1e-15)
    y_l, y_r = rb.interval(x)
    assert y_l.shape == y_r.shape == (n,)


@pytest.mark.parametrize("seed", range(30))
@pytest.mark.parametrize("method", ["nie-tan", "exact"])
def test_plain_float_single_input_path_equals_batched(method, seed):
    rb = random_rulebase(seed)
    x = np.random.default_rng(seed).uniform(-2.5, 2.5, (40, rb.n_inputs))
    x[:10] = np.round(x[:10], 1)  # land on / near breakpoints
    batch = rb.output(x, method)
    one = np.array([rb.output_one(row, method) for row in x])
    np.testing.assert_allclose(one, batch, rtol=0, atol=1e-12)


def test_zero_delta_collapses_every_method_to_type1():
    rb = random_rulebase(12, delta_scale=0.0)
    x = np.random.default_rng(4).uniform(-2, 2, (100, rb.n_inputs))
    t1 = rb.type1_output(x)
    y_l, y_r = rb.interval(x)
    np.testing.assert_allclose(y_l, t1, atol=1e-12)
    np.testing.assert_allclose(y_r, t1, atol=1e-12)
    for m in ("nie-tan", "exact", "sampled"):
        np.testing.assert_allclose(rb.output(x, m), t1, atol=1e-12)


def test_rulebase_validation():
    sets = ((Tri(-1, 0, 1), ShoulderRight(0, 1)),)
    with pytest.raises(ConfigError, match="antecedents"):
        IT2RuleBase(sets=sets, antecedents=[[2]], consequents=[0.0], delta=[0.1])
    with pytest.raises(ConfigError, match="consequents"):
        IT2RuleBase(sets=sets, antecedents=[[0], [1]], consequents=[0.0], delta=[0.1])
    with pytest.raises(ConfigError, match="delta"):
        IT2RuleBase(sets=sets, antecedents=[[0]], consequents=[0.0], delta=[0.1, 0.2])
    rb = IT2RuleBase(sets=sets, antecedents=[[0]], consequents=[0.0], delta=[0.1])
    with pytest.raises(ConfigError, match="method"):
        rb.output(np.zeros((1, 1)), "centroid")
    with pytest.raises(ValueError, match="shape"):
        rb.output(np.zeros((1, 2)))
