"""The plan certificate's additive model-error set (safety/plan_bounds.py, issue 8 §3): w_j is
evaluated on the enclosure of x_{j−1}, joins e_j exactly, and propagates through |J| and the
Lagrange remainder; None is the robust certificate, bit for bit."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_soundness_plans import BOX, FORCES, GAIN_BOX, THV, _aug, _ctx

from shieldkit.safety.plan_bounds import _step_node
from shieldkit.safety.plans import PLAN_P, certify_backup_plans
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, step

W = np.array([1e-4, 2e-4, 3e-5, 4e-4])


def _const(w):
    return lambda lo, hi, force: np.broadcast_to(w, lo.shape).copy()


def _sampled_start(ctx, G, xc, rng, model_error, n: int = 48):
    """One parameter sub-box of ``ctx`` with ``model_error``, n true starts in the zonotope
    x_c + G d (12 of them vertices, a quarter at the parameter box's end) and the start node."""
    sub = replace(ctx, G=_aug(ctx), model_error=model_error)
    s = rng.integers(ctx.S.shape[0])
    sub = replace(sub, S=ctx.S[s : s + 1])
    d = rng.uniform(-1, 1, (n, G.shape[1]))
    d[:12] = np.sign(d[:12])
    dp = rng.uniform(-1, 1, (n, ctx.pidx.size))
    dp[::4] = 1.0
    p = np.broadcast_to(ctx.S[s], (n, 4)).copy()
    p[:, ctx.pidx] += dp * ctx.rp
    x = np.array(xc)[None] + d @ G.T
    z, MG, e = np.array(xc)[None, None].copy(), sub.G[None, None].copy(), np.zeros((1, 1, 4))
    return sub, p, x, z, MG, e, np.column_stack([d, dp])


def _node0(ctx, xc=(0.05, -0.1, 0.02, 0.1)):
    ns = ctx.S.shape[0]
    G = _aug(ctx)
    z = np.broadcast_to(np.array(xc), (1, ns, 4)).copy()
    return replace(ctx, G=G), z, np.broadcast_to(G, (1, ns) + G.shape).copy(), np.zeros((1, ns, 4))


def test_a_constant_model_error_adds_exactly_and_propagates_through_J_and_the_remainder():
    sub, z0, MG0, e0 = _node0(_ctx(np.diag([0.01, 0.02, 0.005, 0.02])))
    with_w = replace(sub, model_error=_const(W))
    z1, M1, e1 = _step_node(sub, z0, MG0, e0, 1)
    z1w, M1w, e1w = _step_node(with_w, z0, MG0, e0, 1)
    assert np.array_equal(z1, z1w) and np.array_equal(M1, M1w)  # the center and generators do not move
    assert np.array_equal(e1w, e1 + W)
    # step 2 is the robust recursion started from e_1 + w, plus w: through |J|, Δ and the float floor
    z2, M2, e2 = _step_node(sub, z1, M1, e1 + W, 0)
    z2w, M2w, e2w = _step_node(with_w, z1w, M1w, e1w, 0)
    assert np.array_equal(e2w, e2 + W) and np.array_equal(z2, z2w) and np.array_equal(M2, M2w)
    # and w_1 really is propagated, not only added once per step
    _, _, e2r = _step_node(sub, z1, M1, e1, 0)
    assert np.all(e2w - e2r > 1.5 * W)


def test_a_zero_model_error_is_bit_identical_to_none():
    sub, z, MG, e = _node0(_ctx(np.diag([0.01, 0.02, 0.005, 0.02])))
    zero = replace(sub, model_error=_const(np.zeros(4)))
    for a in (1, 0, 0, 1):
        r0, r1 = _step_node(sub, z, MG, e, a), _step_node(zero, z, MG, e, a)
        for u, v in zip(r0, r1, strict=True):
            assert u.tobytes() == v.tobytes()
        z, MG, e = r0


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.tuples(st.floats(-0.3, 0.3), st.floats(-1.0, 1.0), st.floats(-0.15, 0.15), st.floats(-1.0, 1.0)),
       st.floats(1e-4, 0.01), st.lists(st.integers(0, 1), min_size=1, max_size=6), st.integers(0, 2**31 - 1),
       st.sampled_from([BOX, GAIN_BOX]))
