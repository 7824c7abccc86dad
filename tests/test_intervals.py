"""Interval arithmetic and cart-pole enclosures (safety/intervals.py) against Arb balls and samples.

Arb (python-flint) evaluates Gymnasium's formula in ball arithmetic at 200 bits: its balls
contain the exact real value.  The numpy evaluator must contain them, and must contain the
float64 plant step of every sampled state and parameter (same operation order).
"""

import flint
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shieldkit.safety.intervals import (
    Interval,
    cartpole_derivative_enclosure,
    cartpole_rounding_bound,
    cartpole_step_centered,
    cartpole_step_enclosure,
    cartpole_step_jacobian,
    param_dict,
)
from shieldkit.safety.lipschitz import _eval_entries
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, accelerations, step, step_jacobian_batch

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


class _ArbLib:
    sin = staticmethod(lambda x: x.sin())
    cos = staticmethod(lambda x: x.cos())


def _arb_step(x, force, mp, ln, mc, gain, prec=200):
    """Exact-real Euler step of the plant formula (float constants taken exactly), as Arb balls."""
    old = flint.ctx.prec
    flint.ctx.prec = prec
    try:
        a = [flint.arb(float(v)) for v in x]
        f = flint.arb(float(force)) * flint.arb(float(gain))
        xacc, thacc = accelerations(a[2], a[3], f, gravity=flint.arb(NOMINAL.gravity), masscart=flint.arb(mc),
                                    masspole=flint.arb(mp), length=flint.arb(ln), lib=_ArbLib)
        tau = flint.arb(NOMINAL.tau)
        return [a[0] + tau * a[1], a[1] + tau * xacc, a[2] + tau * a[3], a[3] + tau * thacc]
    finally:
        flint.ctx.prec = old


def _inside(ball, lo, hi) -> bool:
    return bool(ball >= float(lo)) and bool(ball <= float(hi))


# --------------------------------------------------------------------------- Interval basics


def test_outward_rounding_contains_the_exact_sum():
    s = Interval(0.1) + Interval(0.2)  # exact 0.1 + 0.2 (of the floats) lies strictly between
    old, flint.ctx.prec = flint.ctx.prec, 200
    try:
        exact = flint.arb(0.1) + flint.arb(0.2)
    finally:
        flint.ctx.prec = old
    assert s.lo < 0.1 + 0.2 < s.hi and _inside(exact, s.lo, s.hi)


def test_sqr_sin_cos_ranges():
    q = Interval(-1.0, 2.0).sqr()
    assert q.lo == 0.0 and 4.0 <= q.hi < 4.0 + 1e-12
    s = Interval(0.0, np.pi).sin()  # contains the maximum at π/2
    assert s.hi == 1.0 and s.lo <= 0.0
    c = Interval(3.0, 3.3).cos()  # contains the minimum at π
    assert c.lo == -1.0 and c.hi >= np.cos(3.3)
    w = Interval(-10.0, 10.0).sin()
    assert w.lo == -1.0 and w.hi == 1.0
    m = Interval(0.1, 0.2).sin()  # monotone piece: endpoints, slightly widened
    assert m.lo <= np.sin(0.1) and m.hi >= np.sin(0.2) and m.hi - m.lo < np.sin(0.2) - np.sin(0.1) + 1e-15


def test_division_through_zero_is_the_whole_line_and_bad_input_refused():
    d = Interval(1.0, 2.0) / Interval(-1.0, 1.0)
    assert d.lo == -np.inf and d.hi == np.inf
    q = Interval(1.0, 2.0) / Interval(4.0)
    assert q.lo <= 0.25 and q.hi >= 0.5 and q.hi - q.lo < 0.25 + 1e-15
    with pytest.raises(ConfigError):
        Interval(1.0, 0.0)
    with pytest.raises(ArithmeticError):
        Interval(0.0, 1.0).intersect(Interval(2.0, 3.0))
    with pytest.raises(ConfigError):
        cartpole_step_enclosure(np.zeros((2, 4)), np.zeros((2, 4)), 10.0, {"masspole": (0.2, 0.1)})
    with pytest.raises(ConfigError):
        cartpole_step_enclosure(np.zeros((2, 4)), np.zeros((2, 4)), 10.0, {"mass": (0.1, 0.2)})


# --------------------------------------------------------------------------- property tests

state_center = st.tuples(st.floats(-2.4, 2.4), st.floats(-3.0, 3.0), st.floats(-0.4, 0.4), st.floats(-3.0, 3.0))
widths = st.tuples(*[st.floats(1e-9, 0.2)] * 4)
interval = st.tuples(st.floats(0.05, 0.2), st.floats(0.0, 0.1))  # (lo, width)


def _case(center, width, mp, ln, gain):
    c, w = np.array(center), np.array(width) * np.array([1.0, 1.0, 0.25, 1.0])
    params = {"masspole": (mp[0], mp[0] + mp[1]), "length": (0.4 + ln[0], 0.4 + ln[0] + ln[1]),
              "force_gain": (0.8 + gain[0], 0.8 + gain[0] + gain[1])}
    return c - w, c + w, params


