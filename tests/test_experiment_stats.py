"""verify.stats on a hand-made table equals direct scipy.stats calls."""

import math

import numpy as np
import pytest
import scipy.stats as st

from shieldkit.synthesis.errors import ConfigError
from shieldkit.verify.stats import compare_groups, final_window, markdown

TABLE = {
    "dqn": [120.0, 340.0, 95.0, 410.0, 220.0, 180.0],
    "ppo": [480.0, 500.0, 470.0, 500.0, 495.0],
    "hybrid": [500.0, 499.0, 500.0, 498.0, 500.0, 500.0, 497.0],
}


def test_equals_scipy_on_a_hand_made_table():
    res = compare_groups(TABLE)
    arrays = [np.array(v) for v in TABLE.values()]
    an, lev, tk = st.f_oneway(*arrays), st.levene(*arrays), st.tukey_hsd(*arrays)
    assert res.groups == ("dqn", "ppo", "hybrid")
    assert res.n == (6, 5, 7)
    assert (res.df_between, res.df_within) == (2, 15)
    assert res.anova_f == pytest.approx(an.statistic, rel=1e-12)
    assert res.anova_p == pytest.approx(an.pvalue, rel=1e-12)
    assert res.levene_w == pytest.approx(lev.statistic, rel=1e-12)
    assert res.levene_p == pytest.approx(lev.pvalue, rel=1e-12)
    ci = tk.confidence_interval()
    assert len(res.tukey) == 3
    for p in res.tukey:
        i, j = res.groups.index(p.a), res.groups.index(p.b)
        assert p.diff == pytest.approx(tk.statistic[i, j])
        assert p.pvalue == pytest.approx(tk.pvalue[i, j])
        assert (p.low, p.high) == (pytest.approx(ci.low[i, j]), pytest.approx(ci.high[i, j]))
    # the means and the sign of the differences are those of the raw table
    assert res.means[0] == pytest.approx(np.mean(TABLE["dqn"]))
    assert res.tukey[0].diff == pytest.approx(np.mean(TABLE["dqn"]) - np.mean(TABLE["ppo"]))


def test_degenerate_tables_are_answered_with_a_note():
    const = compare_groups({"a": [500.0, 500.0], "b": [500.0, 500.0, 500.0]})
    assert math.isnan(const.anova_f) and "constant" in const.note
    assert "not defined" in markdown(const, "eval")
    one = compare_groups({"a": [1.0, 2.0], "empty": []})
    assert one.groups == ("a",) and "fewer than two" in one.note
    with pytest.raises(ConfigError, match="'a'"):
        compare_groups({"a": [1.0, float("nan")], "b": [1.0, 2.0]})


def test_json_and_window():
    d = compare_groups({"a": [1.0, 1.0], "b": [1.0, 1.0]}).to_dict()
    assert d["anova_f"] is None and d["groups"] == ["a", "b"]
    assert final_window(range(120), 50).tolist() == list(range(70, 120))
    assert final_window([1.0, 2.0], 50).tolist() == [1.0, 2.0]
    text = markdown(compare_groups(TABLE), "final 50")
    assert "F(2, 15)" in text and "| dqn | ppo |" in text
