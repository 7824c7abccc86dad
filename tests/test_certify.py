"""Grid certification: exact small cases, bound soundness, cart-pole API, backends."""

import itertools

import numpy as np
import pytest

from shieldkit.safety import certify as C
from shieldkit.safety.certify import (
    CertificateResult,
    cell_bounds,
    certification_grid,
    certify_discrete,
    certify_generic,
    certify_policy,
    certify_saturated_linear,
    ellipsoid_volume,
    linear_policy_action_sets,
)
from shieldkit.safety.certify.bounds import quad_form
from shieldkit.safety.certify.driver import refine_chunk, true_chunk
from shieldkit.safety.certify.radius import radius_raw
from shieldkit.safety.certify.tables import cartpole_model
from shieldkit.safety.grid import Grid
from shieldkit.safety.lipschitz import block_entry_bounds, jacobian_bound, lipschitz_constants
from shieldkit.synthesis.errors import CertificationError, ConfigError
from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
from shieldkit.synthesis.plant import NOMINAL, linearize_upright, step, step_jacobian_batch
from shieldkit.synthesis.sampled_lyapunov import (
    noise_invariant_lyapunov,
    select_sampled_loop_lyapunov,
)
from shieldkit.verify.falsify import model_error_bound

MASS_BOX = {"masspole": (0.08, 0.12)}


def _lin1d(a, b):
    return lambda x, u: a * x + b * np.asarray(u)[:, None]


# --------------------------------------------------------------------------- exact small cases


def test_1d_tiny_grid_exact_level_and_cells():
    # x+ = 1.04 x + 0.1 u, u = ±1, V = x²: V(c) invariant iff 0.1 <= sqrt(c) <= 0.1/0.04 = 2.5.
    # On 11 cells of width 0.5 over [-2.75, 2.75] the cell [2.25, 2.75] contains states beyond 2.5
    # that leave, so the largest certifiable level is just below its V_min = 2.25².
    g = Grid([-2.75], [2.75], [11])
    r = certify_generic(np.eye(1), g, _lin1d(1.04, 0.1), (-1.0, 1.0), abar=[[0.04]], state_bounds={0: 2.75},
                        refine=0)
    # (the cell's V_min keeps the stated relative slack fp.SLACK = 1e-9 below it)
    assert r.c_n == pytest.approx(2.25**2, rel=1e-8) and r.c_n < 2.25**2
    centers = g.centers(np.arange(11))[:, 0]
    needed = np.abs(centers) < 2.5
    np.testing.assert_array_equal(r.v_min <= r.c_n, needed)
    assert r.n_inside == 9
    # every needed cell is certified, with the recovering action away from the origin
    assert np.all(r.cell_backup[needed] >= 0) and np.all(r.cell_backup[~needed] == -1)
    np.testing.assert_array_equal(r.cell_backup[(centers > 0) & needed], 0)  # push -1
    np.testing.assert_array_equal(r.cell_backup[(centers < 0) & needed], 1)
    # decrease fails only on the middle cell (chattering): c_0 = its V_max = 0.25²
    assert r.c_0 == pytest.approx(0.0625)
    assert r.worst_margin <= 0


def test_1d_fine_grid_matches_closed_form_level():
    # a = 1.05: invariant iff sqrt(c) <= 0.1 / 0.05 = 2 → c* = 4
    g = Grid([-2.5], [2.5], [500])
    r = certify_generic(np.eye(1), g, _lin1d(1.05, 0.1), (-1.0, 1.0), abar=[[0.05]], state_bounds={0: 2.5},
                        refine=1)
    w = g.spacing[0]
    assert (2 - 2 * w) ** 2 <= r.c_n <= 4.0


def _two_input_step(a, b):
    signs = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], float)

    def f(x, code):
        return a * x + b * signs[np.asarray(code, int)]

    return f


