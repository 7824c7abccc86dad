"""The numpy evaluation of casadi SX functions (safety/sx_numpy.py): bit-identical to casadi."""

import casadi as ca
import numpy as np
import pytest

from shieldkit.safety.lipschitz import (
    _NUMPY_MIN_POINTS,
    _eval_point_entries,
    _mapped,
    _point_function,
)
from shieldkit.safety.sx_numpy import SXProgram


def _points(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-3, 3, n), rng.choice([-10.0, 10.0], n),
                            rng.uniform(0.08, 0.12, n), rng.uniform(0.4, 0.6, n), rng.uniform(0.9, 1.1, n),
                            rng.uniform(0.9, 1.1, n)])


@pytest.mark.parametrize("n", [1, _NUMPY_MIN_POINTS - 1, _NUMPY_MIN_POINTS, 5000])
def test_point_entries_equal_casadi_bit_for_bit(n):
    V = _points(n, seed=n)
    ref = np.asarray(_mapped("point", 0.02, 9.8, n)(V.T).full(), float).T
    got = _eval_point_entries(0.02, 9.8, V)
    assert got.shape == (n, 14)
    assert np.array_equal(got, ref)


def test_program_equals_casadi_on_every_translated_operation():
    x = ca.SX.sym("x", 3)
    e = ca.vertcat(x[0] + x[1], x[0] - x[2], x[1] * x[2], x[0] / x[2], -x[1], ca.sin(x[0]), ca.cos(x[1]),
                   x[2] ** 2, 2 * x[0], 0.3 * x[1] + 1.7)
    fn = ca.Function("f", [x], [e])
    V = _points(1000)[:, :3]
    ref = np.asarray(fn.map(1000)(V.T).full(), float).T
    assert np.array_equal(SXProgram(fn)(V), ref)


def test_untranslated_operation_refuses():
    x = ca.SX.sym("x", 2)
    with pytest.raises(NotImplementedError):
        SXProgram(ca.Function("f", [x], [ca.exp(x)]))
    with pytest.raises(NotImplementedError):
        SXProgram(ca.Function("g", [x, ca.SX.sym("y")], [x]))


def test_point_function_is_the_translated_one():
    # the hot path's program must not be empty or drop outputs
    prog = SXProgram(_point_function(0.02, 9.8))
    assert prog.n_in == 7 and prog.n_out == 14
    assert sum(1 for ins in prog.prog if ins[0] == "out") == 14
