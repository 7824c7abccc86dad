"""Certificate enclosures with the parameters as intervals, the float terms and an additive model error.

Dense samples of the true successor — Gymnasium's own step and the plant formula with parameters
drawn in the box (endpoints included), plus a random additive error within a constant bound —
must lie inside the enclosures the certificate uses (centre prediction, next-V bound U,
increment bound D), for the discrete table and the saturated law, in state and Cholesky
coordinates.
"""

import gymnasium as gym
import numpy as np
import pytest
from cases import SAT_K, SAT_NOISE, SAT_P

from shieldkit.safety.certify import certification_grid, certify_saturated_linear, resolve_transform
from shieldkit.safety.certify.api import observation_terms
from shieldkit.safety.certify.bounds import quad_form
from shieldkit.safety.certify.fp import F32_REL, SLACK, observation_rounding
from shieldkit.safety.certify.tables import cartpole_model, param_subboxes
from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
from shieldkit.synthesis.plant import NOMINAL, linearize_upright, step

BOX = {"masspole": (0.08, 0.12), "length": (0.45, 0.55)}
CONST = np.array([2e-4, 1e-3, 2e-4, 2e-3])


def _const_error(lo, hi, force, force_hi=None):
    return np.broadcast_to(CONST, lo.shape).copy()


@pytest.fixture(scope="module")
def lqr_P():
    A, B = linearize_upright()
    return lqr_design(A, B, SAMPLED_LOOP_Q, SAMPLED_LOOP_R).P


def _params(rng, n):
    """Pole masses and lengths in the box, a quarter of them at the box's corners."""
    mp = rng.uniform(*BOX["masspole"], n)
    ln = rng.uniform(*BOX["length"], n)
    k = n // 4
    mp[:k] = rng.choice(BOX["masspole"], k)
    ln[:k] = rng.choice(BOX["length"], k)
    return mp, ln


def test_param_subboxes_cover_the_box_exactly():
    lo, hi = param_subboxes(NOMINAL, BOX, 3)
    assert lo.shape == hi.shape == (9, 4)
    for k, name in ((0, "masspole"), (1, "length")):
        edges = sorted(set(lo[:, k]) | set(hi[:, k]))
        assert edges[0] == BOX[name][0] and edges[-1] == BOX[name][1] and len(edges) == 4
    np.testing.assert_array_equal(lo[:, 2], hi[:, 2])  # the cart mass is certain: a point
    assert np.all(lo <= hi)


@pytest.mark.parametrize("transform", [None, "cholesky"])
def test_table_enclosures_contain_dense_true_successors(lqr_P, transform):
    rng = np.random.default_rng(11)
    noise = np.array([0, 0, 0.01, 0.01])
    T = resolve_transform(transform, lqr_P)
    g = certification_grid(lqr_P, noise, cells=8, transform=T)
    ctx, _, _ = cartpole_model(lqr_P, g, np.array([-10.0, 10.0]), None, BOX, _const_error, noise, 2, 0, T=T)
    Ti = np.eye(4) if T is None else np.linalg.inv(T)
    Tm = np.eye(4) if T is None else T
    flat = rng.choice(g.n_cells, 40, replace=False)
    idx, z, h = g.unravel(flat), g.centers(flat), g.half_widths
    req, U, D, dec, vmin, vmax = ctx.eval_cells(z, h, idx, None, 1, ctx.sub_index(idx))
    n_s = 1500
    for a, f in enumerate((-10.0, 10.0)):
        y, eps, _ = ctx.predict(z, h, np.full(flat.size, f), 1, ctx.sub_index(idx))
        for i in range(flat.size):
            mp, ln = _params(rng, n_s)
            err = rng.uniform(-1, 1, (n_s, 4)) * CONST
            # centre prediction: f(z; p) + g ∈ ŷ ± ε
            zc = np.broadcast_to(z[i] @ Ti.T, (n_s, 4))
            yc = (step(zc, f, NOMINAL, masspole=mp, length=ln) + err) @ Tm.T
            assert np.all(np.abs(yc - y[i]) <= eps[i])
            # whole cell: V(x⁺) <= U and V(x⁺) − V(x) <= D
            x = (z[i] + rng.uniform(-1, 1, (n_s, 4)) * h) @ Ti.T
            xn = step(x, f, NOMINAL, masspole=mp, length=ln) + err
            vn, vx = quad_form(lqr_P, xn), quad_form(lqr_P, x)
            assert vn.max() <= U[i, a] and (vn - vx).max() <= D[i, a]
            assert vmin[i] <= vx.min() and vx.max() <= vmax[i]


def test_gymnasium_step_lies_in_the_centre_enclosure(lqr_P):
    """The env's own float64 step (parameters set on the env) lies in ŷ ± ε at the cell centre."""
    rng = np.random.default_rng(5)
    g = certification_grid(lqr_P, None, cells=6)
    ctx, _, _ = cartpole_model(lqr_P, g, np.array([-10.0, 10.0]), None, BOX, _const_error, np.zeros(4), 2, 0)
    env = gym.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    flat = rng.choice(g.n_cells, 30, replace=False)
    idx, z = g.unravel(flat), g.centers(flat)
    for a, f in enumerate((-10.0, 10.0)):
        y, eps, _ = ctx.predict(z, g.half_widths, np.full(flat.size, f), 1, ctx.sub_index(idx))
        for i in range(flat.size):
            for mp, ln in zip(*_params(rng, 12), strict=True):
                env.masspole, env.length = mp, ln
                env.total_mass, env.polemass_length = mp + env.masscart, mp * ln
                env.state = tuple(z[i])
                env.step(a)
                xn = np.asarray(env.state, float) + rng.uniform(-1, 1, 4) * CONST
                assert np.all(np.abs(xn - y[i]) <= eps[i])
    env.close()


