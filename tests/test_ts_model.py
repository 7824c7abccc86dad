import numpy as np
import pytest

from shieldkit.synthesis import plant
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.ts_model import (
    IT2TSModel,
    PiecewiseLinearMF,
    _cartpole_terms,
    cartpole_ts_model,
    default_cartpole_controller,
    model_residual,
    sub_fou_bounds,
    textbook_controller,
    textbook_model,
)

THETA_MAX = 0.2
M_INT = (0.08, 0.12)


@pytest.fixture(scope="module", params=[2, 3])
def cp_model(request):
    return cartpole_ts_model(theta_max=THETA_MAX, masspole_interval=M_INT, rules=request.param)


def test_cartpole_grades_are_exact_convex_combination(cp_model):
    rng = np.random.default_rng(1)
    th = rng.uniform(-THETA_MAX, THETA_MAX, 2000)
    mp = rng.uniform(*M_INT, 2000)
    w = cp_model.grade(th, mp)
    assert np.all(w >= 0) and np.allclose(w.sum(1), 1.0)
    a = _cartpole_terms(th, mp, plant.NOMINAL)[0]
    # the dominant term is reproduced exactly by the blend of the local models
    np.testing.assert_allclose(w @ cp_model.A[:, 3, 2], a, rtol=1e-12)
    # lower/upper bracket the true grade for every sampled pole mass
    assert np.all(cp_model.lower(th[:, None]) <= w + 1e-12)
    assert np.all(cp_model.upper(th[:, None]) >= w - 1e-12)
    # upright local models are close to the casadi linearization at the nominal mass
    A0, B0 = plant.linearize_upright()
    w0 = cp_model.grade(np.zeros(1), np.array([0.1]))[0]
    np.testing.assert_allclose(np.einsum("p,pij->ij", w0, cp_model.A), A0, atol=0.05)
    np.testing.assert_allclose(np.einsum("p,pij->ij", w0, cp_model.B), B0, atol=0.02)


@pytest.mark.parametrize("tau", [0, 1, 3, 7])
def test_sub_fou_bounds_hold_on_dense_random_sample(cp_model, tau):
    ctrl = default_cartpole_controller(THETA_MAX, c=2)
    bd = sub_fou_bounds(cp_model, ctrl, tau)
    assert bd.edges.shape == (tau + 2,)
    assert bd.delta_lower.shape == (tau + 1, cp_model.p, 2) == bd.delta_upper.shape
    rng = np.random.default_rng(tau)
    th = np.concatenate([rng.uniform(-THETA_MAX, THETA_MAX, 40000), bd.edges])
    mp = rng.uniform(*M_INT, th.size)
    mp[:10] = M_INT[0]
    mp[10:20] = M_INT[1]
    h = cp_model.grade(th, mp)[:, :, None] * ctrl.grades(th)[:, None, :]
    for l in range(tau + 1):
        sel = (th >= bd.edges[l]) & (th <= bd.edges[l + 1])
        assert sel.any()
        assert np.all(h[sel] >= bd.delta_lower[l] - 1e-12), f"lower bound broken in region {l}"
        assert np.all(h[sel] <= bd.delta_upper[l] + 1e-12), f"upper bound broken in region {l}"
    # every region's polytope {dl <= h <= du, sum h = 1} is non-empty
    assert np.all(bd.delta_lower.sum((1, 2)) <= 1 + 1e-12)
    assert np.all(bd.delta_upper.sum((1, 2)) >= 1 - 1e-12)


def test_refined_partition_never_loosens_bounds():
    model = cartpole_ts_model(theta_max=THETA_MAX, masspole_interval=M_INT)
    ctrl = default_cartpole_controller(THETA_MAX, 2)
    prev = sub_fou_bounds(model, ctrl, 0)
    for tau in (1, 3, 7, 15):
        bd = sub_fou_bounds(model, ctrl, tau)
        k = (tau + 1) // (prev.tau + 1)
        parent = np.repeat(np.arange(prev.tau + 1), k)
        assert np.all(bd.delta_lower >= prev.delta_lower[parent] - 1e-15)
        assert np.all(bd.delta_upper <= prev.delta_upper[parent] + 1e-15)
        prev = bd
    # and strictly tighter somewhere between tau = 0 and 15
    b0 = sub_fou_bounds(model, ctrl, 0)
    width0 = (b0.delta_upper - b0.delta_lower).sum()
    width15 = (prev.delta_upper - prev.delta_lower).sum(axis=(1, 2)).max()
    assert width15 < width0 - 0.1


def test_textbook_model_and_bounds():
    model = textbook_model(5.0)
    ctrl = textbook_controller()
    z = np.linspace(-10, 10, 101)[:, None]
    lo, up = model.lower(z), model.upper(z)
    assert np.all(lo <= up) and np.all(lo.sum(1) <= 1 + 1e-12) and np.all(up.sum(1) >= 1 - 1e-12)
    bd = sub_fou_bounds(model, ctrl, 3)
    rng = np.random.default_rng(0)
    x1 = rng.uniform(-10, 10, 20000)
    s = rng.uniform(*model.uncertain[1:], x1.size)
    h = model.grade(x1, s)[:, :, None] * ctrl.grades(x1)[:, None, :]
    l = bd.region_of(x1)
    assert np.all(h >= bd.delta_lower[l] - 1e-12) and np.all(h <= bd.delta_upper[l] + 1e-12)


