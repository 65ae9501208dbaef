"""When the gripper stops squeezing: the servo current against the force calibration's threshold,
judged on a short window of samples rather than one.

The m750's gripper has no force sensor; the stop comes from its servo current, which is noisy
from sample to sample (a few mA on a ~400 mA threshold: PWM ripple and the current sensor's
quantisation, uncorrelated between polls). Three rules were weighed:

- **the first sample over the threshold** (the old rule): the stop is decided by the noise.
  While the current ramps slowly through the threshold, many samples lie within one noise
  standard deviation of it, and the first upward excursion stops the squeeze early. How early
  depends on the ramp rate, i.e. on the object's stiffness: a soft cube (slow ramp) stops
  further below the threshold than the stiffer load cell the force was calibrated on, so
  calibration and probing disagree exactly where the depths are largest.
- **k consecutive samples over**, or **the mean of the last k**: both average the noise but
  lag the ramp, by about k - 1 and (k - 1) / 2 samples. The lag is a force overshoot
  proportional to the ramp rate, again different on the load cell and on a cube.
- **the end point of a straight line fitted to the last k samples** (a causal first-order
  Savitzky-Golay filter; chosen): over a window of a few hundred ms the current ramps
  linearly (the squeeze is driven at a constant command rate and F(s) is nearly linear,
  ``sim.grasp``), so the fitted line's value at the newest sample is unbiased on the ramp (no
  lag) while its noise is that of the whole window: the standard deviation of a straight-line
  fit's end point over k samples is sigma * sqrt((4k - 2) / (k (k + 1))), 0.65 sigma at k = 8.
  The line is fitted against the samples' own timestamps, so irregular polls (serial latency at
  the real bench) are weighted correctly.

``WINDOW_SAMPLES = 8``: 160 ms at the 50 Hz poll. Long enough to cut the noise by a third; short
enough that the ramp is straight within it (from contact to F_MAX takes seconds at the probe's
closing speed), and it reacts to a single glitched sample (a corrupt read) with only
(4k - 2) / (k (k + 1)) = 0.42 of its size: a lone sample must overshoot the threshold by 2.4
times the current's margin below it to stop a squeeze (the old rule stopped on any). No stop is possible before the window is full (8 polls), which at
closing speed is far less travel than the jaws' approach gap.

The rule is one implementation shared by the real driver (``hardware.myarm``), the twin
(``hardware.twin``) and, through them, the force calibration, which records ``RULE`` in its file
so a probe refuses a calibration made with another rule (``gripper_calibration``). The minimum
gap and the timeout stay separate stops in the drivers.

Written by hand (15 lines of numpy) because the rule must run incrementally inside the drivers'
poll loops; ``scipy.signal.savgol_filter`` works on a finished array.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

WINDOW_SAMPLES = 8
RULE = {"kind": "line_fit_end", "window_samples": WINDOW_SAMPLES}


class StopDetector:
    """Feed every current sample of one close with ``update``; it returns True (and stays True)
    once the straight line through the last ``window`` samples reaches ``threshold_ma`` at the
    newest one."""

    def __init__(self, threshold_ma: float, window: int = WINDOW_SAMPLES):
        if not (math.isfinite(threshold_ma) and threshold_ma > 0):
            raise ValueError(f"stop threshold must be a positive current in mA, got {threshold_ma!r}")
        if int(window) != window or window < 3:
            raise ValueError(f"stop window must be an integer of at least 3 samples, got {window!r}")
        self.threshold_ma = float(threshold_ma)
        self.window = int(window)
        self._t: deque[float] = deque(maxlen=self.window)
        self._i: deque[float] = deque(maxlen=self.window)
        self.level_ma = math.nan  # the fitted current at the newest sample (NaN until the window fills)
        self.fired = False

    def update(self, t_s: float, current_ma: float) -> bool:
        if not (math.isfinite(t_s) and math.isfinite(current_ma)):
            raise ValueError(f"stop detector: sample ({t_s!r} s, {current_ma!r} mA) is not finite")
        if self._t and t_s < self._t[-1]:
            raise ValueError(f"stop detector: sample times must not go back ({t_s} s after {self._t[-1]} s)")
        self._t.append(float(t_s))
        self._i.append(float(current_ma))
        if len(self._t) == self.window and not self.fired:
            # least-squares line in closed form (np.polyfit's SVD costs 10x more, on every poll)
            t = np.asarray(self._t) - self._t[-1]  # the end point is the line at t = 0
            i = np.asarray(self._i)
            dt = t - t.mean()
            sxx = float(dt @ dt)
            slope = float(dt @ (i - i.mean())) / sxx if sxx > 0 else 0.0  # 0: reads within the clock's resolution
            self.level_ma = float(i.mean() - slope * t.mean())
            self.fired = self.level_ma >= self.threshold_ma
        return self.fired
