"""How the plan search is chunked (safety/plan_search.py _cell_chunks) and why it cannot change a
result: every row of a product is computed as in a many-row product (plan_bounds._row_matmul)."""

import numpy as np
import pytest

from shieldkit.safety.plan_bounds import _row_matmul
from shieldkit.safety.plan_search import _cell_chunks
from shieldkit.safety.plans import PLAN_P, certify_backup_plans

BOX = {"masspole": (0.08, 0.12)}
NOISE = np.array([0.0, 0.0, 0.01, 0.01])


@pytest.mark.parametrize(("n", "split", "workers", "sizes"), [
    (10, (1,), 2, [5, 5]),  # one chunk's worth: still one per worker
    (3, (1,), 2, [2, 1]),
    (1, (1,), 2, [1]),
    (0, (1,), 2, []),
    (9, (2, 2), 1, [3, 3, 3]),  # 4 sub-starts a cell: 3 cells a chunk of 12
    (50, (2,), 2, [5] * 10),  # 6 cells a chunk: 9 chunks, rounded up to 10 (a multiple of 2)
])
def test_chunks_partition_and_balance(n, split, workers, sizes):
    ch = _cell_chunks(np.arange(n), 12, split, workers)
    assert [len(c) for c in ch] == sizes
    got = np.sort(np.concatenate(ch)) if ch else np.zeros(0, int)
    assert np.array_equal(got, np.arange(n))


def test_round_robin_when_few_chunks_blocks_when_many():
    ch = _cell_chunks(np.arange(6), 100, (1,), 2)
    assert [list(c) for c in ch] == [[0, 2, 4], [1, 3, 5]]
    ch = _cell_chunks(np.arange(12), 2, (1,), 1)
    assert [list(c) for c in ch] == [[0, 1], [2, 3], [4, 5], [6, 7], [8, 9], [10, 11]]


def test_row_matmul_rows_do_not_depend_on_the_row_count():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(4, 4))
    G = rng.normal(size=(4, 7))
    X = rng.normal(size=(500, 4)) * rng.uniform(0.01, 10, (500, 1))
    full = X @ P @ G
    rows = np.concatenate([_row_matmul(X[i : i + 1], P, G) for i in range(500)])
    assert np.array_equal(rows, full)
    assert np.array_equal(_row_matmul(X, P, G), full)
    assert _row_matmul(X[:0], P, G).shape == (0, 7)


def test_chunk_size_does_not_change_the_certificate():
    kw = dict(cells=6, horizon=4, param_box=BOX, noise=NOISE, level_fractions=(0.8,), max_split=1, n_workers=1)
    a = certify_backup_plans(np.array(PLAN_P), chunk_size=4096, **kw)
    b = certify_backup_plans(np.array(PLAN_P), chunk_size=97, **kw)  # ~14 chunks, sizes not dividing the cell count
    assert a.n_needed > 0
    for k, v in a.to_arrays().items():
        assert np.array_equal(v, b.to_arrays()[k]), k
    assert np.array_equal(a.plan_ratio, b.plan_ratio) and np.array_equal(a.c0_need, b.c0_need)


def test_step_node_all_equals_one_call_per_action():
    from shieldkit.safety.plan_bounds import _step_node, _step_node_all
    from shieldkit.safety.plan_search import _node0, _sub_starts

    ctx = _small_ctx()
    st = _sub_starts(ctx, np.arange(ctx.grid.n_cells)[::7], (2, 1, 1, 1, 2, 1))
    sel = np.arange(st.X.shape[0])
    z, MG, e = _node0(st, sel, ctx.S.shape[0])
    for _ in range(3):  # a few steps deep, so e and the parameter columns are non-zero
        zs, MGs, es = _step_node_all(st.ctx_sub, z, MG, e)
        m = sel.size
        for a in range(ctx.forces.size):
            ref = _step_node(st.ctx_sub, z, MG, e, a)
            for got, want in zip((zs, MGs, es), ref, strict=True):
                assert np.array_equal(got[a * m : (a + 1) * m], want)
        z, MG, e = zs[:m], MGs[:m], es[:m]


