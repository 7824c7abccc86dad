"""The "cells" safe set in the artifact: round trip, numpy-only reading, refusals of inconsistent
cell sets, and old artifacts (no safe_set) still read with the same digest."""

from __future__ import annotations

import json

import numpy as np
import pytest

from shieldkit.safety.artifact import read_artifact, write_artifact
from shieldkit.safety.cells_fibered import FiberSet, fiber_arrays
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ArtifactError
from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
from shieldkit.synthesis.plant import NOMINAL, linearize_upright

NOISE = np.array([0.0, 0.0, 0.01, 0.01])


def _base(zshape=(4, 6, 5)):
    """A small discrete artifact whose safe set is a hand-made, consistent fibered cell set:
    fibers [−1, 1] on the inner z cells, admitted x̂ ranges wide enough for every neighbour."""
    A, B = linearize_upright()
    lq = lqr_design(A, B, SAMPLED_LOOP_Q, SAMPLED_LOOP_R)
    g4 = Grid([-2.4, -2.0, -0.2095, -2.0], [2.4, 2.0, 0.2095, 2.0], [2, 2, 2, 2])
    zg = Grid([-2.0, -0.2095, -2.0], [2.0, 0.2095, 2.0], zshape)
    Z = zg.n_cells
    idx = zg.unravel(np.arange(Z))
    inner = np.all((idx >= 1) & (idx < np.array(zshape) - 1), axis=1)
    a = np.where(inner, -1.0, np.inf)
    b = np.where(inner, 1.0, -np.inf)
    adm_lo = np.tile([-1.5, -2.4], (Z, 1))
    adm_hi = np.tile([0.2, 1.5], (Z, 1))  # the union covers [−1.5, 1.5] ⊇ every fiber ± ε
    fs = FiberSet(zg, a, b, adm_lo, adm_hi, np.array([1, 1, 1]), 1e-6)
    arrays = {"P": lq.P, "K": lq.K, **g4.to_arrays(), "noise_bound": NOISE,
              "cell_backup": np.full(16, -1, np.int8), "cell_admissible": np.zeros(16, np.uint8),
              **fiber_arrays(fs)}
    fields = dict(
        plant={"name": "cartpole", "parameters": NOMINAL.as_dict()},
        uncertainty={"masspole": (0.08, 0.12)},
        backup={"kind": "table", "table": "cell_backup", "action_map": {"0": -10.0, "1": 10.0}},
        action_space={"kind": "discrete", "n": 2}, c_n=1.0, c_0=0.0,
        safe_set={"kind": "cells", "fiber_axis": 0, "radius": [1, 1, 1], "fiber_eps": 1e-6},
        solver={"name": "test", "status": "n/a"},
    )
    return fs, arrays, fields


def test_round_trip_membership_and_admissible(tmp_path):
    fs, arrays, fields = _base()
    art = read_artifact(write_artifact(tmp_path / "a", arrays, created=None, **fields))
    rng = np.random.default_rng(0)
    X = rng.uniform([-2.4, -2, -0.2095, -2], [2.4, 2, 0.2095, 2], (5000, 4))
    np.testing.assert_array_equal(art.in_safe_set(X), fs.contains(X))
    np.testing.assert_array_equal(art.admissible_mask(X), fs.admissible(X))
    inside = art.in_safe_set(X)
    assert inside.any() and not inside.all()
    assert art.admissible_mask(X)[inside].any(axis=1).all()
    assert not art.in_safe_set(np.array([[np.nan, 0, 0, 0]]))[0]
    assert not art.admissible_mask(np.array([[0.0, 0, np.nan, 0]])).any()


def test_numpy_only_reader(tmp_path):
    """What docs/artifact.md says a numpy-only reader does, checked against Artifact."""
    fs, arrays, fields = _base()
    d = write_artifact(tmp_path / "a", arrays, created=None, **fields)
    man = json.load(open(d / "manifest.json"))
    with np.load(d / "arrays.npz", allow_pickle=False) as z:
        arr = {k: z[k] for k in z.files}
    assert man["safe_set"]["kind"] == "cells"
    X = np.random.default_rng(1).uniform([-2.4, -2, -0.2095, -2], [2.4, 2, 0.2095, 2], (2000, 4))
    lo, hi, shape = arr["cells_grid_lo"], arr["cells_grid_hi"], arr["cells_grid_shape"]
    rel = (X[:, 1:] - lo) / (hi - lo)
    on = ((rel >= 0) & (rel <= 1)).all(1)
    c = np.ravel_multi_index(tuple(np.clip(np.floor(rel * shape).astype(int), 0, shape - 1).T), tuple(shape))
    inside = on & (arr["cells_fiber_lo"][c] <= X[:, 0]) & (X[:, 0] <= arr["cells_fiber_hi"][c])
    adm = on[:, None] & (arr["cells_admissible_lo"][c] <= X[:, :1]) & (X[:, :1] <= arr["cells_admissible_hi"][c])
    art = read_artifact(d)
    np.testing.assert_array_equal(inside, art.in_safe_set(X))
    np.testing.assert_array_equal(adm, art.admissible_mask(X))


