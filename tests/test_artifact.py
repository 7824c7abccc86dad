"""Artifact format v1: round trip, refusals naming the field/array, schema, numpy-only reader."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from shieldkit.safety.artifact import (
    ARRAYS_FILE,
    MANIFEST_FILE,
    SCHEMA_PATH,
    Artifact,
    Manifest,
    array_sha256,
    manifest_json_schema,
    pack_admissible,
    read_artifact,
    write_artifact,
)
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ArtifactError
from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
from shieldkit.synthesis.plant import NOMINAL, action_to_force, linearize_upright, step

REPO = Path(__file__).resolve().parent.parent


def synthetic_discrete(shape=(3, 3, 5, 5), c_n=None):
    """A small hand-made discrete artifact: LQR P/K, a coarse grid, tables from cell centers.

    Not a certificate (tables come from the nominal model at cell centres only): it
    exercises the format and the shield's logic, nothing more.
    """
    A, B = linearize_upright()
    lq = lqr_design(A, B, SAMPLED_LOOP_Q, SAMPLED_LOOP_R)
    P, K = lq.P, lq.K
    grid = Grid(lo=[-2.4, -3.0, -0.21, -3.0], hi=[2.4, 3.0, 0.21, 3.0], shape=shape)
    centers = grid.centers(np.arange(grid.n_cells))
    V = np.einsum("ni,ij,nj->n", centers, P, centers)
    if c_n is None:
        c_n = float(np.quantile(V, 0.3))
    nxt = np.stack([step(centers, action_to_force(np.full(grid.n_cells, a))) for a in (0, 1)], 1)
    vn = np.einsum("nki,ij,nkj->nk", nxt, P, nxt)
    adm = vn <= c_n
    backup = np.where(adm.any(1), np.argmin(vn, 1), -1).astype(np.int8)
    backup[V > 4 * c_n] = -1
    arrays = {
        "P": P,
        "K": K,
        **grid.to_arrays(),
        "noise_bound": np.zeros(4),
        "cell_backup": backup,
        "cell_admissible": pack_admissible(adm),
        "cell_admissible_decrease": pack_admissible(vn <= V[:, None] * 0.99),
        "cell_upper_next_v": vn,
    }
    fields = dict(
        plant={"name": "cartpole", "parameters": NOMINAL.as_dict()},
        uncertainty={"masspole": (0.08, 0.12)},
        backup={"kind": "table", "table": "cell_backup", "action_map": {"0": -10.0, "1": 10.0},
                "design": {"Q": list(SAMPLED_LOOP_Q), "R": SAMPLED_LOOP_R}},
        action_space={"kind": "discrete", "n": 2},
        c_n=c_n,
        c_0=c_n / 10,
        lipschitz={"L_v": 1.0, "L_f": 1.1},
        beta=2.0,
        confidence=0.95,
        solver={"name": "python-control care", "status": "optimal", "recheck_margins": {"P_min_eig": 1e-3}},
        certificate={"synthetic": True},
    )
    return arrays, fields


@pytest.fixture
def art_dir(tmp_path):
    arrays, fields = synthetic_discrete()
    return write_artifact(tmp_path / "a", arrays, **fields)


def _rewrite_manifest(d: Path, mutate):
    raw = json.loads((d / MANIFEST_FILE).read_text())
    mutate(raw)
    (d / MANIFEST_FILE).write_text(json.dumps(raw))


def _rewrite_arrays(d: Path, mutate):
    with np.load(d / ARRAYS_FILE, allow_pickle=False) as z:
        arrs = {k: z[k].copy() for k in z.files}
    mutate(arrs)
    np.savez(d / ARRAYS_FILE, **arrs)


# --------------------------------------------------------------------------- round trip


def test_round_trip(art_dir):
    arrays, fields = synthetic_discrete()
    art = read_artifact(art_dir)
    assert isinstance(art, Artifact)
    assert set(art.arrays) == set(arrays)
    for k, v in arrays.items():
        np.testing.assert_array_equal(art.arrays[k], v)
        assert art.arrays[k].dtype == np.asarray(v).dtype
        assert not art.arrays[k].flags.writeable
    assert art.c_n == fields["c_n"] and art.c_0 == fields["c_0"]
    assert art.manifest.schema_version == 1
    assert art.manifest.uncertainty["masspole"] == (0.08, 0.12)
    assert art.manifest.grid.shape == [3, 3, 5, 5]
    np.testing.assert_array_equal(art.grid.shape, [3, 3, 5, 5])
    with pytest.raises(ValueError):
        art.arrays["P"][0, 0] = 1.0
    with pytest.raises(TypeError):
        art.arrays["P"] = np.eye(4)
    x = np.array([[0.0, 0.0, 0.01, 0.0], [2.0, 2.0, 0.2, 2.0], [np.nan, 0, 0, 0]])
    np.testing.assert_allclose(art.V(x[:2]), np.einsum("ni,ij,nj->n", x[:2], art.P, x[:2]))
    np.testing.assert_array_equal(art.in_safe_set(x), [True, False, False])


def test_manifest_deterministic_except_created(tmp_path):
    arrays, fields = synthetic_discrete()
    a = write_artifact(tmp_path / "a", arrays, created="2026-01-01T00:00:00+00:00", **fields)
    b = write_artifact(tmp_path / "b", arrays, **fields)
    c = write_artifact(tmp_path / "c", arrays, created=None, **fields)
    ma, mb, mc = (json.loads((d / MANIFEST_FILE).read_text()) for d in (a, b, c))
    assert "created" in mb and mc["created"] is None
    for m in (ma, mb, mc):
        m.pop("created")
    assert ma == mb == mc
    d = write_artifact(tmp_path / "d", arrays, created=None, **fields)
    assert (c / MANIFEST_FILE).read_bytes() == (d / MANIFEST_FILE).read_bytes()


def test_hash_covers_dtype_and_shape():
    a = np.arange(6, dtype=np.int64)
    assert array_sha256(a) != array_sha256(a.reshape(2, 3))
    assert array_sha256(a) != array_sha256(a.astype(np.float64))
    assert array_sha256(a) == array_sha256(a.copy())


def test_overwrite_is_whole_and_leaves_no_temp(tmp_path):
    arrays, fields = synthetic_discrete()
    d = write_artifact(tmp_path / "a", arrays, **fields)
    fields2 = dict(fields, c_n=fields["c_n"] / 2, c_0=fields["c_0"] / 2)
    write_artifact(d, arrays, **fields2)
    assert read_artifact(d).c_n == fields["c_n"] / 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]


def test_failed_write_leaves_old_artifact(tmp_path, monkeypatch):
    arrays, fields = synthetic_discrete()
    d = write_artifact(tmp_path / "a", arrays, **fields)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        write_artifact(d, arrays, **dict(fields, c_n=1.0, c_0=0.1))
    assert read_artifact(d).c_n == fields["c_n"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]


# --------------------------------------------------------------------------- refusals


def test_tampered_array_byte_is_refused_naming_array(art_dir):
    def flip(arrs):
        t = arrs["cell_backup"]
        t[0] = 1 - t[0] if t[0] >= 0 else 0

    _rewrite_arrays(art_dir, flip)
    with pytest.raises(ArtifactError, match=r"array 'cell_backup': SHA-256 mismatch"):
        read_artifact(art_dir)


def test_tampered_file_bytes_refused(art_dir):
    # flip one byte of P's data inside the raw npz (stored uncompressed)
    raw = bytearray((art_dir / ARRAYS_FILE).read_bytes())
    P = read_artifact(art_dir).arrays["P"]
    pos = raw.find(P.tobytes())
    assert pos > 0
    raw[pos + 3] ^= 0x01
    (art_dir / ARRAYS_FILE).write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match=r"array 'P'"):
        read_artifact(art_dir)


def test_missing_manifest_field_named(art_dir):
    _rewrite_manifest(art_dir, lambda m: m.pop("c_n"))
    with pytest.raises(ArtifactError, match=r"manifest\.c_n: field required"):
        read_artifact(art_dir)


def test_nested_missing_field_named(art_dir):
    _rewrite_manifest(art_dir, lambda m: m["backup"].pop("kind"))
    with pytest.raises(ArtifactError, match=r"manifest\.backup\.kind: field required"):
        read_artifact(art_dir)


def test_unknown_field_refused(art_dir):
    _rewrite_manifest(art_dir, lambda m: m.update(surprise=1))
    with pytest.raises(ArtifactError, match=r"manifest\.surprise"):
        read_artifact(art_dir)


def test_wrong_schema_version(art_dir):
    _rewrite_manifest(art_dir, lambda m: m.update(schema_version=2))
    with pytest.raises(ArtifactError, match=r"unsupported schema_version 2; this toolkit reads 1"):
        read_artifact(art_dir)
    _rewrite_manifest(art_dir, lambda m: m.pop("schema_version"))
    with pytest.raises(ArtifactError, match=r"manifest\.schema_version: field required"):
        read_artifact(art_dir)


def test_extra_array_refused(art_dir):
    _rewrite_arrays(art_dir, lambda a: a.update(junk=np.zeros(3)))
    with pytest.raises(ArtifactError, match=r"array 'junk': present in arrays.npz but not listed"):
        read_artifact(art_dir)


def test_missing_array_refused(art_dir):
    _rewrite_arrays(art_dir, lambda a: a.pop("cell_admissible"))
    with pytest.raises(ArtifactError, match=r"array 'cell_admissible': listed in manifest.arrays but missing"):
        read_artifact(art_dir)


def test_wrong_shape_refused(art_dir):
    _rewrite_arrays(art_dir, lambda a: a.update(P=a["P"][:, :3].copy()))
    with pytest.raises(ArtifactError, match=r"array 'P': shape \[4, 3\]"):
        read_artifact(art_dir)


def test_wrong_shape_consistent_manifest_refused(tmp_path):
    arrays, fields = synthetic_discrete()
    arrays["cell_admissible"] = arrays["cell_admissible"][:10]
    with pytest.raises(ArtifactError, match=r"array 'cell_admissible': shape \(10,\), expected \(225,\)"):
        write_artifact(tmp_path / "a", arrays, **fields)


def test_missing_required_array_on_write(tmp_path):
    arrays, fields = synthetic_discrete()
    arrays.pop("cell_backup")
    with pytest.raises(ArtifactError, match=r"required array 'cell_backup'"):
        write_artifact(tmp_path / "a", arrays, **fields)
    assert not (tmp_path / "a").exists()


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda a, f: a.update(P=a["P"] + np.triu(np.ones((4, 4)), 1)), r"array 'P': P is not symmetric"),
        (lambda a, f: a.update(P=-a["P"]), r"array 'P': P is not positive definite"),
        (lambda a, f: f.update(c_n=-1.0), r"manifest.c_n"),
        (lambda a, f: f.update(c_0=f["c_n"] * 2), r"manifest.c_0: need 0 <= c_0 <= c_n"),
        (lambda a, f: a.update(cell_backup=np.full_like(a["cell_backup"], 5)), r"array 'cell_backup'"),
        (lambda a, f: (a.update(noise_bound=np.ones(4)), f.update(noise_bound=[0.0] * 4)),
         r"manifest.noise_bound .* != array noise_bound"),
        (lambda a, f: f.update(noise_bound=[-1.0, 0, 0, 0]), r"manifest.noise_bound"),
        (lambda a, f: f.update(grid={"lo": [0] * 4, "hi": [1] * 4, "shape": [3, 3, 5, 5],
                                     "spacing": [1 / 3] * 4}), r"manifest.grid.lo"),
        (lambda a, f: a.update(grid_shape=np.array([3, 3, 5, 6])), r"shape"),
        (lambda a, f: f["backup"].update(action_map={"0": -10.0}), r"manifest.backup.action_map"),
        (lambda a, f: f.update(c_n=float("nan")), r"manifest.c_n"),
        (lambda a, f: f["backup"].update(kind="it2-lmi"), r"manifest.controller"),
        (lambda a, f: f.update(uncertainty={"masspole": (0.2, 0.1)}), r"manifest.uncertainty"),
        (lambda a, f: a.update(cell_admissible=np.zeros_like(a["cell_admissible"])),
         r"array 'cell_backup': cell \d+ has backup action \d whose bit is not set"),
    ],
)
def test_sanity_refusals(tmp_path, change, match):
    arrays, fields = synthetic_discrete()
    change(arrays, fields)
    with pytest.raises(ArtifactError, match=match):
        write_artifact(tmp_path / "a", arrays, **fields)


def test_sanity_checked_on_read_too(art_dir):
    # a manifest edited by hand (c_0 > c_n) that still validates against the schema
    _rewrite_manifest(art_dir, lambda m: m.update(c_0=m["c_n"] * 3))
    with pytest.raises(ArtifactError, match=r"manifest.c_0"):
        read_artifact(art_dir)


def test_object_array_refused_on_write_and_pickle_never_loaded(tmp_path, art_dir):
    arrays, fields = synthetic_discrete()
    arrays["obj"] = np.array([{"a": 1}], dtype=object)
    with pytest.raises(ArtifactError, match=r"array 'obj': dtype object is not allowed"):
        write_artifact(tmp_path / "x", arrays, **fields)
    assert not (tmp_path / "x").exists()
    # an npz smuggling a pickled object array is refused at load time, never unpickled
    with np.load(art_dir / ARRAYS_FILE, allow_pickle=False) as z:
        arrs = {k: z[k] for k in z.files}
    arrs["evil"] = np.array([object()], dtype=object)
    np.savez(art_dir / ARRAYS_FILE, **arrs)
    with pytest.raises(ArtifactError, match=r"array 'evil'.*pickle"):
        read_artifact(art_dir)


def test_no_pickle_in_source():
    src = (REPO / "safety" / "artifact.py").read_text() + (REPO / "safety" / "shield.py").read_text()
    assert "import pickle" not in src
    assert "allow_pickle=" + "True" not in src  # split so repo-wide greps do not flag this line
    for call in re.findall(r"np\.load\([^)]*\)", src):
        assert "allow_pickle=False" in call


def test_missing_files_and_bad_json(tmp_path, art_dir):
    with pytest.raises(ArtifactError, match="does not exist"):
        read_artifact(tmp_path / "nope")
    (art_dir / MANIFEST_FILE).write_text("{not json")
    with pytest.raises(ArtifactError, match=r"manifest.json: not valid JSON"):
        read_artifact(art_dir)
    (art_dir / ARRAYS_FILE).unlink()
    with pytest.raises(ArtifactError, match=r"arrays.npz: missing"):
        read_artifact(art_dir)


def test_corrupt_npz_refused(art_dir):
    (art_dir / ARRAYS_FILE).write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(ArtifactError, match=r"arrays.npz"):
        read_artifact(art_dir)


# --------------------------------------------------------------------------- schema


def test_committed_schema_equals_generated():
    committed = json.loads(SCHEMA_PATH.read_text())
    assert committed == manifest_json_schema(), (
        "shieldkit/schema/manifest.schema.json is stale: run "
        "`.venv/bin/python -m shieldkit.safety.artifact`"
    )
    assert SCHEMA_PATH == REPO / "shieldkit" / "schema" / "manifest.schema.json"


def test_schema_forbids_extra_and_requires_core_fields():
    s = Manifest.model_json_schema()
    assert s["additionalProperties"] is False
    for f in ("schema_version", "c_n", "c_0", "arrays", "backup", "plant", "noise_bound"):
        assert f in s["required"]
    assert s["properties"]["schema_version"]["const"] == 1


# --------------------------------------------------------------------------- artifact API


def test_backup_action_table_and_fallback(art_dir):
    art = read_artifact(art_dir)
    g = art.grid
    centers = g.centers(np.arange(g.n_cells))
    ba = art.backup_action(centers)
    tab = art.arrays["cell_backup"]
    certified = tab >= 0
    assert certified.any() and (~certified).any()
    np.testing.assert_array_equal(ba.action[certified], tab[certified])
    assert not ba.fallback[certified].any() and ba.fallback[~certified].all()
    lin = np.where(centers @ art.K[0] >= 0, 1, 0)  # sign(Kx), ties at 0 are measure zero here
    np.testing.assert_array_equal(ba.action[~certified], lin[~certified])
    off = np.array([[10.0, 0, 0.1, 0]])
    assert art.backup_action(off).fallback[0]


def test_admissible_mask(art_dir):
    art = read_artifact(art_dir)
    g = art.grid
    flat = np.arange(g.n_cells)
    m = art.admissible_mask(g.centers(flat), "invariance")
    bits = art.arrays["cell_admissible"]
    certified = art.arrays["cell_backup"] >= 0
    expected = ((bits[:, None] >> np.arange(2)) & 1).astype(bool) & certified[:, None]
    np.testing.assert_array_equal(m, expected)
    assert not art.admissible_mask(np.array([[np.nan] * 4])).any()


def test_doc_reader_matches_artifact(art_dir):
    text = (REPO / "docs" / "artifact.md").read_text()
    mt = re.search(r"<!-- numpy-reader -->\s*```python\n(.*?)```", text, re.S)
    assert mt, "docs/artifact.md lost its numpy-reader block"
    code = mt.group(1)
    assert "shieldkit" not in code and "pickle" not in code.replace("allow_pickle=False", "")
    ns: dict = {}
    exec(compile(code, "docs/artifact.md", "exec"), ns)
    man, arr = ns["load"](str(art_dir))
    art = read_artifact(art_dir)
    rng = np.random.default_rng(0)
    X = rng.uniform(art.grid.lo * 1.1, art.grid.hi * 1.1, size=(3000, 4))
    X[:10] = art.grid.centers(np.arange(10))
    X[10] = art.grid.hi  # upper face
    np.testing.assert_allclose(ns["V"](arr, X), art.V(X), rtol=1e-12)
    np.testing.assert_array_equal(ns["inside"](man, arr, X), art.in_safe_set(X))
    np.testing.assert_array_equal(ns["cell"](arr, X), art.grid.cell_index(X))
    np.testing.assert_array_equal(ns["backup"](man, arr, X), art.backup_action(X).action)
    assert art.in_safe_set(X).any() and not art.in_safe_set(X).all()


def _continuous(tmp_path, kind="lqr"):
    arrays, fields = synthetic_discrete()
    for k in ("cell_backup", "cell_admissible", "cell_admissible_decrease", "cell_upper_next_v"):
        arrays.pop(k)
    cells = int(np.prod(arrays["grid_shape"]))
    arrays["cell_radius"] = np.full(cells, 0.1)
    fields["backup"] = {"kind": kind}
    fields["action_space"] = {"kind": "continuous", "low": [-10.0], "high": [10.0]}
    if kind == "it2-lmi":
        K = arrays["K"]
        arrays["G"] = np.stack([K * 0.5, K * 1.5])  # (2, 1, 4)
        arrays["ctrl_breakpoints"] = np.array([-0.2, 0.0, 0.2])
        arrays["ctrl_lower"] = np.array([[0.8, 0.4, 0.0], [0.0, 0.4, 0.8]])
        arrays["ctrl_upper"] = np.array([[1.0, 0.6, 0.2], [0.2, 0.6, 1.0]])
        fields["controller"] = {"premise_index": 2, "gains": "G", "breakpoints": "ctrl_breakpoints",
                                "lower": "ctrl_lower", "upper": "ctrl_upper", "lower_weight": 0.5}
    return write_artifact(tmp_path / kind, arrays, **fields)


def test_continuous_backup_is_clipped_linear_law_and_doc_reader(tmp_path):
    d = _continuous(tmp_path)
    art = read_artifact(d)
    X = np.random.default_rng(3).uniform(-1, 1, (500, 4)) * [2, 2, 0.2, 2]
    u = art.backup_action(X).action
    np.testing.assert_allclose(u, np.clip(X @ art.K.T, -10, 10))
    assert (np.abs(u) == 10).any() and (np.abs(u) < 10).any()
    with pytest.raises(ArtifactError, match="continuous"):
        art.admissible_mask(X)
    text = (REPO / "docs" / "artifact.md").read_text()
    code = re.search(r"<!-- numpy-reader -->\s*```python\n(.*?)```", text, re.S).group(1)
    ns: dict = {}
    exec(compile(code, "docs/artifact.md", "exec"), ns)
    man, arr = ns["load"](str(d))
    np.testing.assert_allclose(ns["backup"](man, arr, X), u)


def test_it2_blended_backup(tmp_path):
    art = read_artifact(_continuous(tmp_path, kind="it2-lmi"))
    K = art.K[0]
    for th, w0 in ((-0.3, 0.9), (-0.2, 0.9), (0.0, 0.5), (0.1, 0.3), (0.2, 0.1), (1.0, 0.1)):
        x = np.array([[0.1, -0.2, th, 0.3]])
        # m_0 ∝ (lower+upper)/2, normalized; gains 0.5 K and 1.5 K
        expected = (w0 * 0.5 + (1 - w0) * 1.5) * float(K @ x[0])
        np.testing.assert_allclose(art.linear_law(x)[0, 0], expected, rtol=1e-12)
        np.testing.assert_allclose(art.memberships(np.array([th]))[0], [w0, 1 - w0], rtol=1e-12)


def test_it2_arrays_validated(tmp_path):
    arrays, fields = synthetic_discrete()
    fields["backup"]["kind"] = "it2-lmi"
    fields["controller"] = {"premise_index": 2, "gains": "G", "breakpoints": "bp",
                            "lower": "lo", "upper": "up"}
    arrays.update(G=np.zeros((2, 1, 4)), bp=np.array([0.0, -1.0]), lo=np.zeros((2, 2)),
                  up=np.ones((2, 2)))
    with pytest.raises(ArtifactError, match=r"array 'bp': must be 1-d and strictly increasing"):
        write_artifact(tmp_path / "a", arrays, **fields)
    arrays["bp"] = np.array([-1.0, 1.0])
    arrays["lo"] = np.full((2, 2), 2.0)
    with pytest.raises(ArtifactError, match=r"array 'lo': need 0 <= lower <= upper"):
        write_artifact(tmp_path / "a", arrays, **fields)


def test_grid_transform_round_trip_and_doc_reader(tmp_path):
    arrays, fields = synthetic_discrete()
    T = np.linalg.cholesky(arrays["P"]).T
    arrays["grid_transform"] = T
    d = write_artifact(tmp_path / "t", arrays, **fields)
    art = read_artifact(d)
    assert art.manifest.grid.transform is True
    X = np.random.default_rng(5).uniform(-1, 1, (2000, 4)) * [2, 2, 0.2, 2]
    np.testing.assert_array_equal(art.cell_index(X), art.grid.cell_index(X @ T.T))
    assert (art.cell_index(X) != art.grid.cell_index(X)).any()
    text = (REPO / "docs" / "artifact.md").read_text()
    code = re.search(r"<!-- numpy-reader -->\s*```python\n(.*?)```", text, re.S).group(1)
    ns: dict = {}
    exec(compile(code, "docs/artifact.md", "exec"), ns)
    man, arr = ns["load"](str(d))
    np.testing.assert_array_equal(ns["cell"](arr, X), art.cell_index(X))
    np.testing.assert_array_equal(ns["backup"](man, arr, X), art.backup_action(X).action)
    # manifest and arrays must agree on the transform
    fields2 = dict(fields, grid=dict(art.manifest.grid.model_dump(), transform=False))
    with pytest.raises(ArtifactError, match=r"manifest.grid.transform"):
        write_artifact(tmp_path / "t2", arrays, **fields2)
    arrays["grid_transform"] = np.zeros((4, 4))
    with pytest.raises(ArtifactError, match=r"array 'grid_transform': must be a finite invertible"):
        write_artifact(tmp_path / "t3", arrays, **fields)
