"""Does a plant under test stay inside the model-error bound a certificate was built on?

:func:`model_error_bound` gives the certificate's enclosure f_true(x, u) ∈ [ŷ − e, ŷ + e] (the
parameter box, or the GP band) at given states; :func:`check_plant_within_bounds` compares
observed transitions with it: a certificate used on a plant outside its stated bounds is
detected.  (Transitions of a falsification run against the artifact's GP band:
:class:`~shieldkit.verify.falsify_plant.BandCheck`.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams, step
from shieldkit.verify.falsify_source import BackupTable, Source, certificate_view

__all__ = ["BoundCheckReport", "check_plant_within_bounds", "model_error_bound"]


@dataclass(frozen=True)
class BoundCheckReport:
    n_transitions: int
    n_violating: int
    fraction_violating: float
    max_excess: float  # max over transitions/components of |x+ - ŷ| / bound
    verdict: str  # "ok" | "outside certified bounds"


def model_error_bound(states, forces, params: CartPoleParams = NOMINAL, param_box=None, gp=None, n_param: int = 5):
    """(ŷ, e) with f_true(x, u) ∈ [ŷ - e, ŷ + e] under the certificate's stated model bounds.

    Same construction as the certificate's center bound (parameter-box range plus the
    sampling margin, or the GP band) — evaluated at the given states.
    """
    from shieldkit.safety.certify.tables import param_samples as _param_samples
    from shieldkit.safety.lipschitz import block_entry_bounds, entries_to_param_bound

    x = np.atleast_2d(np.asarray(states, float))
    u = np.broadcast_to(np.asarray(forces, float), x.shape[:1])
    if gp is not None:
        mu, sig = gp.predict(np.column_stack([x, u]))
        return step(x, u, params) + mu, gp.beta * np.asarray(sig)
    S, sp, _ = _param_samples(params, param_box, n_param)
    ys = step(np.broadcast_to(x[:, None], (x.shape[0], S.shape[0], 4)), u[:, None] * S[None, :, 3], params,
              masspole=S[None, :, 0], length=S[None, :, 1], masscart=S[None, :, 2])
    lo, hi = ys.min(1), ys.max(1)
    th = (x[:, 2].min() - 1e-6, x[:, 2].max() + 1e-6)
    td = (x[:, 3].min() - 1e-6, x[:, 3].max() + 1e-6)
    E = block_entry_bounds(np.array(th), np.array(td), np.unique(u), params, param_box)
    dp = entries_to_param_bound(E)[0, 0]
    return (lo + hi) / 2, (hi - lo) / 2 + dp @ (sp / 2)


def check_plant_within_bounds(source: Source | None = None, *, states, forces, next_states,
                              params: CartPoleParams | None = None, param_box=None, gp=None, noise=None,
                              tolerance: float = 0.0, max_fraction: float = 0.0) -> BoundCheckReport:
    """Compare observed transitions of a plant under test with the certified error bound.

    A transition violates when |x⁺ − ŷ(x, u)| > e(x, u) + J̄δ + δ + tolerance in some
    component (ŷ, e from :func:`model_error_bound`; the δ terms only when the
    transitions were measured with sensor noise δ; J̄ is the certificate's ``J_bar``).  Verdict
    "outside certified bounds" when the violating fraction exceeds ``max_fraction``.  ``source``
    (optional) supplies the box, the plant and J̄.
    """
    lip = {}
    if source is not None:
        view = certificate_view(source)
        param_box = view.param_box if param_box is None else param_box
        params = view.params if params is None else params
        lip = view.lipschitz if isinstance(view, BackupTable) else {}
    params = NOMINAL if params is None else params
    x = np.atleast_2d(np.asarray(states, float))
    xn = np.atleast_2d(np.asarray(next_states, float))
    y, e = model_error_bound(x, forces, params, param_box, gp)
    if noise is not None and np.any(np.asarray(noise) > 0):
        d = np.asarray(noise, float)
        if source is not None and "J_bar" not in lip:
            raise ConfigError("check_plant_within_bounds: sensor noise needs the certificate's J_bar "
                              "(lipschitz['J_bar']); this source states none")
        J = np.eye(4) if source is None else np.asarray(lip["J_bar"])
        e = e + J @ d + d
    exc = np.abs(xn - y) - e - tolerance
    viol = np.any(exc > 0, axis=1)
    ratio = np.abs(xn - y) / np.maximum(e + tolerance, 1e-300)
    frac = float(viol.mean()) if viol.size else 0.0
    return BoundCheckReport(
        n_transitions=int(x.shape[0]), n_violating=int(viol.sum()), fraction_violating=frac,
        max_excess=float(np.max(np.where(e + tolerance > 0, ratio, 0.0))) if viol.size else 0.0,
        verdict="outside certified bounds" if frac > max_fraction else "ok",
    )