def test_disturbed_true_trajectories_stay_inside_the_propagated_zonotope(xc, h, seq, seed, box):
    """True plant = parametric step + a state-dependent disturbance |g(x)| ≤ a|x| + b, and the
    model error is that bound taken over the box it is given: |x_j − z_j − M_j[d; d_p]| ≤ e_j,
    and every box handed to the model error contains the true x_{j−1}."""
    rng = np.random.default_rng(seed)
    G = np.diag([h, 2 * h, h / 2, 2 * h]) @ rng.uniform(0.5, 1.0, (4, 4))
    ctx = _ctx(G, box=box)
    a_rel, b_abs = np.array([1e-3, 2e-3, 1e-3, 3e-3]), np.array([1e-5, 5e-5, 1e-5, 1e-4])
    boxes = []

    def model_error(lo, hi, force):
        boxes.append((lo.copy(), hi.copy()))
        return a_rel * np.maximum(np.abs(lo), np.abs(hi)) + b_abs

    sub, p, x, z, MG, e, daug = _sampled_start(ctx, G, xc, rng, model_error)
    for a in seq:
        if np.any(np.abs(z[0, 0]) > ctx.valid) or np.any(np.abs(x) > ctx.bound) or np.abs(x[:, 2]).max() > THV:
            break  # outside the region: the certificate refuses such nodes
        z, MG, e = _step_node(sub, z, MG, e, a)
        lo, hi = boxes[-1]
        assert np.all((lo[0] <= x) & (x <= hi[0])), "the model error was asked about a box that misses x_{j-1}"
        g = rng.choice([-1.0, 1.0], x.shape) * (a_rel * np.abs(x) + b_abs)  # worst-case sign, full size
        x = step(x, FORCES[a] * p[:, 3], NOMINAL, masspole=p[:, 0]) + g
        pred = z[0, 0] + daug @ MG[0, 0].T
        assert np.all(np.abs(x - pred) <= e[0, 0]), (np.abs(x - pred).max(0), e[0, 0])


def test_without_the_model_error_the_disturbed_trajectories_escape():
    """The test above can fail: the same disturbance, certified without w, leaves e_j."""
    G = np.diag([1e-3, 2e-3, 5e-4, 2e-3])
    ctx = _ctx(G)
    sub = replace(ctx, G=_aug(ctx), S=ctx.S[:1])
    x = np.array([[0.05, -0.1, 0.02, 0.1]])
    z, MG, e = x[None].copy(), sub.G[None, None].copy(), np.zeros((1, 1, 4))
    for a in (1, 0, 1):
        z, MG, e = _step_node(sub, z, MG, e, a)
        x = step(x, FORCES[a], NOMINAL, masspole=ctx.S[0, 0]) + W
    assert np.any(np.abs(x - z[0]) > e[0, 0])


@pytest.mark.parametrize("bad,match", [
    (lambda lo, hi, f: np.zeros((1, 4)), "must return"),
    (lambda lo, hi, f: -np.ones(lo.shape), ">= 0"),
    (lambda lo, hi, f: np.full(lo.shape, np.nan), ">= 0"),
])
def test_a_bad_model_error_is_refused_naming_it(bad, match):
    sub, z, MG, e = _node0(_ctx(np.diag([0.01, 0.02, 0.005, 0.02])))
    with pytest.raises(ConfigError, match=f"model_error.*{match}"):
        _step_node(replace(sub, model_error=bad), np.repeat(z, 3, 0), np.repeat(MG, 3, 0), np.repeat(e, 3, 0), 0)
    with pytest.raises(ConfigError, match="model_error"):
        certify_backup_plans(PLAN_P, cells=4, model_error=np.zeros(4))


TINY = dict(cells=6, horizon=2, param_box=BOX, noise=np.array([0.0, 0.0, 0.01, 0.01]), level_fractions=(0.5,),
            n_workers=1, max_split=0)


