"""Soundness of the plan certificate's bounds (safety/plans.py): the Taylor-point region, the
parameter box as an interval, the error recursion against true trajectories, float slack.

Each region test builds the case where the check matters: without it the bound would be
accepted outside the region its derivative enclosures hold on.
"""

from dataclasses import replace

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shieldkit.safety.grid import Grid
from shieldkit.safety.intervals import cartpole_derivative_enclosure, param_dict
from shieldkit.safety.lipschitz import _eval_entries, global_derivative_bound, hessian_enclosure
from shieldkit.safety.plans import (
    F32_REL,
    PLAN_P,
    SLACK,
    _node_checks,
    _param_subboxes,
    _PlanCtx,
    _start_generators,
    _step_node,
)
from shieldkit.synthesis.plant import NOMINAL, step

BOX = {"masspole": (0.08, 0.12)}
TH, THV, THD = NOMINAL.theta_threshold, NOMINAL.theta_threshold + 0.03, 2.8
FORCES = np.array([-10.0, 10.0])


def _ctx(G, n_param=1, c=0.28, box=BOX, theta_valid=THV):
    S, pidx, rp = _param_subboxes(NOMINAL, box, n_param)
    dE = global_derivative_bound((-theta_valid, theta_valid), (-THD, THD), FORCES, NOMINAL, box).dE
    H1, H3 = hessian_enclosure(dE, pidx)
    grid = Grid(lo=-np.ones(4), hi=np.ones(4), shape=(4, 4, 4, 4))
    return _PlanCtx(P=PLAN_P, absP=np.abs(PLAN_P), c=c, grid=grid, Tinv=np.eye(4), G=G, forces=FORCES,
                    params=NOMINAL, S=S, pidx=pidx, rp=rp, H1=H1, H3=H3,
                    bound=np.array([2.4, np.inf, TH, THD]), valid=np.array([np.inf, np.inf, theta_valid, THD]),
                    sb=np.sqrt(c * np.diag(np.linalg.inv(PLAN_P))), horizon=7)


def _aug(ctx):
    return np.concatenate([ctx.G, np.zeros((4, ctx.pidx.size))], axis=1)


# --------------------------------------------------------------------------- the error recursion


GAIN_BOX = {"masspole": (0.08, 0.12), "force_gain": (0.9, 1.1)}


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.tuples(st.floats(-0.3, 0.3), st.floats(-1.0, 1.0), st.floats(-0.18, 0.18), st.floats(-1.5, 1.5)),
       st.floats(1e-4, 0.02), st.lists(st.integers(0, 1), min_size=1, max_size=7), st.integers(0, 2**31 - 1),
       st.sampled_from([BOX, GAIN_BOX]), st.sampled_from([1, 2]))
def test_true_trajectories_stay_inside_the_propagated_zonotope(xc, h, seq, seed, box, n_param):
    """|x_j − z_j − M_j [d; d_p]| ≤ e_j for true starts, true parameters in the box (pole mass,
    and force gain), in each parameter sub-box, every step where the Taylor points and the true
    states are in the region (where the bound is claimed)."""
    rng = np.random.default_rng(seed)
    G = np.diag([h, 2 * h, h / 2, 2 * h]) @ rng.uniform(0.5, 1.0, (4, 4))
    ctx = _ctx(G, n_param=n_param, box=box)
    xc = np.array(xc)[None]
    n = 64
    d = rng.uniform(-1, 1, (n, G.shape[1]))
    d[:16] = np.sign(d[:16])  # zonotope vertices
    s = rng.integers(ctx.S.shape[0])  # one parameter sub-box; true parameters inside it
    names = ("masspole", "length", "masscart", "force_gain")
    dp = rng.uniform(-1, 1, (n, ctx.pidx.size))
    dp[::4] = 1.0  # a corner of the sub-box
    p = np.broadcast_to(ctx.S[s], (n, 4)).copy()
    p[:, ctx.pidx] += dp * ctx.rp
    x = xc + d @ G.T
    Gaug = _aug(ctx)
    z, MG, e = xc[:, None, :].copy(), Gaug[None, None].copy(), np.zeros((1, 1, 4))
    daug = np.column_stack([d, dp])
    sub = replace(ctx, G=Gaug, S=ctx.S[s : s + 1])
    assert {names[i] for i in ctx.pidx} == set(box)
    for a in seq:
        if np.any(np.abs(z[0, 0]) > ctx.valid) or np.any(np.abs(x[:, 2]) > THV) or np.any(np.abs(x[:, 3]) > THD):
            break  # outside the region: the certificate refuses such nodes (tested below)
        z, MG, e = _step_node(sub, z, MG, e, a)
        x = step(x, FORCES[a] * p[:, 3], NOMINAL, masspole=p[:, 0])
        pred = z[0, 0] + daug @ MG[0, 0].T
        assert np.all(np.abs(x - pred) <= e[0, 0]), (np.abs(x - pred).max(0), e[0, 0])


