"""P3: IT2 fuzzy inference, shieldkit vs pyit2fls, on the same 9-rule teacher.

Run: ``.venv/bin/python -m bench.bench_fuzzy [--quick]``.

The teacher's IT2 system (sets from input uncertainty, product t-norm, crisp
consequents) is rebuilt in pyit2fls: each FOU of a piecewise-linear set is
itself piecewise linear, so it is written with pyit2fls's own ``tri_mf``,
``trapezoid_mf``, ``ltri_mf`` and ``rtri_mf`` as upper/lower MFs of an
``IT2FS`` inside an ``IT2TSK`` (constant consequents).  pyit2fls's type
reduction is set to ``KM_algorithm`` (its crisp output is the centre of
[y_l, y_r], the same as our ``method="exact"``), and, for a second comparison,
to ``NT_algorithm`` (vs our ``"nie-tan"``).

Reported: max |ours - pyit2fls| on random states; seconds per decision of
pyit2fls (a Python loop, one ``evaluate`` per state), ours batched (10 000
states per call) and ours one state per call; the ratios.  Results go to
``bench/results/fuzzy.json``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import time

import numpy as np
import pyit2fls as p2

from bench.common import write_result
from shieldkit.synthesis.fuzzy import ShoulderLeft, ShoulderRight, Tri
from shieldkit.synthesis.teacher import RULE_ANTECEDENTS, FuzzyTeacher, TeacherConfig

DOMAIN = np.linspace(-10, 10, 11)  # only used by pyit2fls for plotting; evaluate() ignores it


def to_pyit2fls_set(mf, delta: float) -> p2.IT2FS:
    """The FOU of ``mf`` under input uncertainty ``+-delta`` as a pyit2fls IT2FS."""
    d = float(delta)
    if isinstance(mf, ShoulderLeft):  # 1 up to a, 0 from b
        return p2.IT2FS(DOMAIN, p2.rtri_mf, [mf.b + d, mf.a + d, 1.0],
                        p2.rtri_mf, [mf.b - d, mf.a - d, 1.0])
    if isinstance(mf, ShoulderRight):  # 0 up to a, 1 from b
        return p2.IT2FS(DOMAIN, p2.ltri_mf, [mf.a - d, mf.b - d, 1.0],
                        p2.ltri_mf, [mf.a + d, mf.b + d, 1.0])
    if isinstance(mf, Tri):
        a, b, c = mf.a, mf.b, mf.c
        if d == 0:
            return p2.IT2FS(DOMAIN, p2.tri_mf, [a, b, c, 1.0], p2.tri_mf, [a, b, c, 1.0])
        if 2 * d >= min(b - a, c - b):
            raise ValueError("delta too large for a triangular lower MF")
        upper = [a - d, b - d, b + d, c + d, 1.0]  # trapezoid
        # lower = min(mu(v - d), mu(v + d)): a triangle with feet a+d, c-d, its peak where
        # the rising edge at v - d meets the falling edge at v + d
        v = (a * (c - b) + c * (b - a) + d * ((c - b) - (b - a))) / (c - a)
        h = (v - d - a) / (b - a)
        return p2.IT2FS(DOMAIN, p2.trapezoid_mf, upper, p2.tri_mf, [a + d, v, c - d, h])
    raise TypeError(f"no pyit2fls translation for {mf!r}")


def build_pyit2fls(config: TeacherConfig, algorithm) -> p2.IT2TSK:
    angle, velocity = config.rulebase_sets()
    a_sets = [to_pyit2fls_set(m, config.delta_theta) for m in angle]
    v_sets = [to_pyit2fls_set(m, config.delta_theta_dot) for m in velocity]
    fls = p2.IT2TSK(p2.product_t_norm, p2.max_s_norm)
    fls.add_input_variable("theta")
    fls.add_input_variable("theta_dot")
    fls.add_output_variable("u")
    cons = np.asarray(config.consequents, dtype=float).reshape(9)
    for k, (i, j) in enumerate(RULE_ANTECEDENTS):
        fls.add_rule([("theta", a_sets[i]), ("theta_dot", v_sets[j])],
                     [("u", {"const": float(cons[k]), "theta": 0.0, "theta_dot": 0.0})])
    fls.algorithm = algorithm
    return fls


def _nt_pair(intervals, params=()):
    y = p2.NT_algorithm(intervals)
    return (y, y)  # IT2TSK.evaluate takes the centre of a pair


def pyit2fls_levels(fls: p2.IT2TSK, states: np.ndarray) -> np.ndarray:
    return np.array([fls.evaluate({"theta": float(s[2]), "theta_dot": float(s[3])})["u"]
                     for s in states])


def random_states(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rng.uniform([-2.4, -3.0, -0.35, -2.5], [2.4, 3.0, 0.35, 2.5], (n, 4))
    s[: n // 10, 2] = rng.choice([-0.2, -0.1, 0.0, 0.1, 0.2], n // 10)  # set breakpoints
    s[: n // 20, 3] = rng.choice([-1.0, 0.0, 1.0], n // 20)
    return s


def per_call(fn, reps: int) -> tuple[float, float]:
    """(best, median) seconds per call over ``reps`` timed calls."""
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.min(times)), float(np.median(times))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes (smoke run)")
    args = ap.parse_args(argv)
    n_check, n_peer, n_batch, n_single = (50, 200, 2000, 200) if args.quick else (200, 1000, 10_000, 2000)

    cfg = TeacherConfig()
    ours = {"exact": FuzzyTeacher(cfg.model_copy(update={"method": "exact"})),
            "nie-tan": FuzzyTeacher(cfg.model_copy(update={"method": "nie-tan"}))}
    peers = {"exact": build_pyit2fls(cfg, p2.KM_algorithm), "nie-tan": build_pyit2fls(cfg, _nt_pair)}

    # ---- equality
    check = random_states(n_check, seed=0)
    equality = {}
    for m in ours:
        err = np.abs(ours[m].force_level(check) - pyit2fls_levels(peers[m], check))
        equality[m] = {"n_states": n_check, "max_abs_error": float(err.max()),
                       "equal_to_1e-6": bool(err.max() <= 1e-6)}

    # ---- timing (exact/KM is the headline: it is the more expensive type reduction)
    timing = {}
    for m in ours:
        peer, teacher = peers[m], ours[m]
        peer_states = random_states(n_peer, seed=1)
        best, med = per_call(lambda p=peer, x=peer_states: pyit2fls_levels(p, x), reps=3)
        peer_s = best / n_peer
        batch_states = random_states(n_batch, seed=2)
        best_b, med_b = per_call(lambda t=teacher, x=batch_states: t.force_level(x), reps=7)
        batch_s = best_b / n_batch
        single_states = random_states(n_single, seed=3)
        best_1, med_1 = per_call(lambda t=teacher, xs=single_states: [t.force_level(s) for s in xs],
                                 reps=3)
        single_s = best_1 / n_single
        timing[m] = {
            "pyit2fls_s_per_decision": peer_s,
            "pyit2fls_median_s_per_decision": med / n_peer,
            "ours_batched_s_per_decision": batch_s,
            "ours_batched_median_s_per_decision": med_b / n_batch,
            "ours_single_s_per_decision": single_s,
            "ours_single_median_s_per_decision": med_1 / n_single,
            "speedup_batched": peer_s / batch_s,
            "speedup_single": peer_s / single_s,
            "sizes": {"pyit2fls_states": n_peer, "batch": n_batch, "single_calls": n_single},
        }
    # our sampled method (no pyit2fls counterpart), for reference
    sampled = FuzzyTeacher(cfg.model_copy(update={"method": "sampled"}))
    batch_states = random_states(n_batch, seed=2)
    best_s, _ = per_call(lambda: sampled.force_level(batch_states), reps=5)

    payload = {
        "id": "P3",
        "target": ">= 100x per decision, batched; outputs equal to 1e-6",
        "system": "9-rule IT2 cart-pole teacher (DESIGN §4), product t-norm, crisp consequents",
        "peer": f"pyit2fls {importlib.metadata.version('pyit2fls')} IT2TSK.evaluate "
                "(KM_algorithm / NT_algorithm)",
        "equality": equality,
        "timing": timing,
        "ours_sampled_batched_s_per_decision": best_s / n_batch,
        "quick": bool(args.quick),
        "headline": {
            "speedup_batched_km": timing["exact"]["speedup_batched"],
            "speedup_batched_nt": timing["nie-tan"]["speedup_batched"],
            "speedup_single_km": timing["exact"]["speedup_single"],
            "max_abs_error": max(e["max_abs_error"] for e in equality.values()),
            "meets_target": bool(timing["exact"]["speedup_batched"] >= 100
                                 and all(e["equal_to_1e-6"] for e in equality.values())),
        },
    }
    path = write_result("fuzzy" if not args.quick else "fuzzy_quick", payload)
    for m in ours:
        tm = timing[m]
        print(f"[{m:7s}] max|err| {equality[m]['max_abs_error']:.2e}  "
              f"pyit2fls {tm['pyit2fls_s_per_decision'] * 1e6:8.1f} us  "
              f"ours batched {tm['ours_batched_s_per_decision'] * 1e6:6.3f} us "
              f"({tm['speedup_batched']:.0f}x)  "
              f"ours single {tm['ours_single_s_per_decision'] * 1e6:6.1f} us "
              f"({tm['speedup_single']:.1f}x)")
    print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