def test_certificate_with_zero_band_is_the_robust_one_and_a_band_only_loosens_it():
    robust = certify_backup_plans(PLAN_P, **TINY)
    zero = certify_backup_plans(PLAN_P, model_error=_const(np.zeros(4)), **TINY)
    banded = certify_backup_plans(PLAN_P, model_error=_const(10 * W), **TINY)
    for name in ("plan", "plan_length", "one_step", "upper_next_v", "plan_ratio", "needed", "c0_need"):
        assert getattr(robust, name).tobytes() == getattr(zero, name).tobytes(), name
    assert not robust.model_error and banded.model_error
    both = robust.needed & banded.needed
    assert np.all(banded.upper_next_v[both] >= robust.upper_next_v[both])
    assert np.any(banded.upper_next_v[both] > robust.upper_next_v[both])
    assert banded.one_step[both].sum() <= robust.one_step[both].sum()


# --------------------------------------------------------------------------- the signed (lo, hi) form

#: a drift and half width with exact binary sums, so the computed midpoint is D and r = next_up(HW)
D = np.array([2.0**-12, -(2.0**-10), 2.0**-14, 2.0**-9])
HW = np.array([2.0**-16, 2.0**-15, 2.0**-18, 2.0**-14])


def _pair(drift, half):
    return lambda lo, hi, force: (np.broadcast_to(drift - half, lo.shape).copy(),
                                  np.broadcast_to(drift + half, lo.shape).copy())


def test_a_constant_signed_drift_shifts_the_centre_by_exactly_the_drift():
    """z_j = fl(F(z_{j−1}) + D) at every step (the plant's own step plus the drift, recomputed
    here), M_j is the robust recursion's at those centres, and e_1 gets exactly next_up(HW) + U64|z_1|."""
    from shieldkit.safety.plan_bounds import U64

    sub, z, MG, e = _node0(_ctx(np.diag([0.01, 0.02, 0.005, 0.02])))
    signed = replace(sub, model_error=_pair(D, HW))
    S = sub.S
    expect = z.copy()
    zrob, Mrob, erob = z, MG, e  # the robust trajectory, for the size of the shift
    for j, a in enumerate((1, 0, 0, 1, 0)):
        zr, Mr, er = _step_node(sub, z, MG, e, a)  # the robust step from the same node
        z1, M1, e1 = _step_node(signed, z, MG, e, a)
        u = FORCES[a] * S[None, :, 3]
        expect = step(expect, u, NOMINAL, masspole=S[None, :, 0], length=S[None, :, 1], masscart=S[None, :, 2]) + D
        assert np.array_equal(z1, expect), j
        assert np.array_equal(z1, zr + D) and np.array_equal(M1, Mr)
        assert np.array_equal(e1, er + np.nextafter(HW, np.inf) + U64 * np.abs(z1))
        z, MG, e = z1, M1, e1
        zrob, Mrob, erob = _step_node(sub, zrob, Mrob, erob, a)
    # the drift really moved the centre: 5 steps of D, carried by the dynamics, not a rounding
    assert np.all(np.abs(z - zrob) > 1e-4)


def test_a_point_pair_is_the_symmetric_bound_on_a_moved_centre():
    """(−U, U) has midpoint 0: the centre stays and e gets next_up(U) (vs U for the array form)."""
    sub, z, MG, e = _node0(_ctx(np.diag([0.01, 0.02, 0.005, 0.02])))
    z_a, M_a, e_a = _step_node(replace(sub, model_error=_const(W)), z, MG, e, 1)
    z_p, M_p, e_p = _step_node(replace(sub, model_error=_pair(np.zeros(4), W)), z, MG, e, 1)
    assert np.array_equal(z_a, z_p) and np.array_equal(M_a, M_p)
    assert np.all(e_p >= e_a) and np.all(e_p - e_a <= 4 * np.spacing(e_a) + 1e-300 + 2.0**-53 * np.abs(z_p))


