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
    b = certify_backup_plans(np.array(PLAN_P), chunk_size=5, **kw)
    assert a.n_needed > 0
    for k, v in a.to_arrays().items():
        assert np.array_equal(v, b.to_arrays()[k]), k
    assert np.array_equal(a.plan_ratio, b.plan_ratio) and np.array_equal(a.c0_need, b.c0_need)
