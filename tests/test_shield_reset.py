"""The reset box at run time: an episode's first decision from R = [−0.05, 0.05]⁴ is covered.

The plan certificate takes R as an extra start set (safety/plans.py); ``manifest.reset_box``
tells the shield so.  At the first decision of an episode a measurement consistent with a true
state of R uses the cell's plan / one-step bits (reason never ``outside_certificate``); after it
the usual V(c_n) membership applies.  Cases: R's 16 vertices with the noise at its bound (the
4 corners of δθ, δθ̇), through :class:`ShieldWrapper` and :class:`ShieldVectorWrapper`
(autoreset), and an old artifact (reset_box 0) that behaves as before.
"""

import itertools
import json

import gymnasium as gym
import numpy as np
import pytest
from test_shield import real_art  # noqa: F401  (the session's one build of the real plan artifact)

from shieldkit.safety.artifact import read_artifact, write_artifact
from shieldkit.safety.shield import ShieldFilter
from shieldkit.safety.variants import SensorNoise
from shieldkit.safety.wrapper import ShieldVectorWrapper, ShieldWrapper
from shieldkit.synthesis.errors import ArtifactError

R = 0.05
VERTICES = np.array(list(itertools.product((-R, R), repeat=4)))


def _corners(delta):
    return np.array(list(itertools.product(*[(-d, d) if d > 0 else (0.0,) for d in delta])))


def _rewrite(art, path, **changes):
    """The same artifact with manifest fields changed (re-validated and re-hashed by the writer)."""
    fields = json.loads(art.manifest.model_dump_json())
    for k in ("arrays", "integrity", "created"):
        fields.pop(k, None)
    fields.update(changes)
    arrays = dict(art.arrays)
    if changes.get("plans_x_shift_max", 1.0) == 0.0:  # no sliding set: no layer around it
        arrays = {k: v for k, v in arrays.items() if not k.startswith("layer_")}
    write_artifact(path, arrays, created=None, **fields)
    return read_artifact(path)


@pytest.fixture(scope="module")
def arts(real_art, tmp_path_factory):  # noqa: F811
    """(with reset_box 0.05, without): the real plan artifact states reset_covered."""
    st = real_art.manifest.certificate["plans"]
    assert st["reset_covered"] and st["reset_box"] == R
    d = tmp_path_factory.mktemp("reset")
    return _rewrite(real_art, d / "with", reset_box=R), _rewrite(real_art, d / "old", reset_box=0.0)


class _VertexStart(gym.Wrapper):
    """Every reset starts at the next R vertex (the true state, float64), seen as float32."""

    def __init__(self, env, starts):
        super().__init__(env)
        self.starts, self.i = np.asarray(starts, float), 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed, options=options)
        self.env.unwrapped.state = self.starts[self.i % len(self.starts)].copy()
        self.i += 1
        return np.array(self.env.unwrapped.state, np.float32), {}


class _CornerNoise(SensorNoise):
    """SensorNoise at its bound: a fixed corner e (|e| = δ), so the plant check still sees δ."""

    def __init__(self, env, bound, corner):
        super().__init__(env, bound)
        self.corner = np.asarray(corner, float)

    def observation(self, observation):
        return (np.asarray(observation, float) + self.corner).astype(np.float32)


def _env(art, starts, corner, steps=None):
    kw = {} if steps is None else {"max_episode_steps": steps}
    return _CornerNoise(_VertexStart(gym.make("CartPole-v1", **kw), starts), art.noise_bound, corner)


def _V(art, x):
    return float(x @ art.P @ x)


def test_reset_box_is_consumed_only_with_a_certifying_plan_table(arts, real_art, tmp_path):  # noqa: F811
    with_r, old = arts
    assert with_r.manifest.reset_box == R and old.manifest.reset_box == 0.0
    # at its default the field is outside the digest: a manifest written before the field
    # existed (no "reset_box" key at all) verifies with the same integrity
    doc = json.loads((old.path / "manifest.json").read_text())
    doc.pop("reset_box", None)
    (old.path / "manifest.json").write_text(json.dumps(doc))
    assert read_artifact(old.path).manifest.integrity == old.manifest.integrity
    cert = json.loads(real_art.manifest.model_dump_json())["certificate"]
    bad = dict(cert, plans=dict(cert["plans"], reset_covered=False))
    with pytest.raises(ArtifactError, match="reset_covered"):
        _rewrite(real_art, tmp_path / "a", reset_box=R, certificate=bad)
    with pytest.raises(ArtifactError, match="exceeds the box the plans certify"):
        _rewrite(real_art, tmp_path / "b", reset_box=0.06)