@pytest.mark.parametrize("bad,match", [
    (lambda lo, hi, f: (np.ones(lo.shape), np.zeros(lo.shape)), "lo <= hi"),
    (lambda lo, hi, f: (np.zeros((1, 4)), np.zeros((1, 4))), "must return"),
    (lambda lo, hi, f: (np.zeros(lo.shape), np.full(lo.shape, np.inf)), "finite"),
    (lambda lo, hi, f: (np.zeros(lo.shape),) * 3, "must return"),
])
def test_a_bad_signed_model_error_is_refused_naming_it(bad, match):
    sub, z, MG, e = _node0(_ctx(np.diag([0.01, 0.02, 0.005, 0.02])))
    with pytest.raises(ConfigError, match=f"model_error.*{match}"):
        _step_node(replace(sub, model_error=bad), np.repeat(z, 3, 0), np.repeat(MG, 3, 0), np.repeat(e, 3, 0), 0)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.tuples(st.floats(-0.3, 0.3), st.floats(-1.0, 1.0), st.floats(-0.15, 0.15), st.floats(-1.0, 1.0)),
       st.floats(1e-4, 0.01), st.lists(st.integers(0, 1), min_size=1, max_size=6), st.integers(0, 2**31 - 1),
       st.sampled_from([BOX, GAIN_BOX]))
def test_signed_disturbance_trajectories_stay_inside_the_shifted_zonotope(xc, h, seq, seed, box):
    """True plant = parametric step + g(x) with g = d0 + A x + s ⊙ hw, |s| ≤ 1 (vertices included),
    and the model error is g's exact range over the box it is given, as a (lo, hi) pair: dense
    true trajectories satisfy |x_j − z_j − M_j[d; d_p]| ≤ e_j about the *shifted* centre, and
    every box handed to the model error contains the true x_{j−1}."""
    rng = np.random.default_rng(seed)
    G = np.diag([h, 2 * h, h / 2, 2 * h]) @ rng.uniform(0.5, 1.0, (4, 4))
    ctx = _ctx(G, box=box)
    d0 = rng.uniform(-1, 1, 4) * np.array([2e-4, 2e-3, 1e-4, 4e-3])
    A = rng.uniform(-1, 1, 4) * np.array([1e-3, 5e-3, 1e-3, 1e-2])  # diagonal: the range over a box is exact
    hw = np.array([1e-6, 2e-5, 1e-6, 4e-5])
    boxes = []

    def model_error(lo, hi, force):
        boxes.append((lo.copy(), hi.copy()))
        a, b = A * lo, A * hi
        # outward by one relative ulp-scale step: the float products and sums round
        g_lo = np.nextafter(d0 + np.minimum(a, b) - hw, -np.inf) - 1e-15
        g_hi = np.nextafter(d0 + np.maximum(a, b) + hw, np.inf) + 1e-15
        return g_lo, g_hi

    sub, p, x, z, MG, e, daug = _sampled_start(ctx, G, xc, rng, model_error)
    moved = 0.0
    for a in seq:
        if np.any(np.abs(z[0, 0]) > ctx.valid) or np.any(np.abs(x) > ctx.bound) or np.abs(x[:, 2]).max() > THV:
            break  # outside the region: the certificate refuses such nodes
        z_r = _step_node(replace(sub, model_error=None), z, MG, e, a)[0]
        z, MG, e = _step_node(sub, z, MG, e, a)
        moved = max(moved, float(np.abs(z - z_r).max()))
        lo, hi = boxes[-1]
        assert np.all((lo[0] <= x) & (x <= hi[0])), "the model error was asked about a box that misses x_{j-1}"
        sgn = rng.uniform(-1, 1, x.shape)
        sgn[::3] = np.sign(sgn[::3])
        g = d0 + A * x + sgn * hw
        x = step(x, FORCES[a] * p[:, 3], NOMINAL, masspole=p[:, 0]) + g
        pred = z[0, 0] + daug @ MG[0, 0].T
        assert np.all(np.abs(x - pred) <= e[0, 0]), (np.abs(x - pred).max(0), e[0, 0])
    assert moved > 0 or len(boxes) == 0  # the centre did move (d0 ≠ 0): the test is about the shift


KW_DRIFT = dict(cells=12, horizon=5, param_box=BOX, noise=np.zeros(4), level_fractions=(0.5,), n_workers=1,
                max_split=1, reset_box=0.0, decrease_epsilon=0.02)