def test_2d_closed_form_level():
    # x+ = a x + b u, u ∈ {±1}², V = |x|². On the axis the second input can only make |x2| = b,
    # so the worst case is (a r - b)² + b² <= r²  →  r* = largest root of (a²-1) r² - 2ab r + 2b².
    a, b = 1.05, 0.1
    qa, qb, qc = a * a - 1, -2 * a * b, 2 * b * b
    r_star = (-qb + np.sqrt(qb * qb - 4 * qa * qc)) / (2 * qa)
    g = Grid([-2.2, -2.2], [2.2, 2.2], [88, 88])
    r = certify_generic(np.eye(2), g, _two_input_step(a, b), (0, 1, 2, 3), abar=np.eye(2) * (a - 1),
                        state_bounds={0: 2.2, 1: 2.2}, refine=1)
    assert r.c_n <= r_star**2 + 1e-12  # a sound certificate can never exceed the true level
    assert r.c_n >= (r_star - 3 * g.spacing[0]) ** 2


def test_generic_soundness_with_noise_and_mismatch():
    # true a ∈ [1.03, 1.05] (model 1.04 ± 0.01·|x|), noise δ = 0.03: sample and check every transition
    a_nom, b = 1.04, 0.1
    g = Grid([-2.6, -2.6], [2.6, 2.6], [104, 104])
    noise = np.array([0.03, 0.03])
    merr = lambda x, u: 0.01 * np.abs(x)  # noqa: E731
    r = certify_generic(np.eye(2), g, _two_input_step(a_nom, b), (0, 1, 2, 3), abar=np.eye(2) * 0.05,
                        noise=noise, model_error=merr, state_bounds={0: 2.6, 1: 2.6}, refine=1)
    assert r.c_n > 1.0
    rng = np.random.default_rng(0)
    n = 200_000
    u = rng.normal(size=(n, 2))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    x = u * np.sqrt(r.c_n) * np.sqrt(rng.random((n, 1)))
    m = x + rng.uniform(-1, 1, x.shape) * noise
    cell = g.cell_index(m)
    assert np.all(cell >= 0)
    act = r.cell_backup[cell]
    assert np.all(act >= 0)
    signs = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], float)
    a_true = rng.uniform(1.03, 1.05, (n, 1))
    xn = a_true * x + b * signs[act]
    assert np.max(np.sum(xn**2, 1)) <= r.c_n
    # every admissible action (not only the backup) keeps the set invariant
    for k in range(4):
        ok = r.admissible[cell, k]
        xk = a_true[ok] * x[ok] + b * signs[k]
        assert np.max(np.sum(xk**2, 1), initial=0) <= r.c_n
    # monotonicity: more noise or more model error never enlarges the certified level
    r2 = certify_generic(np.eye(2), g, _two_input_step(a_nom, b), (0, 1, 2, 3), abar=np.eye(2) * 0.05,
                         noise=noise * 3, model_error=merr, state_bounds={0: 2.6, 1: 2.6}, refine=1)
    r3 = certify_generic(np.eye(2), g, _two_input_step(a_nom, b), (0, 1, 2, 3), abar=np.eye(2) * 0.05,
                         noise=noise, model_error=lambda x, u: 0.02 * np.abs(x), state_bounds={0: 2.6, 1: 2.6},
                         refine=1)
    assert r2.c_n <= r.c_n and r3.c_n <= r.c_n
    assert r2.c_n < r.c_n or r3.c_n < r.c_n


def test_cell_bounds_are_sound_on_random_affine_maps():
    rng = np.random.default_rng(1)
    for _ in range(30):
        d = 3
        M = rng.normal(size=(d, d))
        P = M @ M.T + 0.5 * np.eye(d)
        z = rng.normal(size=(1, d))
        h = rng.uniform(0.01, 0.3, d)
        G = rng.normal(0, 0.1, (d, d))  # f(x) = f(z) + (I + G)(x - z), f(z) in ŷ ± ε
        Abar = np.abs(G)
        yhat = z + rng.normal(0, 0.2, (1, d))
        eps = rng.uniform(0, 0.05, (1, d))
        U, D, vmin, vmax = cell_bounds(P, np.abs(P), z, h, yhat, eps, (Abar @ h)[None])
        x = z + rng.uniform(-1, 1, (5000, d)) * h
        fz = yhat + rng.uniform(-1, 1, (5000, d)) * eps
        fx = fz + (x - z) @ (np.eye(d) + G).T
        Vx = np.einsum("ni,ij,nj->n", x, P, x)
        Vf = np.einsum("ni,ij,nj->n", fx, P, fx)
        assert Vf.max() <= U[0] + 1e-12
        assert (Vf - Vx).max() <= D[0] + 1e-12
        assert vmin[0] <= Vx.min() + 1e-12 and Vx.max() <= vmax[0] + 1e-12


