r"""Floating-point terms of the grid certificates: comparison slack, float floor, float32 observations.

The bounds of :mod:`shieldkit.safety.certify` enclose the *real* dynamics over each cell and
parameter sub-box by interval arithmetic (:mod:`shieldkit.safety.intervals`); three float effects
between those enclosures and the running plant are stated here, one constant each (the same
values as the plan certificate's, :mod:`shieldkit.safety.plans`, which imports this package, so
the constants live here and not there):

* ``SLACK`` — relative slack of every final comparison: a next-V bound U and a level c are
  compared as U (1 + SLACK) ≤ c, an increment D as D ≤ −SLACK · V_max, a cell is alive
  (meets V(c)) when V_min (1 − SLACK) ≤ c, and the level cap is shrunk by (1 − SLACK).  The
  quadratic forms and sums behind U, D, V_min, V_max are a few dozen flops on terms of size
  ≤ 10² c, so their relative float error is below ~1e-13; 1e-9 is a stated, generous margin.
* ``FP_FLOOR`` — absolute + relative floor for our own float arithmetic on the centre
  prediction (ŷ = z + τ·(stored increment), the cell centres and half widths): added as
  FP_FLOOR · (1 + |ŷ|) to the prediction error and FP_FLOOR · (1 + |box|) to the cell half
  widths (each float op there errs by ≤ 2⁻⁵³ relative; a handful of them on magnitudes ≤ 10²
  stays below 1e-13).  The env's own float64 step is *not* in this floor: its rounding is
  enclosed rigorously by running error analysis over the whole region
  (:func:`shieldkit.safety.certify.tables.step_rounding_bound`, the force an interval).
* ``F32_REL`` — Gymnasium's CartPole returns the float64 state cast to float32 and the sensor
  noise wrapper casts again: |fl32(fl32(x + n)) − (x + n)| ≤ 2·2⁻²⁴ |x + n| (1 + 2⁻²⁴) ≤
  2⁻²³ (|x| + δ) up to a factor 1 + 2⁻²⁴, which the next ulp of the bound covers.  The
  rounding r = F32_REL · (max |x| over the grid box + δ) (outward) joins the noise δ
  (:func:`observation_rounding`).
"""

from __future__ import annotations

import numpy as np

#: relative slack of every final comparison (module docstring)
SLACK = 1e-9
#: absolute + relative floor of our own float arithmetic on the centre prediction and the cells
FP_FLOOR = 1e-12
#: float32 observations: |fl32(v) − v| ≤ 2⁻²⁴|v|, twice (env cast, then the noise wrapper's)
F32_REL = 2.0**-23


def observation_rounding(xmax, noise) -> np.ndarray:
    """(d,) bound of the float32 rounding of an observation x + n with |x| ≤ ``xmax``, |n| ≤ ``noise``."""
    r = F32_REL * (np.abs(np.asarray(xmax, float)) + np.asarray(noise, float))
    return np.nextafter(r * (1 + 2.0**-23), np.inf)


def up(x):
    """The next float above x (elementwise): turns a float-computed error bound into an upper bound."""
    return np.nextafter(np.asarray(x, float), np.inf)


def interval_mid_rad(lo, hi):
    """Centre and radius with [mid − rad, mid + rad] ⊇ [lo, hi] (the radius rounded outward)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    mid = lo + 0.5 * (hi - lo)
    return mid, up(np.maximum(hi - mid, mid - lo))
