"""The driver's fast paths change no result: the level-cap skip, the job split, the parallel radius.

Each test compares against the full evaluation (every cell, one job, one process) bit for bit.
"""

import dataclasses

import numpy as np
import pytest

from shieldkit.safety import certify as C
from shieldkit.safety.certify import (
    certification_grid,
    certify_discrete,
    certify_saturated_linear,
    driver,
)
from shieldkit.safety.certify.driver import split_jobs, true_chunk
from shieldkit.safety.certify.tables import cartpole_model
from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
from shieldkit.synthesis.plant import NOMINAL, linearize_upright
from tests.cases import SAT_K, SAT_NOISE, SAT_P

MASS_BOX = {"masspole": (0.08, 0.12)}
NOISE = np.array([0.0, 0.0, 0.01, 0.01])


@pytest.fixture(scope="module")
def lqr():
    A, B = linearize_upright()
    return lqr_design(A, B, SAMPLED_LOOP_Q, SAMPLED_LOOP_R)


def _arrays(res):
    a = res.to_arrays()
    a["upper_next_v"] = res.upper_next_v
    return a


def _same(a, b):
    ra, rb = _arrays(a), _arrays(b)
    assert set(ra) == set(rb)
    for k in ra:
        np.testing.assert_array_equal(np.asarray(ra[k]), np.asarray(rb[k]), err_msg=k)
    assert a.c_n == b.c_n and a.c_0 == b.c_0 and a.n_inside == b.n_inside and a.n_failing == b.n_failing
    assert a.worst_margin == b.worst_margin or (np.isnan(a.worst_margin) and np.isnan(b.worst_margin))


def test_v_range_is_the_vmin_vmax_of_eval_cells(lqr):
    g = certification_grid(lqr.P, NOISE, cells=6)
    ctx, _, _ = cartpole_model(lqr.P, g, np.array([-10.0, 10.0]), None, MASS_BOX, None, NOISE, 2, 0,
                               hpad=np.full(4, 1e-9))
    flat = np.arange(g.n_cells)
    out = ctx.eval_cells(g.centers(flat), g.half_widths, g.unravel(flat), None, 1, ctx.sub_index(g.unravel(flat)))
    vmin, vmax = ctx.v_range(g.centers(flat), g.half_widths)
    np.testing.assert_array_equal(vmin, out[4])
    np.testing.assert_array_equal(vmax, out[5])


def test_capped_true_chunk_equals_full_on_live_cells_and_is_conservative_above(lqr):
    g = certification_grid(lqr.P, NOISE, cells=8)
    ctx, _, _ = cartpole_model(lqr.P, g, np.array([-10.0, 10.0]), None, MASS_BOX, None, NOISE, 2, 0)
    flat = np.arange(g.n_cells)
    full = true_chunk(ctx, flat)
    cap = float(np.median(full[4]))
    capped = true_chunk(ctx, flat, cap)
    live = full[4] <= cap
    assert 0 < live.sum() < flat.size  # the test exercises both branches
    for a, b in zip(full[:4], capped[:4], strict=True):
        np.testing.assert_array_equal(a[live], b[live])
    np.testing.assert_array_equal(full[4], capped[4])
    np.testing.assert_array_equal(full[5], capped[5])
    assert np.all(np.isinf(capped[0][~live])) and not capped[3][~live].any()


def _uncapped(monkeypatch):
    monkeypatch.setattr(driver, "_true_job", lambda ctx, job: true_chunk(ctx, job[0]))


@pytest.mark.parametrize("refine", [0, 1])
def test_discrete_certificate_is_unchanged_by_the_cap_skip(lqr, monkeypatch, refine):
    g = certification_grid(lqr.P, NOISE, cells=10)
    kw = dict(param_box=MASS_BOX, noise=NOISE, refine=refine, n_workers=1)
    fast = certify_discrete(lqr.P, g, **kw)
    assert fast.info["n_cells_above_cap"] > 0
    _uncapped(monkeypatch)
    _same(fast, certify_discrete(lqr.P, g, **kw))


