"""P5b and P7: the shipped discrete certificate end to end, and the main job's wall time.

Run: ``.venv/bin/python -m bench.bench_pipeline [--part p5b|p5b_all|p5b_1e6|p7|all] [--quick]``.
Writes ``bench/results/pipeline.json`` (parts measured in earlier calls are kept).

* ``p5b``: ``shieldkit synthesize`` on the default config with the continuous certificate
  switched off (so only the discrete one is built): wall time, CPU time of the command and
  its pool workers, and the per-stage times the stages record (``stages/*.json``, time_s).
* ``p5b_all``: the whole default ``shieldkit synthesize`` (both certificates: discrete plans and
  the continuous saturated law), as shipped.
* ``p5b_1e6``: the discrete one with every discrete grid at 32⁴ = 1.05·10⁶ cells.
* ``p7``: ``shieldkit run`` on the default config (``make run`` after set-up), in a fresh
  working directory so nothing in the tree is touched; which stages it ran is read off
  its output.

Each command runs as a child process; wall times on a shared machine depend on its load,
so the load average is stored next to each figure and the CPU seconds are given as well.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from bench.common import RESULTS_DIR, write_result

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "cartpole.toml"
SHIELDKIT = Path(sys.executable).with_name("shieldkit")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(data: dict, prefix: str = "") -> str:
    """Minimal TOML writer for the config's shape (scalars, lists, nested tables)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            name = f"{prefix}{k}"
            lines += ["", f"[{name}]", dump_toml(v, name + ".")]
    return "\n".join(lines)


def derived_config(path: Path, cells: int | None, quick: bool, continuous: bool = False) -> Path:
    """The default config, continuous certificate off (unless ``continuous``); discrete grids at ``cells``⁴ if given."""
    cfg = tomllib.loads(CONFIG.read_text())
    cert = cfg.setdefault("certify", {})
    cert["continuous"] = bool(continuous)
    if quick:
        cells = cells or 8
        cert["plan_split"] = 0
    if cells:
        for key in ("plan_cells", "cells"):
            if key in cert:
                cert[key] = [cells] * 4
    path.write_text(dump_toml(cfg) + "\n")
    return path


def _run(cmd: list[str], cwd: Path, timeout: float) -> dict:
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    load0 = os.getloadavg()
    t = time.perf_counter()
    try:
        out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False)
        rc, text = out.returncode, out.stdout + out.stderr
    except subprocess.TimeoutExpired as err:
        rc, text = "timeout", str(err)
    wall = time.perf_counter() - t
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"cmd": " ".join(str(c) for c in cmd[1:]), "returncode": rc, "wall_s": wall,
            "cpu_s": (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime),
            "load_avg_before": load0, "load_avg_after": os.getloadavg(),
            "output_tail": text.strip().splitlines()[-25:]}


def synth(cells: int | None, quick: bool, timeout: float, continuous: bool = False) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = derived_config(tmp / "config.toml", cells, quick, continuous)
        row = _run([str(SHIELDKIT), "synthesize", "--config", str(cfg), "--out", str(tmp / "art")], tmp, timeout)
        stages = {}
        for f in sorted((tmp / "art" / "stages").glob("*.json")):
            meta = json.loads(f.read_text()).get("meta", {})
            stages[f.stem] = meta.get("time_s", meta.get("fit", {}).get("fit_seconds"))
        row["stage_time_s"] = stages
        row["discrete_manifest"] = (tmp / "art" / "discrete" / "manifest.json").exists()
        cert = json.loads((tmp / "art" / "stages" / "certify.json").read_text()) \
            if (tmp / "art" / "stages" / "certify.json").exists() else {}
        row["certificate_meta_keys"] = sorted(cert.get("meta", {}))
    row["cells_per_dim"] = cells
    row["continuous_certificate"] = bool(continuous)
    return row


def p7(quick: bool, timeout: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = derived_config(Path(tmp) / "config.toml", None, True) if quick else CONFIG
        row = _run([str(SHIELDKIT), "run", "--config", str(cfg)], Path(tmp), timeout)
        made = sorted(str(p.relative_to(tmp)) for p in Path(tmp).rglob("*")
                      if p.is_dir() and len(p.relative_to(tmp).parts) <= 2)
    text = "\n".join(row["output_tail"]).lower()
    row["has_training"] = "train" in text
    row["has_verify"] = "verif" in text
    row["directories_written"] = made
    return row


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("p5b", "p5b_all", "p5b_1e6", "p7", "all"), default="all")
    ap.add_argument("--quick", action="store_true", help="8⁴-cell grids, no splitting (smoke run)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per command")
    args = ap.parse_args(argv)
    name = "pipeline_quick" if args.quick else "pipeline"
    prev = RESULTS_DIR / f"{name}.json"
    payload = json.loads(prev.read_text())["results"] if prev.exists() else {}
    parts = ("p5b", "p5b_all", "p5b_1e6", "p7") if args.part == "all" else (args.part,)
    for part in parts:
        if part == "p5b":
            payload["p5b"] = synth(None, args.quick, args.timeout)
        elif part == "p5b_all":
            payload["p5b_all"] = synth(None, args.quick, args.timeout, continuous=True)
        elif part == "p5b_1e6":
            payload["p5b_1e6"] = synth(None if args.quick else 32, args.quick, args.timeout)
        else:
            payload["p7"] = p7(args.quick, args.timeout)
        r = payload[part]
        print(f"  {part}: rc {r['returncode']}, wall {r['wall_s']:.1f} s, CPU {r['cpu_s']:.1f} s, "
              f"load {r['load_avg_before'][0]:.1f}; stages {r.get('stage_time_s')}", flush=True)
    payload["targets"] = {"p5b_s": 30, "p5b_all_s": 30, "p5b_1e6_s": 300, "p7_s": 600}
    payload["met_wall"] = {k: (payload[k]["returncode"] == 0 and payload[k]["wall_s"] <= payload["targets"][f"{k}_s"])
                           for k in ("p5b", "p5b_all", "p5b_1e6", "p7") if k in payload}
    print(write_result(name, payload))
    return payload


if __name__ == "__main__":
    main()
