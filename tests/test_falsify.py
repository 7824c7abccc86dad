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


# --------------------------------------------------------------------------- one input shape


def test_every_entry_point_takes_the_artifact_itself(ART, CONT):  # noqa: N803
    from shieldkit.safety.artifact import read_artifact
    from shieldkit.verify.falsify import falsify_saturated_linear
    from shieldkit.verify.falsify_plant import PlantUnderTest
    from shieldkit.verify.falsify_source import backup_table, saturated_law

    disc, cont = read_artifact(ART), read_artifact(CONT)
    tab = backup_table(disc)  # the certified box and plant come along: nothing to pass twice
    assert tab.param_box == {k: tuple(v) for k, v in disc.manifest.uncertainty.items()}
    assert tab.params.masspole == disc.manifest.plant.parameters["masspole"] and tab.c_n == disc.c_n
    rep = falsify_backup(disc, n_starts=400, horizon=20, seed=0)
    assert rep.n_starts == 400 and rep.n_terminated == 0
    assert falsify_backup(tab, n_starts=400, horizon=20, seed=0).max_v_ratio == rep.max_v_ratio  # same view
    adv = adversarial_search(disc, ks=(1,), n_random=500, n_climb=2, n_polish=0, seed=0)
    assert np.isfinite(adv.worst_v_ratio) and adv.worst_k == 1
    law = saturated_law(cont)
    assert law.u_max == float(cont.high[0]) and np.array_equal(law.K, cont.K.ravel())
    kw = dict(n_starts=300, horizon=40, seed=0)
    a = falsify_saturated_linear(cont, **kw)
    b = falsify_saturated_linear(P=cont.P, c_n=cont.c_n, K=cont.K, u_max=float(cont.high[0]), noise=cont.noise_bound,
                                 param_box=law.param_box, params=law.params, **kw)
    assert a.summary() | {"seconds": 0} == b.summary() | {"seconds": 0}  # the artifact = its fields given by hand
    fr = falsify_saturated_linear(cont, plant=PlantUnderTest(0.01, 5e-4), **kw)
    assert fr.extra["plant"]["variant"] == "friction"
    assert fr.extra["saturated_step_fraction"] != a.extra["saturated_step_fraction"]  # another plant ran
    with pytest.raises(ConfigError, match="continuous action space"):
        backup_table(cont)
    with pytest.raises(ConfigError, match="discrete action space"):
        saturated_law(disc)
    with pytest.raises(ConfigError, match="got dict"):
        falsify_backup({"c_n": 1.0})


def test_certificate_result_and_its_view_agree(cert):
    from shieldkit.verify.falsify_source import backup_table, saturated_law

    tab = backup_table(cert)
    assert tab.params is None and tab.lipschitz == dict(cert.lipschitz)
    a = falsify_backup(cert, param_box=BOX, n_starts=500, horizon=30, seed=4, step_fn=_true_step)
    b = falsify_backup(tab, param_box=BOX, n_starts=500, horizon=30, seed=4, step_fn=_true_step)
    assert a.max_v_ratio == b.max_v_ratio and a.n_exits == b.n_exits
    with pytest.raises(ConfigError, match="needs the certified gain K"):
        saturated_law(cert)