def test_a_signed_drift_certifies_where_its_symmetric_bound_does_not():
    """A constant drift D ± 1e-5: as |D| + 1e-5 about the unmoved centre some cells lose their
    plan (the error accumulates in e_j in every direction); as a moved centre every cell keeps
    one.  (Measured: 30 of 11 584 cells fail symmetric, 0 signed.)"""
    drift = 5e-4 * np.array([0.1, 1.0, 0.05, 1.0])
    half = np.full(4, 1e-5)
    sym = certify_backup_plans(PLAN_P, model_error=_const(np.abs(drift) + half), **KW_DRIFT)
    sig = certify_backup_plans(PLAN_P, model_error=_pair(drift, half), **KW_DRIFT)
    assert not sym.certified and sym.n_failed > 0
    assert sig.certified and sig.n_failed == 0 and sig.model_error


def test_the_pipeline_passes_the_signed_band_to_plans_and_the_symmetric_one_to_the_table():
    from shieldkit.offline import band_model_error
    from shieldkit.safety.gp_enclosure import band_interval_or_nominal, band_upper

    band = object()
    assert band_model_error(None) is None
    assert band_model_error(band).func is band_interval_or_nominal and band_model_error(band).args == (band,)
    assert band_model_error(band, signed=False).func is band_upper


def test_the_plans_band_is_joined_with_zero_so_the_nominal_plant_is_covered():
    """band_interval_or_nominal = the hull of band_interval and 0, exactly, on a fitted band whose
    drift is one-signed somewhere (the friction residual): 0 is added where the band excludes it."""
    from shieldkit.safety.data import collect_model_errors
    from shieldkit.safety.gp import fit_gp_band
    from shieldkit.safety.gp_enclosure import band_interval, band_interval_or_nominal

    variant = {"friction_cart": 0.01, "friction_pole": 5e-4, "masspole": [0.08, 0.12],
               "noise": [0, 0, 0.01, 0.01], "noise_seed": 0}
    Z, _, G, _ = collect_model_errors(variant, np.array([2.0, 4.0, 50.0, 10.0]), 400, (PLAN_P, 0.2), seed=0)
    band = fit_gp_band(Z, G, feature_index=(2, 3, 4, 5), max_points=120, seed=0, n_restarts=0)
    rng = np.random.default_rng(1)
    lo = rng.uniform(-0.2, 0.2, (64, 4)) + np.array([0.0, 0.3, 0.0, 0.0])  # x_dot > 0: one friction sign
    hi = lo + 0.01
    a, b = band_interval(band, lo, hi, 10.0)
    a0, b0 = band_interval_or_nominal(band, lo, hi, 10.0)
    assert np.array_equal(a0, np.minimum(a, 0.0)) and np.array_equal(b0, np.maximum(b, 0.0))
    assert np.all(a0 <= 0.0) and np.all(b0 >= 0.0)
    assert np.any((a > 0.0) | (b < 0.0))  # the band alone excludes g = 0 somewhere


def test_the_float_entries_rounding_joins_e_exactly():
    """_step_node adds ctx.entry_round's share r_J δ + r_p · rp to e_j (rows ẋ, θ̇ only), the same
    for every action; with a zero bound it is the bare kernel."""
    sub, z0, MG0, e0 = _node0(_ctx(np.diag([0.01, 0.02, 0.005, 0.02])))
    assert np.all(np.isfinite(sub.entry_round)) and np.all(sub.entry_round > 0)
    r = np.arange(1.0, 15.0) * 1e-3
    base = replace(sub, entry_round=np.zeros(14))
    big = replace(sub, entry_round=r)
    e0 = e0 + 1e-3
    delta = np.abs(MG0).sum(-1) + e0
    add = np.zeros_like(delta)
    add[..., 1] = r[0] * delta[..., 2] + r[1] * delta[..., 3] + r[4 + sub.pidx] @ sub.rp
    add[..., 3] = r[2] * delta[..., 2] + r[3] * delta[..., 3] + r[8 + sub.pidx] @ sub.rp
    for a in (0, 1):
        z_b, M_b, e_b = _step_node(base, z0, MG0, e0, a)
        z_r, M_r, e_r = _step_node(big, z0, MG0, e0, a)
        assert np.array_equal(z_b, z_r) and np.array_equal(M_b, M_r)
        np.testing.assert_allclose(e_r - e_b, add, rtol=1e-12, atol=1e-18)
