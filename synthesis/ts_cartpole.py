"""The cart-pole's IT2 T-S model near upright (premise theta, pole mass uncertain) and its default controller."""

from __future__ import annotations

import numpy as np

from .errors import ConfigError
from .plant import NOMINAL, CartPoleParams
from .ts_base import IT2TSModel
from .ts_controller import PiecewiseLinearMF

__all__ = ["cartpole_ts_model", "default_cartpole_controller"]


def _cartpole_terms(theta: np.ndarray, mp: np.ndarray, params: CartPoleParams):
    """Coefficients of theta_ddot = a th + b u and x_ddot = c th + d u (theta_dot^2 dropped)."""
    g, mc, l = params.gravity, params.masscart, params.length
    mt = mc + mp
    th = np.asarray(theta, float)
    cos = np.cos(th)
    sinc = np.sinc(th / np.pi)  # sin(th)/th, = 1 at 0
    D = l * (4.0 / 3.0 - mp * cos**2 / mt)
    a = g * sinc / D
    b = -cos / (mt * D)
    c = -mp * l * cos * a / mt
    d = (1.0 - mp * l * cos * b) / mt
    return a, b, c, d


def _hat_weights(s: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation weights of s on nodes: sum_i w_i nodes_i == s exactly."""
    eye = np.eye(nodes.size)
    return np.stack([np.interp(s, nodes, eye[i]) for i in range(nodes.size)], axis=-1)


def cartpole_ts_model(
    params: CartPoleParams = NOMINAL,
    theta_max: float = 0.2,
    masspole_interval: tuple[float, float] | None = None,
    rules: int = 2,
    n_param_samples: int = 41,
    n_fit: int = 81,
) -> IT2TSModel:
    """IT2 T-S model of the cart-pole near upright, premise theta, pole mass uncertain.

    Construction (all numbers computed, none by hand):

    * With theta_dot^2 terms dropped (they go to the model error), the cart-pole is
      ``theta_dd = a(th) th + b(th) u``, ``x_dd = c(th) th + d(th) u`` with
      ``a = g sinc(th)/D``, ``b = -cos th/(M D)``, ``c = -m l cos th a / M``,
      ``d = (1 - m l cos th b)/M``, ``D = l (4/3 - m cos^2 th / M)``, M = total mass.
    * The dominant term ``a(th; m)`` is the scheduling variable.  Its range over
      ``|th| <= theta_max`` and ``m`` in the interval is split by ``rules`` equally
      spaced nodes ``s_1 < ... < s_p``; grades are the piecewise-linear (hat)
      interpolation weights of ``a`` on the nodes, so ``sum_i w_i s_i = a`` exactly,
      ``sum_i w_i = 1``, ``w_i >= 0``.  For ``rules = 2`` this is the classic sector
      nonlinearity ``w_1 = (a - a_min) / (a_max - a_min)``.
    * Local models: the ``a`` entry of ``A_i`` is ``s_i``; the ``b, c, d`` entries at the
      nodes are least-squares fitted so that ``sum_i w_i f_i`` best matches ``f`` over a
      dense (theta, m) sample (their leftover is model error, see :func:`model_residual`).
    * Lower/upper grades: min/max of the grade over the pole-mass interval.  The range
      ``[a_lo(th), a_hi(th)]`` of the scheduling term over the interval is evaluated on
      ``n_param_samples`` pole masses (dense sample, not derived by hand; ``a`` is smooth
      and, here, monotone in m, so the sampled extremes are the true ones); the grade's
      min/max over that range is then exact because each hat is quasi-concave in ``a``
      (min at an end point; max = 1 if its node lies inside, else at an end point).
      Sampling the grade itself at finitely many masses would miss the hat peaks for
      ``rules >= 3``.
    """
    if masspole_interval is None:
        masspole_interval = (0.8 * params.masspole, 1.2 * params.masspole)
    m_lo, m_hi = (float(v) for v in masspole_interval)
    if not (np.isfinite(m_lo) and np.isfinite(m_hi)) or m_lo <= 0 or m_hi < m_lo:
        raise ConfigError(
            f"cartpole_ts_model.masspole_interval: need 0 < lo <= hi, got {masspole_interval}"
        )
    if not (0 < theta_max < np.pi / 2):
        raise ConfigError(f"cartpole_ts_model.theta_max: need 0 < theta_max < pi/2, got {theta_max}")
    if int(rules) != rules or rules < 2:
        raise ConfigError(f"cartpole_ts_model.rules: need an integer >= 2, got {rules}")
    rules = int(rules)
    m_samples = np.linspace(m_lo, m_hi, max(2, n_param_samples))
    th_fit = np.linspace(-theta_max, theta_max, n_fit)
    TH, MP = np.meshgrid(th_fit, m_samples, indexing="ij")
    a, b, c, d = _cartpole_terms(TH.ravel(), MP.ravel(), params)
    s_min, s_max = float(a.min()), float(a.max())
    if s_max - s_min < 1e-12:  # degenerate sector: widen a hair so the grades are defined
        s_min, s_max = s_min - 1e-9, s_max + 1e-9
    nodes = np.linspace(s_min, s_max, rules)
    W = _hat_weights(a, nodes)  # (K, p)
    fitted = [np.linalg.lstsq(W, f, rcond=None)[0] for f in (b, c, d)]
    A = np.zeros((rules, 4, 4))
    B = np.zeros((rules, 4, 1))
    A[:, 0, 1] = 1.0
    A[:, 2, 3] = 1.0
    A[:, 3, 2] = nodes
    A[:, 1, 2] = fitted[1]
    B[:, 3, 0] = fitted[0]
    B[:, 1, 0] = fitted[2]

    def grade(z: np.ndarray, mp: np.ndarray) -> np.ndarray:
        th = np.clip(np.asarray(z, float).reshape(-1), -theta_max, theta_max)
        aa = _cartpole_terms(th, np.broadcast_to(np.asarray(mp, float), th.shape), params)[0]
        return _hat_weights(aa, nodes)

    def _a_range(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th = np.clip(np.asarray(z, float).reshape(-1), -theta_max, theta_max)
        aa = _cartpole_terms(th[:, None], m_samples[None, :], params)[0]  # (N, S)
        return aa.min(axis=1), aa.max(axis=1)

    def lower(z: np.ndarray) -> np.ndarray:
        # hats are quasi-concave in a: their min over [a_lo, a_hi] is at an end point
        a_lo, a_hi = _a_range(z)
        return np.minimum(_hat_weights(a_lo, nodes), _hat_weights(a_hi, nodes))

    def upper(z: np.ndarray) -> np.ndarray:
        # ... and their max is 1 when the peak (node) lies inside, else at an end point
        a_lo, a_hi = _a_range(z)
        peak = (nodes[None, :] >= a_lo[:, None]) & (nodes[None, :] <= a_hi[:, None])
        ends = np.maximum(_hat_weights(a_lo, nodes), _hat_weights(a_hi, nodes))
        return np.where(peak, 1.0, ends)

    meta = {
        "producer": "cartpole_ts_model",
        "params": params.as_dict(),
        "theta_max": float(theta_max),
        "masspole_interval": [m_lo, m_hi],
        "rules": rules,
        "scheduling_term": "a(theta; m) = g sinc(theta) / D(theta; m)",
        "nodes": nodes.tolist(),
        "n_param_samples": int(m_samples.size),
    }
    return IT2TSModel(A, B, (2,), np.array([[-theta_max, theta_max]]), lower, upper, meta,
                      grade=grade, uncertain=("masspole", m_lo, m_hi))


def default_cartpole_controller(theta_max: float = 0.2, c: int = 2) -> PiecewiseLinearMF:
    """c symmetric type-1 hat memberships in theta (centre ... outer), mirrored in |theta|."""
    if int(c) != c or c < 1:
        raise ConfigError(f"default_cartpole_controller.c: need an integer >= 1, got {c}")
    if c == 1:
        return PiecewiseLinearMF(np.array([-theta_max, theta_max]), np.ones((1, 2)), np.ones((1, 2)))
    return PiecewiseLinearMF.symmetric_hats(np.linspace(0.0, theta_max, int(c)))
