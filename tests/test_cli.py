"""The command line: --help everywhere, user errors as messages (exit 2), stage hand-over."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from shieldkit.cli import app
from shieldkit.stages import read_stage, write_stage
from shieldkit.synthesis.errors import ArtifactError

runner = CliRunner()


@pytest.mark.parametrize("cmd", [[], ["synthesize"], ["inspect"], ["falsify"], ["run"], ["schema"]])
def test_help_everywhere(cmd):
    res = runner.invoke(app, [*cmd, "--help"])
    assert res.exit_code == 0, res.output
    assert "Usage" in res.output


def test_bad_config_is_a_message_naming_the_field(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[lmi]\ntau = -2\n")
    res = runner.invoke(app, ["synthesize", "--config", str(cfg), "--out", str(tmp_path / "a")])
    assert res.exit_code == 2
    assert "lmi.tau" in res.output
    assert "Traceback" not in res.output


def test_later_stage_without_earlier_one_is_a_clear_error(tmp_path):
    res = runner.invoke(app, ["synthesize", "--stage", "certify", "--out", str(tmp_path / "a")])
    assert res.exit_code == 2
    assert "--stage lmi" in res.output


def test_inspect_of_missing_artifact_is_a_clear_error(tmp_path):
    res = runner.invoke(app, ["inspect", str(tmp_path / "nothing")])
    assert res.exit_code == 2
    assert "Traceback" not in res.output


def test_schema_prints_json():
    res = runner.invoke(app, ["schema"])
    assert res.exit_code == 0
    assert json.loads(res.output)["title"] == "Manifest"


def test_stage_files_refuse_tampering(tmp_path):
    write_stage(tmp_path, "gp", {"a": 1}, {"x": np.arange(4.0)})
    meta, arrays = read_stage(tmp_path, "gp")
    assert meta == {"a": 1}
    np.testing.assert_array_equal(arrays["x"], np.arange(4.0))
    rec = json.loads((tmp_path / "stages" / "gp.json").read_text())
    rec["arrays"]["x"]["sha256"] = "0" * 64
    (tmp_path / "stages" / "gp.json").write_text(json.dumps(rec))
    with pytest.raises(ArtifactError, match="SHA-256"):
        read_stage(tmp_path, "gp")


def test_synthesize_stage_lmi_certifies_and_writes_its_results(tmp_path):
    out = tmp_path / "run"
    res = runner.invoke(app, ["synthesize", "--stage", "lmi", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "CERTIFIED" in res.output and "NOT certified" not in res.output
    meta, arrays = read_stage(out, "lmi")
    assert meta["lmi"]["certified"] is True
    G = arrays["G"]
    assert G.shape == (2, 1, 4)
    # the gains push +x when the pole leans/falls toward +x
    assert np.all(G[:, 0, 2] > 0) and np.all(G[:, 0, 3] > 0)
    assert np.all(np.linalg.eigvalsh(arrays["P_lmi"]) > 0)
