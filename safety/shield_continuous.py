"""The continuous-force decision of the shield (vectorized; the reference for both filter paths).

V(x⁺) ≤ (‖a + b u‖_P + r)² with x⁺_nom = a + b u (:func:`~shieldkit.safety.projection.cartpole_affine`)
and the artifact's ``cell_radius`` r: the admissible forces are an interval, the projection a clip
(or the QP of :func:`~shieldkit.safety.projection.project_qp` with ``solver="qp"``).
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.projection import cartpole_affine, project_qp
from shieldkit.safety.reasons import ADM, ALT, BAK, NAN_OBS, OUT, QPF


def decide_continuous(sf, X, U):
    """The continuous decision of ``sf`` (a ShieldFilter) on (N, n) states and (N, 1) proposals (docs/shield.md)."""
    art = sf.artifact
    N = X.shape[0]
    fin, Xs, cell, c0 = sf._prepare(X)
    r = np.where(cell >= 0, sf._radius_np[c0], np.nan)
    inside = sf._inside(Xs, fin, cell, np.isfinite(r))
    P = art.P
    v = np.einsum("ni,ij,nj->n", Xs, P, Xs)
    if sf.mode == "invariance":
        level = np.full(N, sf.c_n)
    else:
        s = np.maximum(0.0, np.sqrt(v) - sf.noise_radius)
        level = np.where(v <= sf.v_inner, sf.c_n, np.minimum(sf.c_n, s * s - sf._dmargin))
    with np.errstate(invalid="ignore"):
        rho = np.where(level >= 0, np.sqrt(np.maximum(level, 0)) - r, -1.0)
    a, b = cartpole_affine(Xs, sf._params)
    aPa = np.einsum("ni,ij,nj->n", a, P, a)
    aPb = np.einsum("ni,ij,nj->n", a, P, b)
    bPb = np.einsum("ni,ij,nj->n", b, P, b)
    low, high = float(sf._low[0]), float(sf._high[0])
    ub = art.backup_action(Xs).action[:, 0]
    uh = U[:, 0]
    finp = np.isfinite(uh)
    target = np.where(finp, uh, ub)
    if sf.solver == "closed-form":
        with np.errstate(invalid="ignore", divide="ignore"):
            gamma = aPa - rho * rho
            disc = aPb * aPb - bPb * gamma
            sq = np.sqrt(np.maximum(disc, 0.0))
            q = -(aPb + np.copysign(sq, aPb))  # numerically stable roots q/α and γ/q
            r1 = np.where(q != 0, q / bPb, 0.0)
            r2 = np.where(q != 0, gamma / q, 0.0)
            lo = np.maximum(np.minimum(r1, r2), low)
            hi = np.minimum(np.maximum(r1, r2), high)
        ok = inside & (rho >= 0) & (disc >= 0) & (lo <= hi) & (bPb > 1e-300)
        u = np.where(ok, np.clip(target, lo, hi), ub)
    else:
        ok = np.zeros(N, bool)
        u = ub.copy()
        for i in np.flatnonzero(inside & (rho >= 0)):
            sol = project_qp(target[i], a[i], b[i][:, None], P, rho[i], sf._low, sf._high)
            if sol is not None:
                ok[i] = True
                # the solver's tolerance: a kept proposal is passed through unchanged
                u[i] = uh[i] if finp[i] and abs(sol[0] - uh[i]) <= 1e-7 else sol[0]
    code = np.where(~fin, NAN_OBS, np.where(~inside, OUT, np.where(~ok, QPF, np.where(
        ~finp, BAK, np.where(u == uh, ADM, ALT)))))
    qv = np.sqrt(np.maximum(0.0, aPa + 2 * aPb * u + bPb * u * u))
    margin = np.where(ok, level - (qv + r) ** 2, np.nan)
    ex = u[:, None]
    return ex, sf._records(U, ex, code != ADM, (code != ADM) & (code != ALT), margin, code)