@pytest.mark.parametrize("transform", [None, "cholesky"])
def test_saturated_enclosures_contain_dense_true_successors(transform):
    rng = np.random.default_rng(12)
    T = resolve_transform(transform, SAT_P)
    g = certification_grid(SAT_P, SAT_NOISE, cells=10, c_max=1.3, transform=T)
    seen = []

    def me(lo, hi, force, force_hi=None):
        seen.append((force, force_hi))
        return _const_error(lo, hi, force)

    ctx, _, _ = cartpole_model(SAT_P, g, (0.0,), NOMINAL, BOX, me, SAT_NOISE, 2, 0, kind="saturated",
                               K=SAT_K, u_max=10.0, T=T)
    Ti = np.eye(4) if T is None else np.linalg.inv(T)
    cells = rng.choice(g.n_cells, 150, replace=False)
    z, h = g.centers(cells), g.half_widths
    req, U, D, dec, vmin, vmax = ctx.eval_cells(z, h, g.unravel(cells), None, 1, None)
    flo, fhi = seen[-1]  # the callable sees every input the law can apply on the cell
    kz = z @ (SAT_K @ Ti)
    assert np.all(flo <= np.clip(kz, -10, 10)) and np.all(np.clip(kz, -10, 10) <= fhi)
    n_s = 400
    x = (z[:, None, :] + rng.uniform(-1, 1, (cells.size, n_s, 4)) * h) @ Ti.T
    nz = np.sign(rng.uniform(-1, 1, x.shape)) * SAT_NOISE
    mp, ln = _params(rng, cells.size * n_s)
    mp, ln = mp.reshape(x.shape[:2]), ln.reshape(x.shape[:2])
    u = np.clip((x + nz) @ SAT_K, -10, 10)
    assert np.all((flo[:, None] <= u) & (u <= fhi[:, None]))
    xn = step(x, u, NOMINAL, masspole=mp, length=ln) + rng.uniform(-1, 1, x.shape) * CONST
    vn, vx = quad_form(SAT_P, xn), quad_form(SAT_P, x)
    assert np.all(vn.max(axis=1) <= U[:, 0]) and np.all((vn - vx).max(axis=1) <= D[:, 0])


def test_float32_observation_rounding_is_covered():
    rng = np.random.default_rng(1)
    noise = np.array([0, 0, 0.01, 0.01])
    xmax = np.array([2.4, 3.0, 0.21, 3.5])
    r = observation_rounding(xmax, noise)
    x = rng.uniform(-1, 1, (200_000, 4)) * xmax
    n = rng.uniform(-1, 1, x.shape) * noise
    obs = (x + n).astype(np.float32).astype(np.float64)  # the env's cast (the noise wrapper casts again)
    obs = obs.astype(np.float32).astype(np.float64)
    assert np.all(np.abs(obs - (x + n)) <= r)
    assert np.all(r <= 1.01 * F32_REL * (xmax + noise))
    # the table puts the rounding of a noise-free component into the cell widths, not into δ
    g = certification_grid(SAT_P, noise, cells=6)
    noise_x, noise_g, hpad, rounding = observation_terms(g, None, noise, True, False)
    assert np.all(noise_g[:2] == 0) and np.all(hpad[:2] >= rounding[:2]) and np.all(noise_g[2:] >= noise[2:] + rounding[2:])
    _, _, hpad0, rounding0 = observation_terms(g, None, noise, False, False)
    assert np.all(rounding0 == 0) and np.all(hpad0 < 1e-10)


def test_saturated_certificate_with_constant_error_is_never_larger(lqr_P):
    """The box ⊕ a constant error never certifies a larger level than the box alone; the info says which."""
    T = resolve_transform("cholesky", SAT_P)
    g = certification_grid(SAT_P, SAT_NOISE, cells=8, transform=T)
    kw = dict(param_box={"masspole": (0.08, 0.12)}, noise=SAT_NOISE, refine=0, n_workers=1, transform="cholesky",
              radius=False)
    a = certify_saturated_linear(SAT_P, SAT_K, 10.0, g, **kw)
    b = certify_saturated_linear(SAT_P, SAT_K, 10.0, g, model_error=_const_error, **kw)
    assert b.c_n <= a.c_n and a.c_n <= a.c_cap <= a.c_cap / (1 - SLACK)
    fin = np.isfinite(a.upper_next_v) & np.isfinite(b.upper_next_v)
    assert np.all(b.upper_next_v[fin] >= a.upper_next_v[fin])
    assert a.info["model_error"] == "robust" and b.info["model_error"] != "robust"
    assert a.info["obs_rounding"][3] > 0 and a.info["slack"] == SLACK
