"""Interval type-2 (IT2) fuzzy logic: the names of its three modules, in one place.

* :mod:`shieldkit.synthesis.fuzzy_sets` -- type-1 piecewise-linear MFs and IT2 sets from input uncertainty;
* :mod:`shieldkit.synthesis.type_reduction` -- the exact KM/EKM interval, Nie-Tan and the sampled output;
* :mod:`shieldkit.synthesis.fuzzy_rulebase` -- the compiled rule base (firing intervals, batched inference).

Kept so that ``from shieldkit.synthesis.fuzzy import ...`` goes on working.
"""

from shieldkit.synthesis.fuzzy_rulebase import IT2RuleBase
from shieldkit.synthesis.fuzzy_sets import (
    IT2Set,
    MembershipFunction,
    ShoulderLeft,
    ShoulderRight,
    Tri,
)
from shieldkit.synthesis.type_reduction import (
    TypeReduction,
    exact_interval,
    nie_tan,
    sampled_offsets,
    sampled_output,
    weighted_average,
)

__all__ = [
    "MembershipFunction",
    "Tri",
    "ShoulderLeft",
    "ShoulderRight",
    "IT2Set",
    "exact_interval",
    "nie_tan",
    "weighted_average",
    "sampled_offsets",
    "sampled_output",
    "IT2RuleBase",
    "TypeReduction",
]
