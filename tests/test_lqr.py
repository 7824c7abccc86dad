import numpy as np
import pytest

from shieldkit.synthesis import lqr, plant
from shieldkit.synthesis.errors import ConfigError, InfeasibleError


@pytest.mark.parametrize("q,r", [(lqr.PAPER_Q, lqr.PAPER_R), (lqr.SAMPLED_LOOP_Q, lqr.SAMPLED_LOOP_R)])
def test_lqr_closed_loop_is_hurwitz_and_care_holds(q, r):
    A, B = plant.linearize_upright()
    res = lqr.lqr_design(A, B, q, r)
    assert res.stable
    assert np.all(np.linalg.eigvals(A + B @ res.K).real < 0)
    # CARE residual and K = -R^-1 B^T P, checked independently of python-control
    Q, R = np.diag(q), np.atleast_2d(r)
    resid = A.T @ res.P + res.P @ A - res.P @ B @ np.linalg.solve(R, B.T) @ res.P + Q
    assert np.abs(resid).max() < 1e-6 * max(1.0, np.abs(res.P).max())
    np.testing.assert_allclose(res.K, -np.linalg.solve(R, B.T @ res.P), rtol=1e-6)
    assert np.all(np.linalg.eigvalsh(res.P) > 0)


def test_paper_gain_is_not_the_lqr_gain():
    # DESIGN §14: the paper's K_opt is not LQR for its own weights; python-control gives ~[-10,-21,-179,-50]
    A, B = plant.linearize_upright()
    res = lqr.lqr_design(A, B, lqr.PAPER_Q, lqr.PAPER_R)
    # our sign convention u = K x; pushing +x when theta>0 means K[theta] > 0
    assert res.K[0, 2] > 0
    np.testing.assert_allclose(np.abs(res.K.ravel()), [10, 21, 179, 50], rtol=0.1)


def test_bad_weights_are_refused_with_field_name():
    A, B = plant.linearize_upright()
    with pytest.raises(ConfigError, match="lqr.Q"):
        lqr.lqr_design(A, B, (1, 1, 1), 1.0)
    with pytest.raises(ConfigError, match="lqr.R"):
        lqr.lqr_design(A, B, (1, 1, 1, 1), -1.0)


def test_unstabilizable_pair_gives_infeasible_error():
    A = np.diag([1.0, 2.0])
    B = np.array([[1.0], [0.0]])
    with pytest.raises(InfeasibleError):
        lqr.lqr_design(A, B, (1, 1), 1.0)
