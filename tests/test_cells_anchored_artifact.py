"""The class-indexed ("anchored") cells safe set in the artifact: round trip through the reader
and the real ShieldFilter, and refusals (δ'' below the noise, a window too narrow, a class that
admits nothing for a state of S)."""

from __future__ import annotations

import numpy as np
import pytest
from test_cells_artifact import NOISE, _base

from shieldkit.safety.artifact import read_artifact, write_artifact
from shieldkit.safety.cell_enclosures import observation_noise
from shieldkit.safety.cells_anchored import (
    AnchoredSet,
    anchor_width,
    anchored_arrays,
    class_shape,
    runtime_delta,
)
from shieldkit.safety.grid import Grid
from shieldkit.safety.shield import ShieldFilter
from shieldkit.synthesis.errors import ArtifactError


def _anchored(zg: Grid, a, b):
    g4 = Grid(np.r_[-1.0, zg.lo], np.r_[1.0, zg.hi], np.r_[1, zg.shape])
    d = runtime_delta(observation_noise(NOISE, g4)[1:])
    face = np.array([True, False, True])  # θ anchored (its window), ẋ and θ̇ face classes
    m = np.where(face, 1, anchor_width(d, zg.spacing))
    nc = int(np.prod(class_shape(zg.shape, m, face)))
    lo = np.tile([-1.5, -2.4], (nc, 1))
    hi = np.tile([0.2, 1.5], (nc, 1))  # the union covers [−1.5, 1.5] ⊇ every fiber ± ε
    return AnchoredSet(zg, a, b, lo, hi, np.zeros(3, np.int64), 1e-6, {}, width=m, delta=d, face=face)


def _write(tmp_path, mutate=None):
    fs0, arrays, fields = _base()
    s = _anchored(fs0.zgrid, fs0.a, fs0.b)
    arr = {k: v for k, v in arrays.items() if not k.startswith("cells_")}
    arr.update(anchored_arrays(s))
    fields = dict(fields, safe_set={"kind": "cells", "fiber_axis": 0, "radius": [0, 0, 0], "fiber_eps": 1e-6})
    if mutate is not None:
        mutate(arr)
    return s, write_artifact(tmp_path / "a", arr, created=None, **fields)


def test_round_trip_and_real_shield(tmp_path):
    s, path = _write(tmp_path)
    art = read_artifact(path)
    assert isinstance(art.cell_set, AnchoredSet)
    rng = np.random.default_rng(0)
    X = rng.uniform([-2.4, -2, -0.2095, -2], [2.4, 2, 0.2095, 2], (4000, 4))
    np.testing.assert_array_equal(art.admissible_mask(X), s.admissible(X))
    np.testing.assert_array_equal(art.in_safe_set(X), s.contains(X))
    inside = s.contains(X)
    assert inside.any() and not inside.all()
    sh = ShieldFilter.from_artifact(art)
    Xm = (X + rng.uniform(-1, 1, X.shape) * NOISE).astype(np.float32).astype(float)
    ex, rec = sh.filter_batch(Xm[inside], rng.integers(0, 2, int(inside.sum())))
    assert not np.isin(rec["reason"], ["outside_certificate", "nan_observation"]).any()


@pytest.mark.parametrize("mutate,match", [
    (lambda a: a.__setitem__("cells_anchor_delta", a["cells_anchor_delta"] * 0.5), "smaller than the noise"),
    (lambda a: a.__setitem__("cells_anchor_width", np.array([1, 1, 1])), "narrower"),
    (lambda a: a.__setitem__("cells_anchor_face", np.array([1, 1, 1])), "face axis"),
    (lambda a: a["cells_admissible_hi"].__setitem__((slice(None), 1), -1.6), "inconsistent cell set"),
    (lambda a: a.__setitem__("cells_admissible_lo", a["cells_admissible_lo"][1:]), "cells_admissible_lo"),
])
def test_refused_when_inconsistent(tmp_path, mutate, match):
    with pytest.raises(ArtifactError, match=match):  # refused on writing (validated) or reading
        read_artifact(_write(tmp_path, mutate)[1])