@pytest.mark.parametrize("change, match", [
    (lambda a, f: a.__setitem__("cells_admissible_hi", np.where(np.arange(a["cells_admissible_hi"].size)
                                                                .reshape(-1, 2) == 61, 0.9, a["cells_admissible_hi"])),
     "inconsistent cell set"),
    (lambda a, f: a.__setitem__("cells_fiber_hi", np.where(np.isfinite(a["cells_fiber_hi"]), 3.0, -np.inf)),
     "leaves the limits"),
    (lambda a, f: f["safe_set"].__setitem__("radius", [1, 0, 1]), "smaller than the noise needs"),
    (lambda a, f: a.pop("cells_fiber_lo"), "cells_fiber_lo"),
    (lambda a, f: a.__setitem__("cells_admissible_lo", a["cells_admissible_lo"][:, :1].copy()), "expected float"),
    (lambda a, f: a.__setitem__("cells_fiber_lo", np.where(np.isfinite(a["cells_fiber_lo"]), np.nan, np.inf)), "NaN"),
])
def test_inconsistent_cell_sets_refused(tmp_path, change, match):
    _, arrays, fields = _base()
    change(arrays, fields)
    with pytest.raises(ArtifactError, match=match):
        write_artifact(tmp_path / "a", arrays, created=None, **fields)


def test_tampered_cells_refused_on_read(tmp_path):
    _, arrays, fields = _base()
    d = write_artifact(tmp_path / "a", arrays, created=None, **fields)
    man = json.loads((d / "manifest.json").read_text())
    man["safe_set"]["fiber_eps"] = 2e-6  # an edited number: the digest no longer matches
    (d / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ArtifactError, match="integrity"):
        read_artifact(d)


def test_without_safe_set_the_digest_is_unchanged(tmp_path):
    """Artifacts written before the field existed carry no safe_set and still verify."""
    _, arrays, fields = _base()
    for k in [k for k in arrays if k.startswith("cells_")]:
        arrays.pop(k)
    fields.pop("safe_set")
    d = write_artifact(tmp_path / "a", arrays, created=None, **fields)
    man = json.loads((d / "manifest.json").read_text())
    assert man.get("safe_set") is None
    art = read_artifact(d)
    assert art.cell_set is None


def test_plan_choices_round_trip_and_refusals(tmp_path):
    fs, arrays, fields = _base()
    Z = fs.a.size
    fs3 = FiberSet(fs.zgrid, fs.a, fs.b, np.c_[fs.adm_lo, np.full(Z, -0.5)], np.c_[fs.adm_hi, np.full(Z, 0.5)],
                   fs.radius, fs.x_eps)
    plans = np.array([[0, -1], [1, -1], [0, 1]], np.int8)
    arrays.update(fiber_arrays(fs3, plans))
    art = read_artifact(write_artifact(tmp_path / "a", arrays, created=None, **fields))
    assert art.admissible_mask(np.array([[0.0, 0.0, 0.0, 0.0]])).shape == (1, 3)
    for bad in (np.array([[0, -1], [2, -1]], np.int8), np.array([[-1, 0]], np.int8)):
        arrays["cells_plans"] = bad
        arrays["cells_admissible_lo"] = np.zeros((Z, len(bad)))
        arrays["cells_admissible_hi"] = np.zeros((Z, len(bad)))
        with pytest.raises(ArtifactError, match="cells_plans"):
            write_artifact(tmp_path / "b", arrays, created=None, **fields)


def test_write_cell_artifact_keeps_the_base_and_adds_the_set(tmp_path):
    from shieldkit.safety.cells_stage import CellCertificate, write_cell_artifact

    fs, arrays, fields = _base()
    for k in [k for k in arrays if k.startswith("cells_")]:
        arrays.pop(k)
    fields.pop("safe_set")
    base = write_artifact(tmp_path / "base", arrays, created=None, **fields)
    cert = CellCertificate(fs, np.array([[0], [1]], np.int8), {"noise": NOISE.tolist(), "volume_fraction_R": 0.1})
    art = read_artifact(write_cell_artifact(cert, base, tmp_path / "cells"))
    assert art.manifest.safe_set.kind == "cells" and "cells_plans" not in art.arrays
    np.testing.assert_array_equal(art.arrays["P"], read_artifact(base).arrays["P"])
    np.testing.assert_array_equal(art.cell_set.b, fs.b)
    assert art.manifest.safe_set.certificate["volume_fraction_R"] == 0.1
