"""A pointwise study of the recovery layer's reach (not a certificate): from states sampled in the
(ẋ, θ, θ̇) box, is there a ±F plan of ≤ H steps that brings every noise / cell-width corner and both
pole-mass ends into one shifted copy of V(c), keeping |θ| ≤ θ_max on the way?

Run: ``.venv/bin/python -m bench.layer_pointwise [--horizon 10] [--n 3000] [--half 0,0,0]`` (seconds).
Writes ``bench/results/layer_pointwise.json``.  ``--half`` adds a cell's half widths (ẋ, θ, θ̇) to
the corners.  An upper bound of what the certificate (safety/plan_layer.py) can find, which also
needs the whole start set, the Lagrange remainder and the GP band; every plan is enumerated.
"""

from __future__ import annotations

import argparse

import numpy as np

from bench.common import write_result


def reach(P, c: float, horizon: int, n: int, half=(0.0, 0.0, 0.0), delta: float = 0.01, seed: int = 0) -> dict:
    from shieldkit.synthesis.plant import NOMINAL, step

    rng = np.random.default_rng(seed)
    th = NOMINAL.theta_threshold
    P = np.asarray(P, float)
    Pxx, Pxy = P[0, 0], P[0, 1:]
    S = P[1:, 1:] - np.outer(Pxy, Pxy) / Pxx
    Y = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-th, th, n), rng.uniform(-2, 2, n)])
    h = np.asarray(half, float)
    corners = np.array([[0, a * h[0], b * (delta + h[1]), e * (delta + h[2])]
                        for a in (-1, 1) for b in (-1, 1) for e in (-1, 1)])
    Z = np.concatenate([np.zeros((n, 1)), Y], 1)[:, None, None, :] + corners[None, :, None, :]
    Z = np.broadcast_to(Z, (n, 8, 2, 4)).reshape(n, 16, 4).copy()
    M = np.broadcast_to(np.array([0.08, 0.12])[None, None, :], (n, 8, 2)).reshape(n, 16)

    def ends_ok(Z):  # one common shift s for every variant
        y = Z[..., 1:]
        q = np.einsum("...i,ij,...j->...", y, S, y)
        r = np.sqrt(np.maximum(c - q, 0) / Pxx)
        xc = -(y @ Pxy) / Pxx
        return (q <= c).all(-1) & ((Z[..., 0] - xc - r).max(-1) <= (Z[..., 0] - xc + r).min(-1))

    good = np.zeros(n, bool)
    alive = np.ones((n, 1), bool)
    Zs, Ms, share = Z[:, None], M[:, None], []
    core = np.einsum("ni,ij,nj->n", Y, S, Y) <= c
    for _ in range(horizon):
        Zs = np.concatenate([step(Zs, -10.0, masspole=Ms), step(Zs, 10.0, masspole=Ms)], 1)
        Ms = np.concatenate([Ms, Ms], 1)
        alive = np.concatenate([alive, alive], 1) & (np.abs(Zs[..., 2]) <= th).all(-1)
        good |= (alive & ends_ok(Zs)).any(1)
        share.append(float(good.mean()))
    return {"horizon": horizon, "n": n, "half": h.tolist(), "delta": delta, "share_by_horizon": share,
            "core_shadow_share": float(core.mean())}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--half", default="0,0,0", help="cell half widths (xdot, theta, theta_dot)")
    a = ap.parse_args(argv)
    from shieldkit.synthesis.plan_lyapunov import PLAN_P_WIDE

    if not 1 <= a.horizon <= 14:
        raise SystemExit("--horizon: 1..14 (every plan is enumerated: 2^H per state)")
    out = reach(PLAN_P_WIDE, 0.5018, a.horizon, a.n, [float(v) for v in a.half.split(",")])
    print(out)
    print(write_result("layer_pointwise", out))
    return out


if __name__ == "__main__":
    main()