def test_saturated_certificate_and_radius_are_unchanged(monkeypatch):
    g = certification_grid(SAT_P, SAT_NOISE, cells=8, transform="cholesky")
    kw = dict(param_box=MASS_BOX, noise=SAT_NOISE, refine=2, transform="cholesky", chunk_size=1024)
    fast2 = certify_saturated_linear(SAT_P, SAT_K, 10.0, g, n_workers=2, **kw)
    fast1 = certify_saturated_linear(SAT_P, SAT_K, 10.0, g, n_workers=1, **kw)
    _same(fast1, fast2)
    np.testing.assert_array_equal(fast1.cell_radius, fast2.cell_radius)
    assert fast1.c_n > 0 and np.isfinite(fast1.cell_radius).any()
    _uncapped(monkeypatch)
    full = certify_saturated_linear(SAT_P, SAT_K, 10.0, g, n_workers=1, **kw)
    _same(fast1, full)
    np.testing.assert_array_equal(fast1.cell_radius, full.cell_radius)


def test_radius_chunk_skips_only_irrelevant_cells():
    """Cells the radius worker skips have V_min > v_out under the nominal model (never finite)."""
    from shieldkit.safety.certify.radius import _radius_chunk, _RadiusJob

    g = certification_grid(SAT_P, SAT_NOISE, cells=6, transform="cholesky")
    T = C.resolve_transform("cholesky", SAT_P)
    nctx, params, _ = cartpole_model(SAT_P, g, (0.0,), NOMINAL, None, None, np.zeros(4), 2, 0, kind="saturated",
                                     K=SAT_K, u_max=10.0, T=T)
    ctx = dataclasses.replace(nctx)
    flat = np.arange(g.n_cells)
    vmin = true_chunk(nctx, flat)[4]
    v_out = float(np.quantile(vmin, 0.3))
    job = _RadiusJob(nctx, np.linalg.inv(T), ctx.plo, ctx.phi, params, 10.0, np.full(4, 1e-3), np.abs(SAT_P),
                     v_out, v_out)
    r, ok, rel = _radius_chunk(job, flat)
    np.testing.assert_array_equal(rel, vmin <= v_out)
    assert np.all(np.isinf(r[~rel])) and not ok[~rel].any() and np.isfinite(r[rel]).all()


def test_split_jobs():
    assert split_jobs(10, 100, 1) == 100
    assert split_jobs(10, 100, 2) == 5
    assert split_jobs(11, 100, 2) == 6
    assert split_jobs(1000, 100, 2) == 100
    assert split_jobs(1, 100, 2) == 100  # one item: one job
    assert split_jobs(0, 0, 2) == 1


def _shift_reduce_product(arr, shape, radius, op, fill):
    """The neighbourhood reduction as a product over every offset (the reference form)."""
    import itertools

    a = arr.reshape(tuple(shape) + arr.shape[1:])
    out = np.full(a.shape, fill, dtype=a.dtype)
    for off in itertools.product(*[range(-r, r + 1) for r in radius]):
        dst = tuple(slice(max(0, -o), n - max(0, o)) for o, n in zip(off, shape, strict=True))
        src = tuple(slice(max(0, o), n - max(0, -o)) for o, n in zip(off, shape, strict=True))
        out[dst] = op(out[dst], a[src])
    return out.reshape(arr.shape)


@pytest.mark.parametrize("radius", [(0, 0, 1, 1), (1, 0, 2, 2), (2, 1, 0, 3)])
def test_separable_shift_reduce_equals_the_product_form(radius):
    from shieldkit.safety.certify.levels import shift_reduce

    rng = np.random.default_rng(5)
    shape = (5, 4, 6, 7)
    n = int(np.prod(shape))
    x = rng.normal(size=(n, 2))
    x[rng.random(x.shape) < 0.1] = np.inf
    x[rng.random(x.shape) < 0.1] = -np.inf
    b = rng.random((n, 3)) < 0.5
    cases = [(x, np.maximum, -np.inf), (x, np.minimum, np.inf), (x[:, 0], np.minimum, np.inf),
             (b, np.logical_or, False), (b, np.logical_and, True),
             (x, np.maximum, 0.0)]  # a fill that is not the identity: the product form is kept
    for arr, op, fill in cases:
        got = shift_reduce(arr, shape, radius, op, fill)
        want = _shift_reduce_product(arr, shape, radius, op, fill)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)


def test_shift_reduce_radius_beyond_the_grid_covers_the_axis():
    from shieldkit.safety.certify.levels import shift_reduce

    x = np.arange(6.0)
    out = shift_reduce(x, (1, 1, 2, 3), (0, 0, 5, 5), np.maximum, -np.inf)
    np.testing.assert_array_equal(out, np.full(6, 5.0))
