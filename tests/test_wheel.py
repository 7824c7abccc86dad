"""Packaging: a built wheel (not the editable install) works from another directory.

The wheel is built with ``pip wheel --no-deps --no-build-isolation`` and installed with the
project's pip into a fresh venv (``--without-pip``) whose only link to the project's venv is a
``.pth`` line naming its site-packages, for the dependencies.  A path line in a ``.pth`` is
only appended to ``sys.path`` (the ``.pth`` files inside it, e.g. the editable install's
finder, are not executed), so ``shieldkit`` itself can only come from the wheel — the test
asserts that, then runs ``schema``, ``synthesize --stage lmi`` with the packaged default
config and ``inspect`` from a directory without ``configs/``.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import venv
from pathlib import Path

import pytest

from shieldkit.resources import default_config_path, schema_path

REPO = Path(__file__).resolve().parents[1]


def test_repo_config_is_the_packaged_default():
    """configs/cartpole.toml is the packaged default (one source), and it parses."""
    repo_cfg = REPO / "configs" / "cartpole.toml"
    assert default_config_path().is_file() and default_config_path().parent.name == "configs"
    assert repo_cfg.read_bytes() == default_config_path().read_bytes()
    from shieldkit.config import load_config

    assert load_config(default_config_path()).name == tomllib.loads(repo_cfg.read_text())["name"]
    assert schema_path().is_file()


def _run(args, cwd, timeout=120):
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    # build from a clean copy of the sources: setuptools' in-tree build/ would carry stale modules
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for pkg in ("shieldkit", "synthesis", "safety", "agents", "verify"):
        shutil.copytree(REPO / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    r = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
              str(tmp / "dist"), str(src)], cwd=tmp, timeout=180)
    assert r.returncode == 0, r.stderr
    (whl,) = (tmp / "dist").glob("shieldkit-*.whl")
    env = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env)
    py = env / "bin" / "python"
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp).stdout.strip())
    (site / "_shieldkit_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    r = _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "-q",
              str(whl)], cwd=tmp, timeout=180)
    assert r.returncode == 0, r.stderr
    work = tmp / "elsewhere"
    work.mkdir()
    return py, env / "bin" / "shieldkit", site, work


def test_wheel_installs_and_runs_from_another_directory(wheel_env, tmp_path):
    py, exe, site, work = wheel_env
    r = _run([str(py), "-c", "import shieldkit, shieldkit.safety.artifact as a; print(shieldkit.__file__); "
              "print(a.SCHEMA_PATH)"], work)
    pkg_file, schema = r.stdout.split()
    assert Path(pkg_file).is_relative_to(site), "shieldkit was not imported from the installed wheel"
    assert Path(schema).is_file() and Path(schema).is_relative_to(site)
    assert (site / "shieldkit" / "configs" / "cartpole.toml").is_file()

    r = _run([str(exe), "schema"], work)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["title"] == "Manifest"

    r = _run([str(exe), "synthesize", "--stage", "lmi", "--out", "art"], work, timeout=240)
    assert r.returncode == 0, r.stderr + r.stdout
    assert f"config: {site / 'shieldkit' / 'configs' / 'cartpole.toml'}" in r.stdout.replace("\n", "")
    rec = json.loads((work / "art" / "stages" / "lmi.json").read_text())
    packaged = tomllib.loads((site / "shieldkit" / "configs" / "cartpole.toml").read_text())
    assert rec["meta"]["lmi"]["tau"] == packaged["lmi"]["tau"] and rec["meta"]["lmi"]["certified"]

    from test_shield import synthetic_discrete

    art = synthetic_discrete(tmp_path)
    r = _run([str(exe), "inspect", str(art)], work)
    assert r.returncode == 0, r.stderr
    assert "hashes and schema verified" in r.stdout


def test_the_wide_config_parses_to_plan_wide_at_095_h10_and_is_packaged():
    from shieldkit.config import load_config

    path = default_config_path().parent / "cartpole_wide.toml"
    assert (REPO / "configs" / "cartpole_wide.toml").read_bytes() == path.read_bytes()
    cfg = load_config(path)
    assert cfg.lyapunov.source == "plan-wide" and cfg.certify.plan_levels[0] == 0.95
    assert cfg.certify.plan_horizon == 10 and cfg.certify.decrease_levels == () and cfg.certify.layer
    # everything else is the default job's
    default = load_config(default_config_path())
    assert cfg.uncertainty == default.uncertainty and cfg.gp == default.gp and cfg.plant == default.plant