# --------------------------------------------------------------------------- cart-pole bounds


@pytest.fixture(scope="module")
def lqr():
    A, B = linearize_upright()
    return lqr_design(A, B, SAMPLED_LOOP_Q, SAMPLED_LOOP_R)


def test_jacobian_bound_is_sound_against_dense_sampling():
    th, td = (-0.25, 0.25), (-2.0, 2.0)
    Jb = jacobian_bound(th, td, (-10.0, 10.0), NOMINAL, MASS_BOX, n_blocks=4)
    rng = np.random.default_rng(0)
    n = 40_000
    S = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(*th, n), rng.uniform(*td, n)])
    worst = np.zeros((4, 4))
    for mp in rng.uniform(0.08, 0.12, 6).tolist() + [0.08, 0.12]:
        for f in (-10.0, 10.0):
            worst = np.maximum(worst, np.abs(step_jacobian_batch(S, f, NOMINAL.with_(masspole=mp))).max(0))
    assert np.all(worst <= Jb + 1e-12)
    assert Jb[3, 2] < 1.5 * worst[3, 2]  # and not absurdly loose
    # per-block bounds: random points inside each block
    te, de = np.linspace(*th, 5), np.linspace(*td, 3)
    E = block_entry_bounds(te, de, (-10.0, 10.0), NOMINAL, MASS_BOX)
    from shieldkit.safety.lipschitz import entries_to_abar

    Ab = entries_to_abar(E, NOMINAL.tau)
    for i, j in itertools.product(range(4), range(2)):
        Sb = S.copy()
        Sb[:, 2] = rng.uniform(te[i], te[i + 1], n)
        Sb[:, 3] = rng.uniform(de[j], de[j + 1], n)
        J = np.abs(step_jacobian_batch(Sb, 10.0, NOMINAL.with_(masspole=0.12)) - np.eye(4)).max(0)
        assert np.all(J <= Ab[i, j] + 1e-12)


def test_parameter_worst_case_covers_dense_mass_sampling():
    rng = np.random.default_rng(2)
    x = np.column_stack([rng.uniform(-2, 2, 3000), rng.uniform(-2, 2, 3000), rng.uniform(-0.22, 0.22, 3000),
                         rng.uniform(-2, 2, 3000)])
    for f in (-10.0, 10.0):
        y, e = model_error_bound(x, f, NOMINAL, MASS_BOX)
        for mp in np.linspace(0.08, 0.12, 41):
            d = np.abs(step(x, f, NOMINAL, masspole=mp) - y)
            assert np.all(d <= e + 1e-15)


@pytest.mark.parametrize("transform", [None, "cholesky"])
def test_cartpole_cell_increment_bound_is_sound(lqr, transform):
    P = lqr.P
    noise = np.array([0, 0, 0.01, 0.01])
    T = C.resolve_transform(transform, P)
    g = certification_grid(P, noise, cells=8, transform=T)
    ctx, _, _ = cartpole_model(P, g, np.array([-10.0, 10.0]), None, MASS_BOX, None, noise, 5, 0, T=T)
    rng = np.random.default_rng(3)
    flat = rng.choice(g.n_cells, 60, replace=False)
    req, U, D, dec, vmin, vmax = true_chunk(ctx, flat)
    Ti = np.eye(4) if T is None else np.linalg.inv(T)
    for i, cell in enumerate(flat):
        zc = g.centers(np.array([cell]))[0]
        yy = zc + rng.uniform(-1, 1, (4000, 4)) * g.half_widths
        x = yy @ Ti.T
        mp = rng.uniform(0.08, 0.12, 4000)
        vx = np.einsum("ni,ij,nj->n", x, P, x)
        for a, f in enumerate((-10.0, 10.0)):
            xn = step(x, f, NOMINAL, masspole=mp)
            vn = np.einsum("ni,ij,nj->n", xn, P, xn)
            assert (vn - vx).max() <= D[i, a] + 1e-12
            assert vn.max() <= U[i, a] + 1e-12
        assert vx.min() >= vmin[i] - 1e-12 and vx.max() <= vmax[i] + 1e-12