def test_piecewise_linear_controller():
    ctrl = PiecewiseLinearMF.symmetric_hats([0.0, 0.1, 0.2])
    assert ctrl.c == 3 and ctrl.breakpoints.tolist() == [-0.2, -0.1, 0.0, 0.1, 0.2]
    z = np.linspace(-0.5, 0.5, 1001)
    g = ctrl.grades(z)
    np.testing.assert_allclose(g.sum(1), 1.0)
    np.testing.assert_allclose(ctrl.grades(np.array([0.05]))[0], [0.5, 0.5, 0.0])
    np.testing.assert_allclose(ctrl.grades(np.array([-0.3]))[0], [0.0, 0.0, 1.0])
    assert ctrl.lipschitz() == pytest.approx(10.0)
    G = np.arange(12, dtype=float).reshape(3, 1, 4)
    x = np.array([[0.0, 0.0, 0.05, 1.0]])
    np.testing.assert_allclose(ctrl.control(x, G)[0, 0], 0.5 * (G[0, 0] + G[1, 0]) @ x[0])
    arr = ctrl.to_arrays()
    assert set(arr) == {"ctrl_breakpoints", "ctrl_lower", "ctrl_upper"}


def test_model_residual_reports_max_and_rms():
    model = cartpole_ts_model(theta_max=THETA_MAX, masspole_interval=M_INT)
    samples = [plant.NOMINAL.with_(masspole=m) for m in np.linspace(*M_INT, 5)]
    region = np.array([[-2.4, 2.4], [-2, 2], [-THETA_MAX, THETA_MAX], [-2, 2]])
    r = model_residual(model, samples, region, u_max=10.0, n_samples=5000)
    assert 0 < r["rms"] <= r["max"] < 1.0
    # with no uncertainty, no velocity and tiny angles the T-S model is nearly exact
    exact = cartpole_ts_model(theta_max=THETA_MAX, masspole_interval=(0.1, 0.1))
    small = np.array([[-1, 1], [-1, 1], [-0.01, 0.01], [0, 0]])
    r0 = model_residual(exact, [plant.NOMINAL], small, u_max=1.0, n_samples=2000)
    assert r0["max"] < 0.2 * r["max"]


def _ok_grades(z):
    z = np.asarray(z)
    return np.full((z.shape[0], 2), 0.5)


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(A=np.zeros((2, 3, 4))), "A"),
        (dict(B=np.zeros((2, 3, 1))), "B"),
        (dict(B=np.zeros((3, 2, 1))), "B"),
        (dict(premise_index=(5,)), "premise_index"),
        (dict(premise_bounds=np.array([[1.0, -1.0]])), "premise_bounds"),
        (dict(premise_bounds=np.zeros((2, 2))), "premise_bounds"),
        (dict(lower=lambda z: np.zeros((np.shape(z)[0], 3))), "lower"),
        (dict(upper=lambda z: np.full((np.shape(z)[0], 2), 0.2)), "lower/upper"),
    ],
)
def test_model_shape_errors_name_the_field(kwargs, field):
    base = dict(A=np.zeros((2, 2, 2)), B=np.zeros((2, 2, 1)), premise_index=(0,),
                premise_bounds=np.array([[-1.0, 1.0]]), lower=_ok_grades, upper=_ok_grades)
    base.update(kwargs)
    with pytest.raises(ConfigError, match=field):
        IT2TSModel(**base)


def test_bad_producer_and_controller_arguments():
    with pytest.raises(ConfigError, match="masspole_interval"):
        cartpole_ts_model(masspole_interval=(0.12, 0.08))
    with pytest.raises(ConfigError, match="theta_max"):
        cartpole_ts_model(theta_max=2.0)
    with pytest.raises(ConfigError, match="rules"):
        cartpole_ts_model(rules=1)
    with pytest.raises(ConfigError, match="shift_interval"):
        textbook_model(1.0, shift_interval=(1.0, -1.0))
    with pytest.raises(ConfigError, match="breakpoints"):
        PiecewiseLinearMF(np.array([0.0, 0.0]), np.ones((1, 2)), np.ones((1, 2)))
    with pytest.raises(ConfigError, match="lower/upper"):
        PiecewiseLinearMF(np.array([0.0, 1.0]), np.ones((1, 3)), np.ones((1, 3)))
    with pytest.raises(ConfigError, match="sum to one"):
        PiecewiseLinearMF(np.array([0.0, 1.0]), np.full((2, 2), 0.2), np.full((2, 2), 0.3))
    with pytest.raises(ConfigError, match="tau"):
        sub_fou_bounds(cartpole_ts_model(), default_cartpole_controller(), -1)
