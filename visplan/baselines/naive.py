"""The naive attraction field of Fig. 6: ``g = y_g - y`` with the same input bounds.

No FoV, height-band or occlusion reasoning: it shows what the CVF prevents. The yaw error is
wrapped so that it turns the short way; the bound is the CVF's direction-preserving one, so the
two differ only in the field.

Source: the naive attraction field of Fig. 6 in the paper visplan implements, "Real-time Visibility-aware Planning for Micro Aerial Vehicles under Limited Field of View
and Occlusion Constraints"; the
attractive term of a potential field, as in O. Khatib, "Real-Time Obstacle Avoidance for
Manipulators and Mobile Robots", The International Journal of Robotics Research 5(1), 1986.

Demo: ``visplan run assets/scenarios/fig6_fov45.json --planner naive`` (the point leaves the
45 degree field of view: ``fov_h`` violated), or beside the CVF,
``python examples/03_compare.py --scenario fig6_fov45 --planners cvf naive``.
"""

from __future__ import annotations

import numpy as np

from visplan.fields.cvf import bound_scale
from visplan.fields.horizontal import wrap_angle


class NaiveController:
    """``w = k (y_g - y)``, scaled uniformly into the input bounds."""

    def __init__(self, scn, segment):
        self.goal = np.asarray(segment.goal, dtype=float)
        self.gain = float(scn.planner.gain)
        self.bounds = np.asarray(scn.input_bounds, dtype=float)

    def velocity(self, t_s: float, y) -> np.ndarray:
        error = self.goal - np.asarray(y, dtype=float)
        error[3] = wrap_angle(error[3])
        w = self.gain * error
        return w / bound_scale(w, self.bounds)