# --------------------------------------------------------------------------- cart-pole API


def test_cartpole_result_contract_and_empty_certificate(lqr):
    P = lqr.P
    noise = np.array([0, 0, 0.01, 0.01])
    g = certification_grid(P, noise, cells=6)
    r = certify_discrete(P, g, param_box=MASS_BOX, noise=noise, refine=1, n_workers=1)
    assert isinstance(r, CertificateResult)
    k = 2
    assert r.cell_backup.dtype == np.int8 and r.cell_backup.shape == (g.n_cells,)
    assert r.admissible.shape == (g.n_cells, k) and r.admissible.dtype == bool
    assert r.admissible_decrease.shape == (g.n_cells, k) and r.upper_next_v.shape == (g.n_cells, k)
    assert r.v_min.shape == r.v_max.shape == (g.n_cells,)
    for key in ("L_v", "L_f", "L_pi", "L_dv", "tau", "J_bar"):
        assert key in r.lipschitz
    arr = r.to_arrays()
    for key in ("cell_backup", "cell_admissible", "cell_admissible_decrease", "grid_lo", "grid_hi", "grid_shape"):
        assert key in arr
    bits = arr["cell_admissible"]
    np.testing.assert_array_equal((bits & 1) > 0, r.admissible[:, 0])
    np.testing.assert_array_equal((bits & 2) > 0, r.admissible[:, 1])
    # the coarse grid cannot certify anything: reported, not raised ...
    assert r.c_n == 0.0 and r.empty and np.all(r.cell_backup == -1)
    assert r.n_failing > 0 and len(r.failures) > 0
    assert np.all(np.isfinite(r.failures[0][0]))
    # ... unless asked to
    with pytest.raises(CertificationError, match="empty certificate"):
        certify_discrete(P, g, param_box=MASS_BOX, noise=noise, refine=0, n_workers=1, require_nonempty=True)


def test_cartpole_backends_give_identical_results(lqr):
    P = lqr.P
    noise = np.array([0, 0, 0.01, 0.01])
    g = certification_grid(P, noise, cells=[4, 5, 6, 6])
    kw = dict(param_box=MASS_BOX, noise=noise, refine=1, chunk_size=256)
    r1 = certify_discrete(P, g, n_workers=1, **kw)
    r2 = certify_discrete(P, g, n_workers=2, backend="local", **kw)
    for f in ("cell_backup", "admissible", "admissible_decrease", "upper_next_v", "v_min", "v_max"):
        np.testing.assert_array_equal(getattr(r1, f), getattr(r2, f))
    assert r1.c_n == r2.c_n and r1.c_0 == r2.c_0


def test_ray_backend_matches_local(lqr):
    ray = pytest.importorskip("ray")
    P = lqr.P
    g = certification_grid(P, None, cells=[4, 4, 5, 5])
    kw = dict(param_box=MASS_BOX, refine=0, chunk_size=128)
    r1 = certify_discrete(P, g, n_workers=1, **kw)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        r2 = certify_discrete(P, g, backend="ray", n_workers=2, **kw)
    finally:
        ray.shutdown()
    np.testing.assert_array_equal(r1.upper_next_v, r2.upper_next_v)
    np.testing.assert_array_equal(r1.cell_backup, r2.cell_backup)


