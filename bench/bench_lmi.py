"""P4: IT2 sub-FOU LMI synthesis + numpy re-check on the cart-pole (Clarabel vs SCS).

Run: ``.venv/bin/python -m bench.bench_lmi [--quick]`` (writes ``bench/results/lmi.json``; about
2 minutes on 2 idle cores; ``--quick``: the timing table at τ ∈ {0, 3} and the default design only,
written to ``lmi_quick.json``).

Sections of the result:

* ``timing``: solve (cvxpy build + solve) and re-check time for tau in {0, 1, 3, 7, 15},
  model rules in {2, 3}, Clarabel and SCS side by side with the SCS/Clarabel ratio.
  Clarabel times are the median of ``REPEATS`` runs after one warm-up solve (the
  warm-up pays cvxpy's import/first-compile cost); SCS is run once per cell.
* ``feasible_masspole``: largest pole-mass half-width (fraction of 0.1 kg, searched up
  to 0.99) by bisection, for tau in {0, 1, 3, 7}, at the default theta_max and at a wide
  theta_max near the LMI feasibility edge.  Two criteria: ``lmi`` = solved and every
  numeric re-check passes (the LMI statement); ``certified`` = also the nonlinear
  closed-loop simulation passes (it sees the theta_dot^2 terms the T-S model drops, so
  it is not monotone in tau: the design changes with tau).
* ``feasible_theta_max``: largest theta_max at +/-20 % pole mass, per tau, same criteria.
* ``textbook``: largest certified ``a`` of the 2-state textbook example per tau (shows
  the sub-FOU effect; the cart-pole's FOU is dominated by the mass, not the angle).
* ``default``: the default design (gains G_j, X, margins, re-check summary).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from shieldkit.synthesis.errors import InfeasibleError
from shieldkit.synthesis.lmi import synthesize_it2_lmi
from shieldkit.synthesis.ts_model import (
    cartpole_ts_model,
    default_cartpole_controller,
    textbook_controller,
    textbook_model,
)

THETA_MAX = 0.2
MASS = 0.1
HALF_WIDTH = 0.2
SYNTH = dict(decay=0.5, u_max=10.0, state_bounds={0: 2.4, 1: 3.0, 3: 3.0})
TAUS = (0, 1, 3, 7, 15)
REPEATS = 3


def _model(theta_max=THETA_MAX, half_width=HALF_WIDTH, rules=2):
    return cartpole_ts_model(theta_max=theta_max,
                             masspole_interval=(MASS * (1 - half_width), MASS * (1 + half_width)),
                             rules=rules)


def _run(model, ctrl, tau, solver, **kw):
    t = time.perf_counter()
    try:
        r = synthesize_it2_lmi(model, ctrl, tau=tau, solver=solver, **SYNTH, **kw)
    except InfeasibleError as exc:
        return {"feasible": False, "error": str(exc)[:200], "total": time.perf_counter() - t}
    return {"feasible": True, "certified": bool(r.certified), "status": r.status,
            "solve": r.solve_time, "recheck": r.recheck_time, "total": time.perf_counter() - t,
            "attempts": r.attempts, "logdet_X": float(np.linalg.slogdet(r.X)[1]),
            "failed_checks": [k for k, v in r.recheck.checks.items() if not v]}


def timing(taus=TAUS, rules_list=(2, 3), repeats=REPEATS) -> list[dict]:
    rows = []
    ctrl = default_cartpole_controller(THETA_MAX, 2)
    _run(_model(), ctrl, 3, "CLARABEL")  # warm-up: imports, first compile
    for rules in rules_list:
        model = _model(rules=rules)
        for tau in taus:
            cl = [_run(model, ctrl, tau, "CLARABEL") for _ in range(repeats)]
            c = dict(cl[-1])
            for k in ("solve", "recheck", "total"):
                if all(k in x for x in cl):
                    c[k] = statistics.median(x[k] for x in cl)
            s = _run(model, ctrl, tau, "SCS")
            row = {"rules": rules, "controller_rules": ctrl.c, "tau": tau, "clarabel": c, "scs": s,
                   "scs_over_clarabel_total": s["total"] / c["total"]}
            rows.append(row)
            print(f"rules={rules} tau={tau:2d}  clarabel {c['total']:.3f}s "
                  f"(solve {c.get('solve', float('nan')):.3f}, recheck {c.get('recheck', float('nan')):.3f}, "
                  f"cert {c.get('certified')})  scs {s['total']:.3f}s (cert {s.get('certified')})  "
                  f"ratio {row['scs_over_clarabel_total']:.1f}x", flush=True)
    return rows


def _certified(model, ctrl, tau, full=True) -> bool:
    """full=True: re-check incl. the nonlinear closed-loop simulation; False: the LMI part
    only (solved + every numeric re-check: blocks, memberships, input/state bounds)."""
    try:
        r = synthesize_it2_lmi(model, ctrl, tau=tau, n_random=300, diagnose=False,
                               simulate="auto" if full else None, **SYNTH)
    except InfeasibleError:
        return False
    return bool(r.certified)


def _bisect(ok, lo, hi, steps=6):
    """Largest x in [lo, hi] with ok(x) (assumed monotone); None if ok(lo) fails."""
    if not ok(lo):
        return None, hi
    if ok(hi):
        return hi, None
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo, hi


def feasible_masspole(theta_max: float) -> list[dict]:
    ctrl = default_cartpole_controller(theta_max, 2)
    out = []
    for tau in (0, 1, 3, 7):
        row = {"tau": tau, "theta_max": theta_max, "searched": [0.0, 0.99]}
        for full, key in ((False, "lmi"), (True, "certified")):
            best, first_bad = _bisect(
                lambda hw, tau=tau, full=full: _certified(_model(theta_max, hw), ctrl, tau, full), 0.0, 0.99)
            row[f"{key}_largest_half_width"] = best
            row[f"{key}_smallest_failing_half_width"] = first_bad
        out.append(row)
        print(f"theta_max={theta_max} tau={tau}: pole-mass +/- {row['lmi_largest_half_width']} "
              f"LMI-feasible+rechecked, +/- {row['certified_largest_half_width']} certified "
              f"(incl. simulation)", flush=True)
    return out


def feasible_theta_max() -> list[dict]:
    out = []
    for tau in (0, 1, 3, 7):
        row = {"tau": tau, "half_width": HALF_WIDTH, "searched": [0.2, 1.55]}
        for full, key in ((False, "lmi"), (True, "certified")):
            best, first_bad = _bisect(
                lambda th, tau=tau, full=full: _certified(
                    _model(th, HALF_WIDTH), default_cartpole_controller(th, 2), tau, full),
                0.2, 1.55)
            row[f"{key}_largest_theta_max"] = best
            row[f"{key}_smallest_failing_theta_max"] = first_bad
        out.append(row)
        print(f"tau={tau}: theta_max {row['lmi_largest_theta_max']} LMI-feasible+rechecked, "
              f"{row['certified_largest_theta_max']} certified (incl. simulation)", flush=True)
    return out


def textbook() -> list[dict]:
    out = []
    ctrl = textbook_controller()

    def ok(a, tau):
        try:
            return synthesize_it2_lmi(textbook_model(a), ctrl, tau=tau, objective="feasibility",
                                      n_random=300, diagnose=False).certified
        except InfeasibleError:
            return False

    for tau in (0, 1, 3, 7):
        t = time.perf_counter()
        best, first_bad = _bisect(lambda a, tau=tau: ok(a, tau), -4.0, 6.0, steps=7)
        out.append({"tau": tau, "largest_certified_a": best, "smallest_failing_a": first_bad,
                    "time_s": time.perf_counter() - t})
        print(f"textbook tau={tau}: a <= {best} certified (fails at {first_bad})", flush=True)
    return out


def default_design() -> dict:
    model = _model()
    ctrl = default_cartpole_controller(THETA_MAX, 2)
    r = synthesize_it2_lmi(model, ctrl, tau=3, **SYNTH)
    return {
        "theta_max": THETA_MAX, "masspole_interval": [MASS * (1 - HALF_WIDTH), MASS * (1 + HALF_WIDTH)],
        "synth": {k: v for k, v in SYNTH.items()}, "tau": 3, "rules": model.p, "controller_rules": ctrl.c,
        "ctrl_breakpoints": ctrl.breakpoints, "G": r.G, "K_at_0": r.blended_gain(ctrl, 0.0),
        "X": r.X, "P": r.P, "E_semi_axes_per_state": np.sqrt(np.diag(r.X)),
        "status": r.status, "certified": r.certified, "recheck": r.recheck.summary(),
        "solve_s": r.solve_time, "recheck_s": r.recheck_time,
        "closed_loop_eigs_real_max": float(max(
            np.linalg.eigvals(model.A[i] + model.B[i] @ r.G[j]).real.max()
            for i in range(model.p) for j in range(ctrl.c))),
    }


def main(argv=None) -> Path:
    import argparse

    from bench.common import write_result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="timing at tau 0 and 3 (2 rules, 1 repeat) and the default design")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    payload: dict = {"target": "tau=3 cart-pole synth + re-check <= 2 s (Clarabel)", "quick": args.quick}
    payload["timing"] = timing((0, 3), (2,), 1) if args.quick else timing()
    tau3 = [r for r in payload["timing"] if r["tau"] == 3 and r["rules"] == 2][0]
    payload["tau3_total_s"] = tau3["clarabel"]["total"]
    payload["tau3_meets_target"] = bool(tau3["clarabel"]["total"] <= 2.0 and tau3["clarabel"].get("certified"))
    payload["default"] = default_design()
    if not args.quick:
        payload["feasible_masspole"] = feasible_masspole(THETA_MAX) + feasible_masspole(1.35)
        payload["feasible_theta_max"] = feasible_theta_max()
        payload["textbook"] = textbook()
    payload["wall_s"] = time.perf_counter() - t0
    path = write_result("lmi_quick" if args.quick else "lmi", payload)
    print(f"wrote {path} in {payload['wall_s']:.1f}s")
    return path


if __name__ == "__main__":
    main()
