"""Interval type-2 Takagi-Sugeno models: the names of their modules, in one place.

* :mod:`shieldkit.synthesis.ts_base` -- the model type (A_i, B_i, grade bounds) and its residual;
* :mod:`shieldkit.synthesis.ts_controller` -- piecewise-linear controller memberships and the blended law;
* :mod:`shieldkit.synthesis.ts_cartpole` -- the cart-pole producer and its default controller;
* :mod:`shieldkit.synthesis.ts_textbook` -- the 2-state textbook example;
* :mod:`shieldkit.synthesis.sub_fou` -- sub-FOU bounds on the closed-loop grades.

Kept so that ``from shieldkit.synthesis.ts_model import ...`` goes on working.
"""

from .sub_fou import SubFOUBounds, sub_fou_bounds
from .ts_base import GradeFn, IT2TSModel, model_residual
from .ts_cartpole import _cartpole_terms, cartpole_ts_model, default_cartpole_controller
from .ts_controller import PiecewiseLinearMF
from .ts_textbook import textbook_controller, textbook_model

__all__ = ["GradeFn", "IT2TSModel", "PiecewiseLinearMF", "SubFOUBounds", "_cartpole_terms", "cartpole_ts_model",
           "default_cartpole_controller", "model_residual", "sub_fou_bounds", "textbook_controller",
           "textbook_model"]