def test_bad_arguments_are_refused(lqr):
    g = certification_grid(lqr.P, None, cells=4)
    with pytest.raises(ConfigError, match="param_box"):
        certify_discrete(lqr.P, g, param_box={"mass": (0.1, 0.2)}, n_workers=1)
    with pytest.raises(ConfigError, match="noise"):
        certify_discrete(lqr.P, g, noise=[0, 0, -1, 0], n_workers=1)
    with pytest.raises(ConfigError, match="P"):
        certify_discrete(-lqr.P, g, n_workers=1)
    with pytest.raises(ConfigError, match="backend"):
        certify_discrete(lqr.P, g, backend="dask")


def test_linear_policy_action_sets_are_exact_from_corners(lqr):
    g = certification_grid(lqr.P, None, cells=5)
    sets = linear_policy_action_sets(lqr.K, g)
    z = g.centers(np.arange(g.n_cells))
    corners = np.array(list(itertools.product((-1, 1), repeat=4))) * g.half_widths
    kx = (z[:, None, :] + corners[None]) @ lqr.K.ravel()
    np.testing.assert_array_equal(sets[:, 1], (kx >= 0).any(1))
    np.testing.assert_array_equal(sets[:, 0], (kx <= 0).any(1))
    r = certify_policy(lqr.P, g, sets, param_box=MASS_BOX, refine=0, n_workers=1, L_pi=0.0)
    # a cell is certified only if every action of its set is admissible
    ok = r.cell_backup >= 0
    assert np.all(r.admissible[ok] | ~sets[ok])


def test_policy_certificate_on_generic_system_requires_every_action():
    g = Grid([-2.75], [2.75], [11])
    centers = g.centers(np.arange(11))[:, 0]
    sets = np.column_stack([centers >= 0, centers <= 0])  # sign policy, both at 0
    r = certify_generic(np.eye(1), g, _lin1d(1.04, 0.1), (-1.0, 1.0), abar=[[0.04]], state_bounds={0: 2.75},
                        refine=0, action_sets=sets)
    assert r.c_n == pytest.approx(2.25**2)
    bad = sets.copy()
    bad[9] = [True, True]  # the wrong push on [1.75, 2.25] reaches 2.44 > 2.25: that cell is lost
    r2 = certify_generic(np.eye(1), g, _lin1d(1.04, 0.1), (-1.0, 1.0), abar=[[0.04]], state_bounds={0: 2.75},
                         refine=0, action_sets=bad)
    assert r2.c_n == pytest.approx(1.75**2) and r2.c_n < 1.75**2


def test_saturated_linear_runs_and_reports(lqr):
    g = certification_grid(lqr.P, None, cells=6)
    r = certify_saturated_linear(lqr.P, lqr.K, 10.0, g, param_box=MASS_BOX, refine=0, n_workers=1)
    assert r.admissible.shape == (g.n_cells, 1)
    assert r.lipschitz["L_pi"] == pytest.approx(np.linalg.norm(lqr.K, 2))
    assert r.c_n >= 0.0


