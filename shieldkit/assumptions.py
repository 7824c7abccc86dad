"""Under which assumption a certificate holds: the manifest's ``assumption`` and ``plant_variant``.

The model error of every certificate is the parametric box (worst case) ⊕, when the GP stage
is consumed, the GP band μ ∓ βσ (probabilistic, under the GP model with the band's
confidence; the plans shift their centre trajectory by its midpoint, the one-step table and the
continuous certificate take |μ| + βσ); sensor noise, float32 observation rounding, the float floor and the comparison
slack are worst case.  docs/soundness.md gives the argument; this module only words it.
"""

from __future__ import annotations

from shieldkit.config import RunConfig


def _interval(v) -> str:
    return f"[{float(v[0]):.4g}, {float(v[1]):.4g}]"


def plant_variant(cfg: RunConfig, gp_used: bool, continuous: bool = False) -> dict:
    """The true-plant variant whose residual the certificate covers ({} = the nominal model);
    ``continuous``: the env id of the continuous-force variant (the band is the same)."""
    if not gp_used:
        return {}
    v = cfg.gp.variant(cfg.uncertainty.masspole, cfg.uncertainty.noise)
    if cfg.gp.plant == "friction":
        env_id = "shieldkit/CartPoleContinuousFriction-v0" if continuous else "shieldkit/CartPoleFriction-v0"
    else:
        env_id = "shieldkit/CartPoleContinuous-v0" if continuous else "CartPole-v1"
    return {"name": cfg.gp.plant, **v, "env_id": env_id}


def _gp_details(gp_meta: dict) -> list[str]:
    """The band's inputs (and what it asserts at sgn(x_dot)) and the β mode's stated parameters."""
    out = []
    feats = gp_meta.get("features")
    if feats:
        line = f"GP inputs: ({', '.join(feats)}); g is taken as a function of these alone"
        if "sgn_x_dot" in feats:
            line += ("; sgn_x_dot = sgn(x_dot) in {-1, 0, +1}: a box's bound is the maximum over every sign its "
                     "x_dot range attains (0 included, where the data has one-step probes from x_dot = 0)")
        out.append(line)
    rk = (gp_meta.get("fit") or {}).get("rkhs")
    if gp_meta.get("beta_mode") == "rkhs" and rk:
        r = rk.get("noise_subgaussian")
        out.append(f"rkhs beta: assumed RKHS norm B = {max(rk['rkhs_norm']):g} per normalized output, noise "
                   + ("sub-Gaussian with R = the fitted noise std" if r is None else f"R = {max(r):g}-sub-Gaussian")
                   + " (Chowdhury & Gopalan 2017); uniform over every input, so over every box")
    return out


def assumption(cfg: RunConfig, gp_meta: dict | None, *, certificate: str, decrease: str | None = None) -> dict:
    """The manifest's ``assumption``: kind, one-sentence statement, worst-case and probabilistic parts.

    Args:
        gp_meta: the gp stage's meta when the certificate consumed the band, else None (robust).
        certificate: what is certified, e.g. "V(c_n) is invariant under the backup plans".
        decrease: the decrease statement, if any (appended to the statement).
    """
    u = cfg.uncertainty
    box = [f"pole mass in {_interval(u.masspole)} kg"]
    if u.length is not None:
        box.append(f"pole half-length in {_interval(u.length)} m")
    if u.force_gain is not None:
        box.append(f"force gain in {_interval(u.force_gain)}")
    noise = [float(n) for n in u.noise]
    worst = [
        "parameter box (interval enclosure): " + ", ".join(box),
        f"sensor noise |n_i| <= delta = {noise}",
        "float32 observation rounding (in delta)",
        "float64 plant step rounding (per-step floor) and comparison slack 1e-9",
    ]
    tail = ", ".join(box) + f", and every sensor noise within delta = {noise}"
    if gp_meta is None:
        statement = f"{certificate} for every {tail}, on the nominal frictionless model (no model error " \
                    "beyond the parameter box)"
        out = {"kind": "robust", "statement": statement, "worst_case": worst, "probabilistic": []}
    else:
        conf, beta = float(gp_meta["confidence"]), float(gp_meta["beta"])
        what = "friction residual" if cfg.gp.plant == "friction" else "model residual"
        statement = (f"{certificate} with probability >= {conf:g} under the GP model of the {what} "
                     f"(beta = {beta:.4g}, {gp_meta.get('beta_mode', 'band')}), for every {tail}")
        if cfg.gp.plant == "friction":
            statement += ("; on the nominal frictionless plant itself (g = 0) it holds worst case: the "
                          "certified model-error set contains 0")
        prob = [f"GP band: |g - mu| <= beta sigma for the one-step model error g = x+ - F(x, u; p) of the "
                f"{cfg.gp.plant} plant, enclosed as the interval mu -/+ beta sigma over each step's reachable box "
                f"(plans: its midpoint moves the centre trajectory, its half width joins the error; the "
                f"continuous certificate: |mu| + beta sigma over each cell's box and force interval); "
                f"{gp_meta.get('assumption', '')}".rstrip("; ")]
        prob += _gp_details(gp_meta)
        out = {"kind": "gp", "statement": statement, "worst_case": worst, "probabilistic": prob,
               "confidence": conf, "beta": beta}
    if decrease:
        out["statement"] += f"; {decrease}"
        out["decrease"] = decrease
    return out


__all__ = ["assumption", "plant_variant"]