def test_every_vertex_with_noise_at_its_bound_starts_covered_through_the_wrapper(arts):
    with_r, old = arts
    outside_old = 0
    for corner in _corners(with_r.noise_bound):
        env = ShieldWrapper(_env(with_r, VERTICES, corner), with_r)
        env_old = ShieldWrapper(_env(old, VERTICES, corner), old)
        rng = np.random.default_rng(0)
        for v in VERTICES:
            env.reset()
            env_old.reset()
            np.testing.assert_array_equal(env.unwrapped.state, v)
            for t in range(40):  # a random agent: the shield alone keeps it safe
                s, running = np.array(env.unwrapped.state, float), env.shield.plan_running
                _, _, term, _, info = env.step(int(rng.integers(2)))
                assert not term, f"terminated from reset vertex {v} (noise {corner}) at step {t}"
                if t == 0:
                    assert info["shield"].reason != "outside_certificate", f"vertex {v}, noise {corner}"
                elif not running:  # after the first decision the true state is in S at every decision
                    s[0] -= info.get("shield_shift", 0.0)  # S slides along x with the shield's s
                    assert _V(with_r, s) <= with_r.c_n * (1 + 1e-9)
            _, _, _, _, info = env_old.step(0)
            outside_old += info["shield"].reason == "outside_certificate"
    # the old artifact decides as before: the vertices beyond V(c_n) are outside its certificate
    assert outside_old > 0


@pytest.fixture(scope="module")
def arts0(real_art, tmp_path_factory):  # noqa: F811
    """``arts`` without the x-sliding certificate: a vertex beyond V(c_n) stays outside after the first
    decision (with the sliding certificate the shield may shift to a frame where it is inside)."""
    d = tmp_path_factory.mktemp("reset0")
    return (_rewrite(real_art, d / "with", reset_box=R, plans_x_shift_max=0.0),
            _rewrite(real_art, d / "old", reset_box=0.0, plans_x_shift_max=0.0))


def test_only_the_first_decision_uses_the_reset_box(arts0):
    with_r, old = arts0
    # a vertex measured beyond the V(c_n) membership test (the cases the reset box exists for)
    sh = ShieldFilter(with_r)
    out = [v for v in VERTICES if not sh.membership.inside(v[None], np.zeros(1, np.int64))[0]]
    assert out, "R leaves the measured safe set on the default config"
    x = np.asarray(out[0], np.float32)
    sh.reset()
    assert sh.filter(x, 0)[1].reason != "outside_certificate"
    sh.reset()
    _, r1 = sh.filter(x, 0)
    if r1.reason == "backup":  # a plan started: let it end, then decide again at the same x̂
        while sh.plan_running:
            sh.filter(x, 0)
    assert sh.filter(x, 0)[1].reason == "outside_certificate"  # the usual membership
    old_sh = ShieldFilter(old)
    old_sh.reset()
    assert old_sh.filter(x, 0)[1].reason == "outside_certificate"
    # the batch decision: only the rows passed in ``reset`` decide as first decisions
    X = np.repeat(x[None], 3, axis=0)
    for _ in range(12):  # consume the new batch's first decision and let started plans end
        sh.filter_batch(X, np.zeros(3, int))
        if not sh._planN.running().any():
            break
    _, recs = sh.filter_batch(X, np.zeros(3, int), reset=np.array([True, False, True]))
    assert recs["reason"][1] == "outside_certificate"
    assert (recs["reason"][[0, 2]] != "outside_certificate").all()


@pytest.mark.parametrize("mode", ["next", "same"])
def test_vector_wrapper_rows_restart_covered_after_autoreset(arts, mode):
    with_r, _ = arts
    ar = gym.vector.AutoresetMode.NEXT_STEP if mode == "next" else gym.vector.AutoresetMode.SAME_STEP
    corners = _corners(with_r.noise_bound)
    n = 4
    fns = [lambda i=i: _env(with_r, np.roll(VERTICES, -4 * i, axis=0), corners[i % len(corners)], steps=6)
           for i in range(n)]
    venv = ShieldVectorWrapper(gym.vector.SyncVectorEnv(fns, autoreset_mode=ar), with_r)
    venv.reset()
    first = np.ones(n, bool)  # the next decision of the row is its episode's first
    rng = np.random.default_rng(1)
    n_first = 0
    for _ in range(30):
        # NEXT_STEP: the step after done is the reset step (its decision is on the old episode's
        # last observation and void); the observation it returns starts the new episode
        ignore = venv._done.copy() if mode == "next" else np.zeros(n, bool)
        _, _, term, trunc, info = venv.step(rng.integers(2, size=n))
        chk = first & ~ignore
        assert not (info["shield"]["reason"][chk] == "outside_certificate").any()
        n_first += int(chk.sum())
        assert not term.any()
        first = ignore if mode == "next" else (term | trunc)
    assert n_first >= n * 4  # every row restarted several times