def test_constant_model_error_adds_exactly_to_the_robust_prediction(lqr):
    """A constant model-error callable gives the robust enclosure plus exactly that constant."""
    const = np.array([1e-4, 2e-3, 3e-4, 4e-3])
    noise = np.array([0, 0, 0.01, 0.01])
    g = certification_grid(lqr.P, noise, cells=6)
    seen = []

    def me(lo, hi, force):
        seen.append((lo.copy(), hi.copy(), np.asarray(force).copy()))
        return np.broadcast_to(const, lo.shape).copy()

    ctx0, _, _ = cartpole_model(lqr.P, g, np.array([-10.0, 10.0]), None, MASS_BOX, None, noise, 2, 0)
    ctx1, _, _ = cartpole_model(lqr.P, g, np.array([-10.0, 10.0]), None, MASS_BOX, me, noise, 2, 0)
    flat = np.arange(0, g.n_cells, 5)
    idx, z = g.unravel(flat), g.centers(flat)
    f = np.full(flat.size, 10.0)
    y0, e0, _ = ctx0.predict(z, g.half_widths, f, 1, idx[:, [2, 3]])
    y1, e1, _ = ctx1.predict(z, g.half_widths, f, 1, idx[:, [2, 3]])
    np.testing.assert_array_equal(y0, y1)
    np.testing.assert_array_equal(e1, e0 + const)
    lo, hi, fs = seen[-1]  # the callable sees the cell's state box and the commanded force
    np.testing.assert_allclose(hi - lo, 2 * np.broadcast_to(g.half_widths, lo.shape))
    np.testing.assert_array_equal(fs, f)
    # propagated: never a lower next-V bound, and strictly higher somewhere
    a = certify_discrete(lqr.P, g, param_box=MASS_BOX, noise=noise, refine=0, n_workers=1)
    b = certify_discrete(lqr.P, g, param_box=MASS_BOX, noise=noise, refine=0, n_workers=1, model_error=me)
    fin = np.isfinite(a.upper_next_v) & np.isfinite(b.upper_next_v)
    assert np.all(b.upper_next_v[fin] >= a.upper_next_v[fin]) and np.any(b.upper_next_v[fin] > a.upper_next_v[fin])
    assert b.info["model_error"] != a.info["model_error"] == "robust"


def test_real_gp_band_enclosure_runs_through_both_certificates(lqr):
    """G1's rigorous band (band_upper) as the model error: the table and the saturated law (force interval)."""
    import functools

    gp = pytest.importorskip("shieldkit.safety.gp")
    enc = pytest.importorskip("shieldkit.safety.gp_enclosure")
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-1, 1, 120), rng.uniform(-1, 1, 120), rng.uniform(-0.2, 0.2, 120),
                         rng.uniform(-1.5, 1.5, 120)])
    u = rng.choice([-10.0, 10.0], 120)
    band = gp.fit_gp_band(np.column_stack([X, u]), step(X, u, NOMINAL, masspole=0.11) - step(X, u, NOMINAL),
                          beta=2.0, seed=0, n_restarts=0)
    g = certification_grid(lqr.P, None, cells=4)
    me = functools.partial(enc.band_upper, band)
    a = certify_discrete(lqr.P, g, param_box=MASS_BOX, refine=0, n_workers=1)
    b = certify_discrete(lqr.P, g, param_box=MASS_BOX, refine=0, n_workers=1, model_error=me)
    c = certify_discrete(lqr.P, g, param_box=MASS_BOX, refine=0, n_workers=1, gp=band)  # the adapted spelling
    np.testing.assert_array_equal(b.upper_next_v, c.upper_next_v)
    fin = np.isfinite(a.upper_next_v)
    assert np.all(b.upper_next_v[fin] >= a.upper_next_v[fin]) and np.any(b.upper_next_v[fin] > a.upper_next_v[fin])
    s = certify_saturated_linear(lqr.P, lqr.K, 10.0, g, param_box=MASS_BOX, refine=0, n_workers=1, model_error=me)
    assert np.all(np.isinf(s.cell_radius)) and s.info["model_error"] != "robust"


def test_model_error_must_be_a_valid_bound(lqr):
    g = certification_grid(lqr.P, None, cells=4)
    with pytest.raises(ConfigError, match="model_error"):
        certify_discrete(lqr.P, g, refine=0, n_workers=1, model_error=lambda lo, hi, f: -np.ones(lo.shape))
    with pytest.raises(ConfigError, match="model_error"):
        certify_discrete(lqr.P, g, refine=0, n_workers=1, model_error=lambda lo, hi, f: np.ones((1, 4)))
    with pytest.raises(ConfigError, match="model_error and gp"):
        certify_discrete(lqr.P, g, refine=0, n_workers=1, model_error=lambda lo, hi, f: lo * 0, gp=object())


