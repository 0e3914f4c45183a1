"""The naive attraction field of Fig. 6: ``g = y_g - y`` with the same input bounds.

No FoV, height-band or occlusion reasoning: it shows what the CVF prevents. The yaw error is
wrapped so that it turns the short way; the bound is the CVF's direction-preserving one, so the
two differ only in the field.
"""

from __future__ import annotations

import numpy as np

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
        return w / max(1.0, float(np.max(np.abs(w) / self.bounds)))