def _samples(lo, hi, params, n, rng):
    x = rng.uniform(lo, hi, (n, 4))
    x[:16] = np.array(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij")).reshape(4, -1).T  # the 16 vertices
    p = {k: rng.uniform(*params[k], n) for k in params}
    p["masspole"][::2] = params["masspole"][1]  # parameter vertices too
    return x, p


@SETTINGS
@given(state_center, widths, interval, interval, interval, st.sampled_from([-10.0, 10.0, 3.7]))
def test_enclosures_contain_dense_samples_of_the_float_step(center, width, mp, ln, gain, force):
    lo, hi, params = _case(center, width, mp, ln, gain)
    rng = np.random.default_rng(0)
    x, p = _samples(lo, hi, params, 400, rng)
    y = step(x, force * p["force_gain"], NOMINAL, masspole=p["masspole"], length=p["length"])
    for L, H in (cartpole_step_enclosure(lo, hi, force, params), cartpole_step_centered(lo, hi, force, params)):
        assert np.all((L[0] <= y) & (y <= H[0]))
    cl, ch = cartpole_step_centered(lo, hi, force, params)
    nl, nh = cartpole_step_enclosure(lo, hi, force, params)
    assert np.all(ch - cl <= nh - nl)  # intersected with the natural one: never wider
    # Jacobian: contains the exact (casadi) Jacobian at the samples
    Jl, Jh = cartpole_step_jacobian(lo, hi, force, params)
    for i in range(0, 400, 40):
        pp = NOMINAL.with_(masspole=p["masspole"][i], length=p["length"][i])
        J = step_jacobian_batch(x[i : i + 1], force * p["force_gain"][i], pp)[0]
        assert np.all((Jl[0] <= J) & (J <= Jh[0]))


@SETTINGS
@given(state_center, widths, interval, interval, interval)
def test_numpy_enclosure_contains_arb_balls(center, width, mp, ln, gain):
    lo, hi, params = _case(center, width, mp, ln, gain)
    rng = np.random.default_rng(1)
    x, p = _samples(lo, hi, params, 20, rng)
    L, H = cartpole_step_enclosure(lo, hi, 10.0, params)
    for i in range(20):
        balls = _arb_step(x[i], 10.0, p["masspole"][i], p["length"][i], NOMINAL.masscart, p["force_gain"][i])
        assert all(_inside(b, L[0, k], H[0, k]) for k, b in enumerate(balls))
    # a point box with point parameters: the 1-ulp outward rounding suffices for the exact value
    pt = {k: (v[0], v[0]) for k, v in params.items()}
    Lp, Hp = cartpole_step_enclosure(x[0], x[0], 10.0, pt)
    balls = _arb_step(x[0], 10.0, pt["masspole"][0], pt["length"][0], NOMINAL.masscart, pt["force_gain"][0])
    assert all(_inside(b, Lp[0, k], Hp[0, k]) for k, b in enumerate(balls))
    assert np.all(Hp - Lp < 1e-12)  # and is tight


@SETTINGS
@given(state_center, interval, st.sampled_from([-10.0, 10.0]))
def test_rounding_bound_covers_float_minus_exact(center, mp, force):
    x = np.array(center)
    pt = {"masspole": (mp[0], mp[0])}
    y = step(x[None], force, NOMINAL, masspole=mp[0])[0]
    r = cartpole_rounding_bound(x, x, force, pt)[0]
    balls = _arb_step(x, force, mp[0], NOMINAL.length, NOMINAL.masscart, 1.0)
    for k, b in enumerate(balls):
        assert bool(abs(b - float(y[k])) <= float(r[k]))
    assert np.all(r < 1e-13)


@SETTINGS
@given(state_center, widths, interval)
def test_hessian_enclosure_contains_exact_second_derivatives(center, width, mp):
    lo, hi, params = _case(center, width, mp, (0.1, 0.0), (0.2, 0.0))
    xacc, thacc = cartpole_derivative_enclosure(lo, hi, 10.0, params)
    rng = np.random.default_rng(2)
    n = 50
    V = np.column_stack([rng.uniform(lo[2], hi[2], n), rng.uniform(lo[3], hi[3], n), np.full(n, 10.0),
                         rng.uniform(*params["masspole"], n), np.full(n, 0.5), np.full(n, 1.0), np.full(n, 1.0)])
    E, dE = _eval_entries(NOMINAL.tau, NOMINAL.gravity, V)
    tau = NOMINAL.tau
    # E[0] = τ ∂xacc/∂θ, E[3] = τ ∂θacc/∂θ̇; dE[:, k, j] = their derivative w.r.t. v_j
    for k, (acc, i) in enumerate(((xacc, 0), (xacc, 1), (thacc, 0), (thacc, 1))):
        g = tau * acc.g[0, i]
        h = tau * acc.h[0, i]
        assert np.all((g.lo <= E[:, k]) & (E[:, k] <= g.hi))
        assert np.all((h.lo <= dE[:, k, :]) & (dE[:, k, :] <= h.hi))


def test_centered_form_is_tighter_on_small_boxes():
    c = np.array([[0.0, 0.5, 0.15, 1.0]])
    lo, hi = c - 1e-3, c + 1e-3
    params = param_dict(NOMINAL, {})
    nl, nh = cartpole_step_enclosure(lo, hi, 10.0, params)
    cl, ch = cartpole_step_centered(lo, hi, 10.0, params)
    grid = np.array(np.meshgrid(*[np.linspace(a, b, 9) for a, b in zip(lo[0], hi[0], strict=True)],
                                indexing="ij")).reshape(4, -1).T
    y = step(grid, 10.0)
    true_w = y.max(0) - y.min(0)
    over_nat, over_cen = (nh - nl)[0] - true_w, (ch - cl)[0] - true_w
    assert np.all(over_cen >= 0) and np.all(over_nat >= 0)
    # the natural form overestimates by O(w) (dependency), the centered one by O(w²)
    assert np.all(over_cen[[1, 3]] < 0.2 * over_nat[[1, 3]])