def test_hessian_enclosure_contains_sampled_hessians_with_parameter_cross_terms():
    S, pidx, rp = _param_subboxes(NOMINAL, BOX, 1)
    dE = global_derivative_bound((-THV, THV), (-THD, THD), FORCES, NOMINAL, BOX).dE
    H1, H3 = hessian_enclosure(dE, pidx)
    assert H1.shape == (3, 3)
    rng = np.random.default_rng(3)
    n = 20_000
    V = np.column_stack([rng.uniform(-THV, THV, n), rng.uniform(-THD, THD, n), rng.choice(FORCES, n),
                         rng.uniform(*BOX["masspole"], n), np.full(n, 0.5), np.full(n, 1.0), np.full(n, 1.0)])
    _, H = _eval_entries(NOMINAL.tau, NOMINAL.gravity, V)  # H[:, k, j] = ∂E_k/∂v_j
    for Hb, rows in ((H1, (0, 1, 4)), (H3, (2, 3, 8))):
        sampled = np.abs(H[:, rows][:, :, (0, 1, 3)]).max(0)
        assert np.all(sampled <= Hb)
        assert np.all(Hb[:2, :2] <= 1.6 * sampled[:2, :2] + 1e-6)  # an enclosure, not a blanket
    # the box matters: a pole mass far outside it has larger second derivatives
    V[:, 3] = 1.0
    _, Hout = _eval_entries(NOMINAL.tau, NOMINAL.gravity, V)
    assert np.abs(Hout[:, 2, 0]).max() > H3[0, 0]


def test_parameter_subboxes_cover_the_box():
    for n in (1, 2, 5):
        S, pidx, rp = _param_subboxes(NOMINAL, {"masspole": (0.08, 0.12), "length": (0.45, 0.55)}, n)
        assert list(pidx) == [0, 1] and S.shape == (n * n, 4)
        for k, i in enumerate(pidx):
            lo = (S[:, i] - rp[k]).min()
            hi = (S[:, i] + rp[k]).max()
            assert lo <= (0.08, 0.45)[k] and hi >= (0.12, 0.55)[k]
            # every point of the interval is in some sub-box
            pts = np.linspace((0.08, 0.45)[k], (0.12, 0.55)[k], 1001)
            assert np.all(np.abs(pts[:, None] - np.unique(S[:, i])[None]).min(1) <= rp[k])


# --------------------------------------------------------------------------- the region checks


def _node(ctx, xc, z):
    """_node_checks on one start zonotope whose generators are unchanged (M_j G = G), center z."""
    G = _aug(ctx)
    ns = ctx.S.shape[0]
    MG = np.broadcast_to(G, (1, ns) + G.shape).copy()
    e = np.full((1, ns, 4), 1e-6)
    return _node_checks(replace(ctx, G=G), xc[None], z[None, None].repeat(ns, 1), MG, e, np.array([ctx.c]))


def test_taylor_point_past_the_theta_region_is_refused():
    """A cell straddling the edge of S's box near the θ limit: its start center lies outside,
    and the start-box form keeps every true state inside |θ| ≤ θ_max while the center
    trajectory (the Taylor point) leans past θ_max + margin.  Without the z check the node
    would pass, with the derivative bounds used outside their region."""
    ctx0 = _ctx(np.diag([0.01, 0.01, 0.07, 0.01]))
    sb = ctx0.sb
    xc = np.array([0.0, 0.0, sb[2] + 0.05, 0.0])
    z = xc.copy()
    z[2] = THV + 0.005
    box_lax, *_ = _node(replace(ctx0, valid=np.full(4, np.inf)), xc, z)
    box, *_ = _node(ctx0, xc, z)
    assert box_lax[0], "the case must be one where the true-state bound alone would accept"
    assert not box[0]
    z[2] = THV - 0.005  # inside the region: accepted
    assert _node(ctx0, xc, z)[0][0]


