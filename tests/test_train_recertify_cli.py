"""``shieldkit train --recertify`` and ``[train.recertify]``: parsing, errors naming the field,
and a tiny CLI run that re-certifies and logs recert.jsonl (the tiny real plan artifact of
tests/test_recert_hook.py: 10⁴ grid, certified at 0.5 × the constraint level, ≈ 2 s)."""

import json

import pytest
from test_recert_hook import TINY, _write
from typer.testing import CliRunner

from shieldkit.agents.config import TrainConfig, parse_train_config
from shieldkit.cli import app
from shieldkit.cmd_train import _apply_recertify
from shieldkit.config import load_config
from shieldkit.safety.plans import PLAN_P, certify_backup_plans
from shieldkit.synthesis.errors import ConfigError

runner = CliRunner()

TRAIN = """[train]
max_steps = 60
checkpoint_every = 1
[train.agent]
hidden = [16]
stream_hidden = 8
learning_starts = 32
batch_size = 16
[train.eval]
n_episodes = 2
every_until = 3
final_episodes = 2
"""
RECERT = """[train.recertify]
every = 2
levels = [0.6]
min_transitions = 50
max_split = 2
"""


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    res = certify_backup_plans(PLAN_P, level_fractions=(0.5,), **TINY)
    return _write(res, tmp_path_factory.mktemp("tiny") / "art")


def _toml(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_table_parses_and_is_off_without_it(tmp_path):
    assert TrainConfig().recertify is None and load_config(_toml(tmp_path, TRAIN)).train.recertify is None
    rc = load_config(_toml(tmp_path, TRAIN + RECERT, "r.toml")).train.recertify
    assert rc.every == 2 and rc.levels == (0.6,) and rc.model == "robust" and rc.max_split == 2


def test_cli_options_apply_over_the_table_and_switch_it_off():
    base = parse_train_config({"recertify": {"every": 5, "levels": [0.9, 0.8]}})
    on = _apply_recertify(base, True, 3, "gp", resumed=False).recertify
    assert (on.every, on.model, on.levels) == (3, "gp", (0.9, 0.8))  # the table's levels stay
    assert _apply_recertify(TrainConfig(), None, 4, None, resumed=False).recertify.every == 4  # implies on
    assert _apply_recertify(TrainConfig(), True, None, None, resumed=False).recertify.every == 10  # defaults
    assert _apply_recertify(base, False, None, None, resumed=False).recertify is None
    assert _apply_recertify(base, None, None, None, resumed=False) is base
    with pytest.raises(ConfigError, match="contradicts"):
        _apply_recertify(base, False, 3, None, resumed=False)
    with pytest.raises(ConfigError, match="resumed run"):
        _apply_recertify(base, True, None, None, resumed=True)
    with pytest.raises(ConfigError, match=r"train\.recertify\.model"):
        _apply_recertify(base, True, None, "bayes", resumed=False)


@pytest.mark.parametrize("table, field", [
    ("[train.recertify]\nevry = 3\n", "train.recertify.evry"),
    ("[train.recertify]\nevery = 0\n", "train.recertify.every"),
    ("[train.recertify]\nlevels = [0.6, 0.8]\n", "train.recertify.levels"),
    ("[train.recertify]\nlevels = [1.2]\n", "train.recertify.levels"),
    ("[train]\nresidual = true\nenv_id = 'shieldkit/CartPoleContinuous-v0'\n[train.recertify]\n",
     "recertify needs shield = true and residual = false"),
])
def test_bad_table_is_a_message_naming_the_field_and_writes_nothing(tmp_path, table, field):
    res = runner.invoke(app, ["train", "--config", str(_toml(tmp_path, table)), "--episodes", "1",
                              "--out", str(tmp_path / "run"), "--no-progress"])
    assert res.exit_code == 2 and field in res.output.replace("\n", " ") and "Traceback" not in res.output
    assert not (tmp_path / "run").exists()


def test_bad_cli_value_names_the_field(tmp_path):
    res = runner.invoke(app, ["train", "--recertify-every", "0", "--episodes", "1",
                              "--out", str(tmp_path / "run"), "--no-progress"])
    assert res.exit_code == 2 and "train.recertify.every" in res.output
    assert not (tmp_path / "run").exists()


def test_help_documents_the_options():
    res = runner.invoke(app, ["train", "--help"])
    assert res.exit_code == 0
    for opt in ("--recertify", "--no-recertify", "--recertify-every", "--recertify-model"):
        assert opt in res.output


def test_tiny_cli_run_recertifies_logs_and_resumes_with_its_own_settings(tiny_dir, tmp_path):
    cfg, run = _toml(tmp_path, TRAIN + RECERT), tmp_path / "run"
    res = runner.invoke(app, ["train", "--artifact", str(tiny_dir), "--config", str(cfg), "--recertify",
                              "--episodes", "3", "--seed", "0", "--out", str(run), "--no-progress"])
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in (run / "recert.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == [2] and rows[0]["accepted"], rows  # every 2, not after the last
    assert rows[0]["c_new"] > rows[0]["c_old"] and rows[0]["volume_ratio"] == pytest.approx(1.44)
    assert (run / "recert" / "ep0002" / "manifest.json").is_file()
    assert "re-certifications 1 (1 accepted" in res.output
    info = json.loads((run / "run.json").read_text())
    assert info["config"]["recertify"]["every"] == 2 and info["recertify"]["levels"] == [0.6]
    # --resume reads the hook from run.json; changing it there is refused, naming the cause
    res = runner.invoke(app, ["train", "--resume", str(run), "--no-recertify", "--no-progress"])
    assert res.exit_code == 2 and "resumed run" in res.output
    res = runner.invoke(app, ["train", "--resume", str(run), "--episodes", "4", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 4
    # as in an uninterrupted 4-episode run: every 2 gives episode 2 only (4 is the last)
    assert (run / "recert.jsonl").read_text().splitlines() == [json.dumps(r) for r in rows]
