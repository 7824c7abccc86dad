"""Falsification: Monte Carlo, adversarial search and plant-bound checks must be able to fail."""

import dataclasses

import numpy as np
import pytest

from shieldkit.safety.certify import certify_generic
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, step
from shieldkit.verify.falsify import (
    adversarial_search,
    check_plant_within_bounds,
    falsify_backup,
    sample_ellipsoid,
)

SIGNS = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], float)
B = 0.1


def _model(x, code):
    return 1.04 * x + B * SIGNS[np.asarray(code, int)]


def _true_step(x, code, pv):
    # the "true" plant: a ∈ [1.03, 1.05] per start, drawn from the masspole slot of the box
    a = 1.03 + (pv["masspole"] - 0.08) / 0.04 * 0.02
    return a[:, None] * x + B * SIGNS[np.asarray(code, int)]


@pytest.fixture(scope="module")
def cert():
    g = Grid([-2.6, -2.6], [2.6, 2.6], [104, 104])
    noise = np.array([0.03, 0.03])
    return certify_generic(np.eye(2), g, _model, (0, 1, 2, 3), abar=np.eye(2) * 0.05, noise=noise,
                           model_error=lambda x, u: 0.01 * np.abs(x), state_bounds={0: 2.6, 1: 2.6}, refine=1)


BOX = {"masspole": (0.08, 0.12)}


def test_sample_ellipsoid_is_inside_and_fills():
    rng = np.random.default_rng(0)
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    x = sample_ellipsoid(P, 3.0, 20_000, rng)
    v = np.einsum("ni,ij,nj->n", x, P, x)
    assert v.max() <= 3.0 + 1e-12 and v.max() > 2.99
    assert abs(np.mean(v <= 0.75) - 0.25) < 0.02  # uniform in 2-D: P(V <= c/4) = 1/4


def test_falsify_sound_certificate_has_no_exits(cert):
    rep = falsify_backup(cert, param_box=BOX, n_starts=5000, horizon=100, seed=1, step_fn=_true_step)
    assert rep.n_exits == 0 and rep.n_terminated == 0 and rep.n_uncertified_lookups == 0
    assert rep.sound and rep.max_v_ratio <= 1.0


def test_falsify_detects_an_overclaimed_level(cert):
    # claim a level 20 % above what holds (and keep the same table): exits must be found
    bad = dataclasses.replace(cert, c_n=cert.c_n * 1.2)
    rep = falsify_backup(bad, param_box=BOX, n_starts=5000, horizon=100, seed=1, step_fn=_true_step)
    assert rep.n_exits > 0 or rep.n_uncertified_lookups > 0
    assert not rep.sound


def test_adversarial_search_bounded_for_sound_and_finds_overclaim(cert):
    good = adversarial_search(cert, param_box=BOX, ks=(1, 3), n_random=3000, n_climb=10, n_polish=1, seed=0,
                              step_fn=_true_step)
    assert good.worst_v_ratio <= 1.0 + 1e-12
    assert good.worst_v_ratio > 0.9  # it does push to the boundary
    # a level beyond the true invariant radius of the noise-free nominal loop is exceeded adversarially
    over = dataclasses.replace(cert, c_n=2.3**2)  # > r*(a=1.05)² = 1.949²
    bad = adversarial_search(over, param_box=BOX, ks=(1,), n_random=3000, n_climb=10, n_polish=1, seed=0,
                             step_fn=_true_step)
    assert bad.worst_v_ratio > 1.0


def test_plant_bound_check_within_and_outside():
    rng = np.random.default_rng(0)
    n = 2000
    x = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-0.2, 0.2, n),
                         rng.uniform(-1.5, 1.5, n)])
    f = rng.choice([-10.0, 10.0], n)
    ok = check_plant_within_bounds(states=x, forces=f, next_states=step(x, f, NOMINAL, masspole=0.11),
                                   param_box={"masspole": (0.08, 0.12)})
    assert ok.verdict == "ok" and ok.n_violating == 0
    out = check_plant_within_bounds(states=x, forces=f, next_states=step(x, f, NOMINAL, masspole=0.3),
                                    param_box={"masspole": (0.08, 0.12)})
    assert out.verdict == "outside certified bounds" and out.fraction_violating > 0.5


def test_falsify_refuses_empty_certificate(cert):
    with pytest.raises(ConfigError, match="empty"):
        falsify_backup(dataclasses.replace(cert, c_n=0.0), step_fn=_true_step)


def test_falsify_saturated_linear_counts_exits_and_passes_a_stable_loop():
    from cases import SAT_K as K
    from cases import SAT_NOISE as noise
    from cases import SAT_P as P

    from shieldkit.verify.falsify import falsify_saturated_linear

    box = {"masspole": (0.08, 0.12)}
    ok = falsify_saturated_linear(P=P, c_n=1.0, K=K, noise=noise, param_box=box, n_starts=300, horizon=60,
                                  noise_mode="worst", start="shell")
    assert ok.n_exits == 0 and ok.n_terminated == 0 and ok.sound
    # the same loop with the gain sign flipped is unstable: the falsifier must catch it
    bad = falsify_saturated_linear(P=P, c_n=1.0, K=-K, noise=noise, param_box=box, n_starts=200, horizon=60)
    assert bad.n_exits > 0 and not bad.sound
    with pytest.raises(ConfigError):
        falsify_saturated_linear(P=P, c_n=1.0, K=K, noise_mode="nope")