def _small_ctx():
    """A plan context as certify_backup_plans builds it (6⁴ cells, two pole-mass sub-boxes)."""
    from shieldkit.safety.certify.geometry import (
        cartpole_state_bounds,
        certification_grid,
        constraint_level,
        resolve_transform,
    )
    from shieldkit.safety.lipschitz import global_derivative_bound, hessian_enclosure
    from shieldkit.safety.plan_bounds import _param_subboxes, _PlanCtx, _start_generators
    from shieldkit.synthesis.plant import NOMINAL

    P = np.array(PLAN_P)
    T = resolve_transform("cholesky", P)
    Tinv, Pinv = np.linalg.inv(T), np.linalg.inv(P)
    c = 0.8 * constraint_level(P, cartpole_state_bounds(NOMINAL))
    rounding = np.full(4, 1e-7)
    grid = certification_grid(P, NOISE + rounding, cells=6, c_max=c, params=NOMINAL, transform=T)
    S, pidx, rp = _param_subboxes(NOMINAL, BOX, 2)
    deriv = global_derivative_bound((-0.24, 0.24), (-2.8, 2.8), np.array([-10.0, 10.0]), NOMINAL, BOX)
    H1, H3 = hessian_enclosure(deriv.dE, pidx)
    bound = np.array([2.4, np.inf, NOMINAL.theta_threshold, 2.8])
    return _PlanCtx(P=P, absP=np.abs(P), c=c, grid=grid, Tinv=Tinv, G=_start_generators(Tinv, T, grid.half_widths,
                    NOISE, rounding), forces=np.array([-10.0, 10.0]), params=NOMINAL, S=S, pidx=pidx, rp=rp, H1=H1,
                    H3=H3, bound=bound, valid=np.array([np.inf, np.inf, 0.24, 2.8]),
                    sb=np.sqrt(c * np.diag(Pinv)), horizon=4)


def test_a_hint_is_taken_only_where_the_search_would_certify_it():
    """_plan_chunk with a hint: a hint equal to the search's own plan is taken with the same ratio and
    need; a hint that misses S somewhere (checked against the search: its end ratio > 1) is not; the
    one-step bits do not depend on hints; ``best`` names a sequence only for cells without a plan."""
    from shieldkit.safety.plan_search import _plan_chunk

    ctx = _small_ctx()
    idx = np.arange(ctx.grid.n_cells)
    split = (1,) * ctx.G.shape[1]
    ref = _plan_chunk(ctx, (idx, split))
    has = ref.length > 0
    assert has.sum() > 20 and np.all(ref.best[has] == -1)
    got = _plan_chunk(ctx, (idx, split, ref.plan))
    assert np.array_equal(got.length, ref.length) and np.array_equal(got.plan, ref.plan)
    np.testing.assert_array_equal(got.ratio[has], ref.ratio[has])
    np.testing.assert_array_equal(got.c0_need[has], ref.c0_need[has])
    np.testing.assert_array_equal(got.one_step, ref.one_step)
    # a wrong hint: always push right for the whole horizon (fails for most cells: checked below)
    wrong = np.full((idx.size, ctx.horizon), 1, np.int8)
    bad = _plan_chunk(ctx, (idx, split, wrong))
    took_wrong = np.all(bad.plan == wrong, axis=1)
    alone = _plan_chunk(ctx, (idx, split, np.full((idx.size, ctx.horizon), -1, np.int8)))
    assert np.array_equal(alone.length, ref.length)  # an empty hint changes nothing
    # the all-right plan is taken only by cells for which the search's bounds certify it
    from shieldkit.safety.plan_search import _follow_plans, _sub_starts

    st = _sub_starts(ctx, idx, split)
    sel = np.flatnonzero(~st.bad_cell[st.owner])
    _, ret, _, _, _ = _follow_plans(ctx, st, sel, np.full((sel.size, ctx.horizon), 1, np.int8),
                                    np.full(sel.size, ctx.horizon))
    fails = np.zeros(idx.size, bool)
    np.logical_or.at(fails, st.owner[sel], ~ret)
    tried = np.zeros(idx.size, bool)
    tried[st.owner[sel]] = True
    assert 0 < took_wrong.sum() < has.sum()
    assert np.array_equal(took_wrong, tried & ~fails)
    assert np.array_equal(bad.one_step, ref.one_step)