def test_taylor_point_past_the_theta_dot_region_is_refused():
    ctx0 = _ctx(np.diag([0.01, 0.01, 0.004, 1.2]))
    sb = ctx0.sb
    xc = np.array([0.0, 0.0, 0.0, sb[3] + 1.0])
    z = xc.copy()
    z[3] = THD + 0.01
    box_lax, *_ = _node(replace(ctx0, valid=np.full(4, np.inf)), xc, z)
    box, *_ = _node(ctx0, xc, z)
    assert box_lax[0] and not box[0]


def test_x_and_x_dot_are_no_region_the_enclosures_do_not_depend_on_them():
    """The accelerations depend on (θ, θ̇, u, p) only: boxes far out in x, ẋ give the same
    derivative enclosures, so the bounds need no x / ẋ region (only the constraint |x| ≤ 2.4)."""
    lo = np.array([[-0.1, -0.2, 0.1, 0.5]])
    hi = np.array([[0.1, 0.2, 0.15, 0.7]])
    far = np.array([[1e3, -1e3, 0.0, 0.0]])
    p = param_dict(NOMINAL, BOX)
    a = cartpole_derivative_enclosure(lo, hi, 10.0, p)
    b = cartpole_derivative_enclosure(lo + far, hi + far, 10.0, p)
    for ja, jb in zip(a, b, strict=True):
        for fa, fb in ((ja.v, jb.v), (ja.g, jb.g), (ja.h, jb.h)):
            assert np.array_equal(fa.lo, fb.lo) and np.array_equal(fa.hi, fb.hi)


def test_start_generators_cover_cell_noise_and_float32_rounding():
    """Every true state whose observation (noise δ and float32 rounding r) lies in the cell is
    in the start zonotope x_c + G d, |d| ≤ 1: d is constructed and checked."""
    rng = np.random.default_rng(5)
    T = np.linalg.cholesky(PLAN_P).T
    Tinv = np.linalg.inv(T)
    hy = np.full(4, 0.03)
    noise = np.array([0.0, 0.0, 0.01, 0.01])
    rounding = F32_REL * (np.sqrt(0.35 * np.diag(np.linalg.inv(PLAN_P))) + noise)
    G = _start_generators(Tinv, T, hy, noise, rounding)
    assert G.shape == (4, 6)  # the rounding of x, ẋ adds no generator
    yc = np.array([0.1, -0.2, 0.05, 0.3])
    y = yc + rng.uniform(-1, 1, (2000, 4)) * hy  # measured value in the cell (grid coordinates)
    w = rng.choice([-1.0, 1.0], (2000, 4)) * (noise + rounding)  # worst-case noise + rounding
    true = y @ Tinv.T - w
    has = noise > 0
    w_no = np.where(has, 0.0, w)
    hy_eff = hy + np.abs(T) @ np.where(has, 0.0, rounding)
    d_cell = ((y - yc) - w_no @ T.T) / hy_eff
    d_noise = -w[:, has] / (noise + rounding)[has]
    d = np.column_stack([d_cell, d_noise])
    assert np.all(np.abs(d) <= 1 + 1e-12)
    assert np.allclose(yc @ Tinv.T + d @ G.T, true, atol=1e-12)
    # without the rounding term the x, ẋ rounding would not be covered
    G0 = _start_generators(Tinv, T, hy, noise, np.zeros(4))
    assert not np.allclose(G0, G)
    # and the stated bound holds for real float32 casts of states of this size
    x = rng.uniform(-1, 1, (10_000, 4)) * np.sqrt(0.35 * np.diag(np.linalg.inv(PLAN_P)))
    assert np.all(np.abs(x.astype(np.float32).astype(float) - x) <= F32_REL / 2 * np.abs(x))


def test_comparisons_keep_the_stated_slack():
    """A return bound exactly at c is refused (slack), one at c (1 − 2·SLACK) accepted."""
    ctx = _ctx(np.diag([1e-4, 1e-4, 1e-4, 1e-4]))
    xc = np.array([0.0, 0.0, 0.0, 0.0])
    for scale, ok in ((1.0, False), (1 - 1e3 * SLACK, True)):
        # a point zonotope at V = scale · c
        v = np.array([0.0, 0.0, 0.0, 1.0])
        z = v * np.sqrt(scale * ctx.c / (v @ PLAN_P @ v))
        G = np.zeros((4, 5))
        sub = replace(ctx, G=G)
        MG = np.zeros((1, ctx.S.shape[0], 4, 5))
        e = np.zeros((1, ctx.S.shape[0], 4))
        v = _node_checks(sub, xc[None], z[None, None].repeat(ctx.S.shape[0], 1), MG, e, np.array([ctx.c]))
        assert bool(v.return_ok[0]) is ok