def test_lipschitz_constants_formulae():
    P = np.diag([4.0, 1.0])
    J = np.array([[1.0, 0.1], [0.2, 1.0]])
    lip = lipschitz_constants(P, 2.0, J, np.array([0.1, 0.2]), L_pi=0.5)
    assert lip["L_v"] == pytest.approx(2 * np.sqrt(4 * 2))
    assert lip["L_f"] == pytest.approx(np.linalg.norm(J, 2))
    assert lip["L_dv"] == pytest.approx(lip["L_v"] * lip["L_f"] * 1.5 + lip["L_v"])
    assert lip["tau"] == pytest.approx(2 * np.hypot(0.1, 0.2))


def test_ellipsoid_volume_and_grid_box(lqr):
    assert ellipsoid_volume(np.eye(2), 1.0) == pytest.approx(np.pi)
    noise = np.array([0, 0, 0.01, 0.01])
    g = certification_grid(lqr.P, noise, cells=8)
    c = C.constraint_level(lqr.P, C.cartpole_state_bounds())
    assert C.grid_level(lqr.P, g, noise) >= c * (1 - 1e-6)
    assert np.sqrt(c * np.linalg.inv(lqr.P)[2, 2]) == pytest.approx(NOMINAL.theta_threshold)


def test_sampled_loop_search_is_seeded():
    A, B = linearize_upright()
    kw = dict(n_iter=3, seed=1, param_box=MASS_BOX, noise=np.array([0, 0, 0.01, 0.01]), n_samples=2000)
    a = select_sampled_loop_lyapunov(A, B, **kw)
    b = select_sampled_loop_lyapunov(budget=3, **{k: v for k, v in kw.items() if k != "n_iter"})
    np.testing.assert_array_equal(a.P, b.P)
    assert len(a.history) >= 1 and a.overshoot > 0 and a["P"] is a.P
    assert set(a.record) >= {"Q", "R", "sampled_overshoot", "how"}


def test_acceleration_tables_equal_direct_evaluation(lqr):
    import dataclasses

    noise = np.array([0, 0, 0.01, 0.01])
    g = certification_grid(lqr.P, noise, cells=6)
    ctx, _, _ = cartpole_model(lqr.P, g, np.array([-10.0, 10.0]), None, MASS_BOX, None, noise, 5, 1)
    assert ctx.acc_tables is not None
    direct = dataclasses.replace(ctx, acc_tables=None)
    flat = np.arange(0, g.n_cells, 7)
    for a, b in zip(true_chunk(ctx, flat), true_chunk(direct, flat), strict=False):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    job = (flat[:20], np.zeros(20, int), 2)
    for a, b in zip(refine_chunk(ctx, job), refine_chunk(direct, job), strict=False):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------- continuous (saturated linear) law

from cases import SAT_K, SAT_NOISE, SAT_P  # noqa: E402  (shared with test_falsify)


@pytest.mark.parametrize("transform", [None, "cholesky"])
def test_saturated_increment_bound_is_sound_sampled(transform):
    """Sampled: V(f(x, clip(K(x + n)))) − V(x) <= the cell's increment bound D, for random states in
    the cell, masses in the box and noise within δ (both branches: saturated and unsaturated cells)."""
    rng = np.random.default_rng(3)
    g = certification_grid(SAT_P, SAT_NOISE, cells=10, c_max=1.3, transform=transform)
    T = C.resolve_transform(transform, SAT_P)
    ctx, _, _ = cartpole_model(SAT_P, g, (0.0,), NOMINAL, MASS_BOX, None, SAT_NOISE, 5, 0, kind="saturated",
                                K=SAT_K, u_max=10.0, T=T)
    cells = rng.choice(g.n_cells, 300, replace=False)
    z, h = g.centers(cells), g.half_widths
    req, U, D, dec, vmin, vmax = ctx.eval_cells(z, h, g.unravel(cells), None, 1, None)
    Ti = np.eye(4) if T is None else np.linalg.inv(T)
    n_s = 400
    y = z[:, None, :] + rng.uniform(-1, 1, (cells.size, n_s, 4)) * h
    x = y @ Ti.T
    nz = rng.uniform(-1, 1, x.shape) * SAT_NOISE
    nz[..., 2:] = np.where(rng.random(x.shape[:2] + (2,)) < 0.5, np.sign(nz[..., 2:]) * SAT_NOISE[2:], nz[..., 2:])
    mp = rng.uniform(0.08, 0.12, x.shape[:2])
    u = np.clip((x + nz) @ SAT_K, -10, 10)
    xn = step(x, u, NOMINAL, masspole=mp)
    inc = quad_form(SAT_P, xn) - quad_form(SAT_P, x)
    assert np.all(inc.max(axis=1) <= D[:, 0] + 1e-12)
    vn = quad_form(SAT_P, xn)
    assert np.all(vn.max(axis=1) <= U[:, 0] + 1e-12)


