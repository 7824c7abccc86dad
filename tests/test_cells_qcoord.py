"""Action-aligned cell coordinates q = ẋ + k θ̇ (safety/cells_qcoord.py): k, the q-rate enclosure,
the q-grid successors against Gymnasium's own step (measured cells ⊕ δ, the mass box, the parts
cut to a neighbouring true cell), and the exact volume of a sheared cell set."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from shieldkit.safety.cell_enclosures import cartpole_fiber_successors
from shieldkit.safety.cells_fibered import FiberSet
from shieldkit.safety.cells_qcoord import action_gain, q_map, q_noise, q_rate_enclosure
from shieldkit.safety.grid import Grid
from shieldkit.safety.intervals import param_dict
from shieldkit.synthesis.plant import accelerations

K = action_gain()
BOX = {"masspole": (0.08, 0.12)}


def test_gain_cancels_the_force_at_theta_zero():
    assert K == pytest.approx(2.0 / 3.0, abs=1e-15)
    for m in (0.08, 0.1, 0.12):
        xa1, ta1 = accelerations(0.0, 0.0, 10.0, masspole=m)
        xa0, ta0 = accelerations(0.0, 0.0, -10.0, masspole=m)
        assert abs((xa1 - xa0) + K * (ta1 - ta0)) < 1e-12  # ẍ's force term = −k θ̈'s
        assert (xa1 - xa0) > 3.8  # while ẍ alone sees it (≈ 19.5 m/s² per 20 N)


def test_q_rate_enclosure_contains_samples_and_beats_the_natural_form():
    rng = np.random.default_rng(0)
    pd = param_dict(param_box=BOX)
    m = 400
    c = np.c_[rng.uniform(-0.2, 0.2, m), rng.uniform(-2, 2, m)]
    h = np.c_[np.full(m, 0.005), np.full(m, 0.06)]
    for F in (-10.0, 10.0):
        lo, hi = q_rate_enclosure(c[:, 0] - h[:, 0], c[:, 0] + h[:, 0], c[:, 1] - h[:, 1], c[:, 1] + h[:, 1], F, pd, K)
        for _ in range(30):
            th = c[:, 0] + rng.uniform(-1, 1, m) * h[:, 0]
            w = c[:, 1] + rng.uniform(-1, 1, m) * h[:, 1]
            mp = rng.choice([0.08, 0.12, rng.uniform(0.08, 0.12)])
            xa, ta = accelerations(th, w, F, masspole=mp)
            v = xa + K * ta
            assert np.all((lo <= v) & (v <= hi))
        # the force terms cancel: width ≈ g·Δθ + small, far below ẍ's own mass-box spread (~0.33)
        assert np.max(hi - lo) < 0.25


@pytest.mark.parametrize("offsets", [(None, None, None), (1, 0, None), (-1, 1, 1)])
def test_q_successors_contain_gymnasium_steps(offsets):
    ov, ot, ow = offsets
    zg = Grid([-3.0, -0.2095, -2.2], [3.0, 0.2095, 2.2], [10, 8, 8])
    plans = np.array([[0, -1, -1], [1, -1, -1], [0, 1, 1], [1, 1, 0]], np.int8)
    infl = q_noise([1e-7, 1e-7, 0.01, 0.01], K)
    S = cartpole_fiber_successors(zg, plans, [-10.0, 10.0], BOX, q_gain=K, inflate=infl, v_offset=ov,
                                  theta_offset=ot, w_offset=ow)
    assert S["valid"].any() and not S["valid"].all()
    env = CartPoleEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    e = [zg.lo[j] + np.arange(zg.shape[j] + 1) * zg.spacing[j] for j in range(3)]
    n = 0
    for c in rng.choice(zg.n_cells, 250, replace=False):
        idx = zg.unravel(np.array([c]))[0]
        # the start box: the cell ⊕ δ (clipped to the grid), cut to the true cell idx + offset
        box = []
        for j, o in enumerate((ov, ot, ow)):
            a, b = max(e[j][idx[j]] - infl[j], zg.lo[j]), min(e[j][idx[j] + 1] + infl[j], zg.hi[j])
            if o is not None:
                i = idx[j] + o
                if not 0 <= i < zg.shape[j]:
                    box = None
                    break
                a, b = max(a, e[j][i]), min(b, e[j][i + 1])
            box.append((a, b))
        if box is None:
            assert not S["valid"][c].any()
            continue
        for p in np.flatnonzero(S["valid"][c]):
            seq = plans[p][plans[p] >= 0]
            for t in range(12):
                u = np.where(rng.uniform(size=3) < 0.3, rng.choice([0.0, 1.0], 3), rng.uniform(size=3))
                z0 = np.array([a + ui * (b - a) for (a, b), ui in zip(box, u, strict=True)])
                x0 = rng.uniform(S["c_lo"][c, p], S["c_hi"][c, p]) if S["c_lo"][c, p] <= S["c_hi"][c, p] else 0.0
                mp = (0.08, 0.12, rng.uniform(0.08, 0.12))[t % 3]
                env.masspole, env.total_mass, env.polemass_length = mp, mp + env.masscart, mp * env.length
                env.state = np.array([x0, z0[0] - K * z0[2], z0[1], z0[2]])
                path = []
                for a_ in seq:
                    env.steps_beyond_terminated = None
                    env.step(int(a_))
                    path.append(np.array(env.state, float))
                s1 = path[-1]
                ci = zg.cell_index(np.array([[s1[1] + K * s1[3], s1[2], s1[3]]]))[0]
                assert ci >= 0
                ci = zg.unravel(np.array([ci]))[0]
                assert np.all(ci >= S["zlo"][c, p]) and np.all(ci <= S["zhi"][c, p]), (c, p, z0, s1)
                assert S["s_lo"][c, p] <= s1[0] - x0 <= S["s_hi"][c, p]
                if S["c_lo"][c, p] <= S["c_hi"][c, p]:
                    assert all(abs(q[0]) <= 2.4 and abs(q[2]) <= 0.2095 for q in path)
                n += 1
    assert n > 2000


def test_sheared_volume_is_exact_and_membership_uses_q():
    zg = Grid([-3.0, -0.2, -2.0], [3.0, 0.2, 2.0], [3, 1, 2])
    a = np.full(zg.n_cells, -1.0)
    b = np.full(zg.n_cells, 1.0)
    fs = FiberSet(zg, a, b, np.zeros((zg.n_cells, 1)), np.zeros((zg.n_cells, 1)), np.zeros(3, np.int64), 0.0,
                  zmap=q_map(K))
    # S = {|x| ≤ 1, |q| ≤ 3, |θ| ≤ 0.2, |θ̇| ≤ 2}; inside R' = [±2.4]×[±2]×[±0.2]×[±2] the face
    # {|ẋ| ≤ 2, |θ̇| ≤ 2, |ẋ + kθ̇| ≤ 3} loses two corner triangles of legs (2 + 4/3 − 3) = 1/3
    # in ẋ and (1/3)/k = 1/2 in θ̇: area 16 − 2·(1/2)(1/3)(1/2) = 16 − 1/6
    R = np.array([2.4, 2.0, 0.2, 2.0])
    want = (2.0 * (16 - 1 / 6) * 0.4) / (4.8 * 4 * 0.4 * 4)
    assert fs.volume_fraction(-R, R) == pytest.approx(want, rel=1e-12)
    X = np.random.default_rng(0).uniform(-R, R, (200_000, 4))
    assert fs.contains(X).mean() == pytest.approx(want, abs=0.004)
    # ẋ = 2, θ̇ = 1.5: q = 3 exactly on the edge (inside); θ̇ = 1.6 pushes q out
    assert fs.contains(np.array([[0.0, 2.0, 0.0, 1.5], [0.0, 2.0, 0.0, 1.6]])).tolist() == [True, False]


def test_artifact_arrays_keep_the_map_and_check_the_mapped_noise():
    from shieldkit.safety.cells_fibered import fiber_arrays, fiber_set_from_arrays

    zg = Grid([-3.0, -0.2095, -2.2], [3.0, 0.2095, 2.2], [300, 4, 4])  # q cells of 0.02 m/s
    n = zg.n_cells
    fs = FiberSet(zg, np.full(n, -1.0), np.full(n, 1.0), np.full((n, 2), -2.0), np.full((n, 2), 2.0),
                  np.array([1, 1, 1]), 0.0, zmap=q_map(K))
    arr = fiber_arrays(fs)
    assert np.array_equal(arr["cells_grid_map"], q_map(K))
    noise = [0.0, 0.0, 0.01, 0.01]

    class Refused(Exception):
        pass

    with pytest.raises(Refused, match="off the cell grid"):  # consistent otherwise: the edge cells are full
        fiber_set_from_arrays(arr, noise, 0, [1, 1, 1], 0.0, 2, 2.4, Refused)
    # δq = k·0.01 = 0.0067 < 0.02: radius 1 suffices along q; a map scaling q by 4 needs radius 2
    arr4 = dict(arr, cells_grid_map=np.diag([4.0, 1.0, 1.0]) @ q_map(K))
    with pytest.raises(Refused, match=r"smaller than the noise needs \(\[2, 1, 1\]\)"):
        fiber_set_from_arrays(arr4, noise, 0, [1, 1, 1], 0.0, 2, 2.4, Refused)
    a = fs.a.copy()
    b = fs.b.copy()
    edge = np.zeros(zg.shape, bool)
    edge[1:-1, 1:-1, 1:-1] = True
    a[~edge.ravel()], b[~edge.ravel()] = np.inf, -np.inf
    arr_in = dict(arr, cells_fiber_lo=a, cells_fiber_hi=b)
    got = fiber_set_from_arrays(arr_in, noise, 0, [1, 1, 1], 0.0, 2, 2.4, Refused)
    assert np.array_equal(got.zmap, q_map(K))
    # a state with ẋ = 1, θ̇ = 0.3 is at q = 1.2: inside; its ẋ-grid reading would differ
    x = np.array([[0.0, 1.0, 0.0, 0.3]])
    assert got.contains(x)[0] and got.zgrid.cell_index(got.zcoords(x))[0] == zg.cell_index(np.array([[1.2, 0.0, 0.3]]))[0]


def test_theta_range_decouples_the_constraint_from_a_padded_grid():
    from shieldkit.safety.cell_enclosures import pole_plan_tables

    g = Grid([-2.4, -2.0, -0.2095, -2.0], [2.4, 2.0, 0.2095, 2.0], [1, 4, 6, 5])
    gp = Grid(g.lo - g.spacing, g.hi + g.spacing, g.shape + 2)  # one ring of cells more
    plans = np.array([[0, 0, -1], [1, 0, 1]])
    t = pole_plan_tables(g, plans, [-10.0, 10.0], BOX)
    tp = pole_plan_tables(gp, plans, [-10.0, 10.0], BOX, theta_range=(-0.2095, 0.2095))
    tw = pole_plan_tables(gp, plans, [-10.0, 10.0], BOX)  # the padded grid's own θ range: looser
    inner = (slice(1, -1), slice(1, -1))
    assert np.array_equal(tp["theta_ok"][inner], t["theta_ok"])
    # the same cells (their edges agree to rounding: the padded grid counts them from another corner)
    assert np.allclose(tp["pole_lo"][inner], t["pole_lo"], rtol=0, atol=1e-12)
    assert np.allclose(tp["dv_hi"][inner], t["dv_hi"], rtol=0, atol=1e-12)
    assert (tw["theta_ok"][inner] & ~t["theta_ok"]).any()
