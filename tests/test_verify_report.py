"""The report: files, summary.json schema round trip, the CLI, and the HTML in headless Chromium."""

from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner
from verify_cases import TinyQ, sampled_artifact

from shieldkit.cli import app
from shieldkit.safety.artifact import read_artifact
from shieldkit.verify.policy_io import policy_from_network
from shieldkit.verify.report import verify_policy
from shieldkit.verify.schema import VerifyConfig, VerifySummary

torch.set_num_threads(1)
FAST = VerifyConfig(depth=1, episodes=6, horizon=200, noise_levels=[0.0, 1.0], masspoles=[0.1, 0.3],
                    lengths=[0.5], falsify_popsize=2, falsify_maxiter=1, falsify_horizon=60,
                    attribution_states=200, inflate_noise_check=True)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rep")
    art = read_artifact(sampled_artifact(tmp / "art", shape=(5, 5, 5, 5)))
    torch.manual_seed(0)
    pol = policy_from_network(TinyQ(hidden=(16, 16)), {"kind": "q", "obs_dim": 4, "n_actions": 2}, name="tiny")
    res = verify_policy(art, pol, tmp / "report", progress=False, config=FAST)
    return tmp, res


def test_report_files_and_summary_round_trip(report):
    tmp, res = report
    out = tmp / "report"
    for name in ("report.md", "report.html", "summary.json", "summary.schema.json"):
        assert (out / name).is_file()
    text = (out / "summary.json").read_text()
    s = VerifySummary.model_validate_json(text)
    assert s.model_dump(mode="json") == res.summary
    assert VerifySummary.model_validate(res.summary) == s
    assert s.check.cells == s.certificate.certified_cells > 0
    assert s.check_inflated is not None and s.check_inflated.certified_share <= s.check.certified_share + 1e-12
    assert len(s.robustness) == 2 * 5 and {w.target for w in s.falsification} == {"unshielded", "shielded"}
    assert abs(sum(s.attribution.phi) - 1) < 1e-9
    md = res.report_md.read_text()
    assert f"{s.check.certified_share:.4g}" in md and md.count("](figures/") >= 4
    for m in re.findall(r"\]\((figures/[^)]+)\)", md):
        assert (out / m).is_file()
    with pytest.raises(ValueError):
        VerifySummary.model_validate({**res.summary, "junk": 1})


def test_html_is_self_contained(report):
    html = report[1].report_html.read_text()
    assert html.count("src='data:image/png;base64,") >= 4
    assert not re.search(r"(src|href)=['\"](https?:|//)", html)


def _chromium() -> str | None:
    exe = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
    if exe:
        return exe
    try:
        subprocess.run(["apt-get", "update"], check=True, capture_output=True, timeout=300)
        subprocess.run(["apt-get", "install", "-y", "chromium"], check=True, capture_output=True, timeout=600)
    except (OSError, subprocess.SubprocessError) as exc:
        print(f"chromium could not be installed: {exc}")
        return None
    return shutil.which("chromium")


def test_html_renders_in_headless_chromium(report, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("headless Chromium is not installed and apt-get could not install it")
    flags = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run",
             f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000"]
    url = report[1].report_html.resolve().as_uri()
    shot = tmp_path / "shot.png"
    subprocess.run([*flags, f"--screenshot={shot}", "--window-size=1200,2400", url], check=True,
                   capture_output=True, timeout=120)
    head = shot.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and struct.unpack(">II", head[16:24]) == (1200, 2400)
    dom = subprocess.run([*flags, "--dump-dom", url], check=True, capture_output=True, text=True, timeout=120).stdout
    imgs = re.findall(r"<img[^>]*>", dom)
    loaded = [i for i in imgs if 'data-loaded="true"' in i and "data:image/png;base64," in i]
    assert len(loaded) >= 4, f"{len(loaded)} of {len(imgs)} images loaded"


def test_cli_refuses_bad_inputs_with_exit_code_2(report, tmp_path):
    tmp, _ = report
    runner = CliRunner()
    r = runner.invoke(app, ["verify", "--artifact", str(tmp / "art"), "--policy", str(tmp_path / "none.zip"),
                            "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "no such file" in " ".join(r.output.split())
    r = runner.invoke(app, ["verify", "--artifact", str(tmp_path), "--policy", str(tmp_path),
                            "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "manifest.json: missing" in " ".join(r.output.split())
    cfg = tmp_path / "c.toml"
    cfg.write_text("[verify]\nepisodes = 0\n")
    r = runner.invoke(app, ["verify", "--artifact", str(tmp / "art"), "--policy", str(tmp_path),
                            "--config", str(cfg), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "verify.episodes" in " ".join(r.output.split())
    assert not Path(tmp_path / "o").exists()