def test_continuous_radius_is_sound_sampled():
    """‖f(x̂ − n, u; p) − f_nom(x̂, u)‖_P <= r for random x̂ in the cell, |n| <= δ, p in the box, |u| <= 10."""
    rng = np.random.default_rng(4)
    g = certification_grid(SAT_P, SAT_NOISE, cells=8, transform="cholesky")
    T = C.resolve_transform("cholesky", SAT_P)
    Ti = np.linalg.inv(T)
    ctx, params, abx = cartpole_model(SAT_P, g, (0.0,), NOMINAL, MASS_BOX, None, SAT_NOISE, 5, 0, kind="saturated",
                                       K=SAT_K, u_max=10.0, T=T)
    avar = abx.copy()
    avar[0, 1] = avar[2, 3] = 0.0
    e_const = (np.eye(4) + abx) @ SAT_NOISE + 2 * avar @ (np.abs(Ti) @ g.half_widths) + ctx.fp_env
    cells = rng.choice(g.n_cells, 200, replace=False)
    r = radius_raw(g, cells, Ti, ctx.plo, ctx.phi, params, 10.0, e_const, np.abs(SAT_P))
    n_s = 300
    yh = g.centers(cells)[:, None, :] + rng.uniform(-1, 1, (cells.size, n_s, 4)) * g.half_widths
    xh = yh @ Ti.T
    n = np.sign(rng.uniform(-1, 1, xh.shape)) * SAT_NOISE
    u = rng.uniform(-10, 10, xh.shape[:2])
    mp = rng.uniform(0.08, 0.12, xh.shape[:2])
    err = step(xh - n, u, NOMINAL, masspole=mp) - step(xh, u, NOMINAL)
    assert np.all(np.sqrt(quad_form(SAT_P, err)).max(axis=1) <= r)
    assert np.all(r >= np.sqrt(SAT_NOISE @ SAT_P @ SAT_NOISE) * 0.99)


def test_saturated_result_has_cell_radius_array(lqr):
    g = certification_grid(lqr.P, None, cells=6)
    r = certify_saturated_linear(lqr.P, lqr.K, 10.0, g, param_box=MASS_BOX, refine=0, n_workers=1)
    a = r.to_arrays()
    assert a["cell_radius"].shape == (g.n_cells,) and a["cell_radius"].dtype == np.float64
    assert np.all(a["cell_radius"] >= 0)
    if r.empty:
        assert np.all(np.isinf(a["cell_radius"]))


def test_saturated_radius_false_skips_the_radius(lqr):
    """radius=False is honoured (it was overwritten by the neighbour radius, a truthy tuple)."""
    g = certification_grid(lqr.P, None, cells=6)
    r = certify_saturated_linear(lqr.P, lqr.K, 10.0, g, param_box=MASS_BOX, refine=0, n_workers=1, radius=False)
    assert r.cell_radius is None and "cell_radius" not in r.to_arrays() and "radius_s" not in r.timing


def test_noise_invariant_lyapunov_reproduces_sat_p():
    res = noise_invariant_lyapunov(SAT_K, SAT_NOISE, param_box=MASS_BOX, lams=(0.975,))
    assert res["mu"] > 0.01
    np.testing.assert_allclose(res["P"], SAT_P, rtol=1e-5, atol=1e-6)
