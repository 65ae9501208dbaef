"""The gripper's stop rule (hardware.stop_detector): on a noisy current ramp it stops closer to
the threshold, with less scatter and less dependence on the ramp rate, than the first sample
over the threshold; it needs a full window, ignores a lone glitch over the threshold and refuses bad samples."""

import numpy as np
import pytest

from hardware.stop_detector import WINDOW_SAMPLES, StopDetector

THRESHOLD_MA, NOISE_MA, PERIOD_S = 400.0, 6.0, 0.02  # the twin's per-sample noise and 50 Hz poll


def _stops(rule, ramp_ma_per_sample, n=1500, seed=0):
    """True (noise-free) current minus the threshold at the sample where ``rule`` stops."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        mean = THRESHOLD_MA - 80.0 - rng.uniform(0, ramp_ma_per_sample)  # random phase of the samples
        fire = rule()
        k = 0
        while True:
            k += 1
            mean += ramp_ma_per_sample
            if fire(k * PERIOD_S, mean + rng.normal(0, NOISE_MA)):
                break
        out.append(mean - THRESHOLD_MA)
    return np.array(out)


def _first_sample():
    return lambda t, i: i >= THRESHOLD_MA


def _detector():
    return StopDetector(THRESHOLD_MA).update


def test_a_slow_noisy_ramp_stops_with_less_bias_and_scatter_than_the_first_sample_rule():
    # 1.5 mA per sample with 6 mA noise: a soft cube at the probe's closing speed
    single, windowed = _stops(_first_sample, 1.5), _stops(_detector, 1.5)
    assert single.mean() < -3.0  # the old rule stops early: the noise decides
    assert abs(windowed.mean()) < 0.3 * abs(single.mean())
    assert windowed.std() < 0.9 * single.std()


@pytest.mark.parametrize("ramp", [3.0, 6.0])  # a firm cube; the padded load cell
def test_faster_ramps_scatter_less_too(ramp):
    # (at fast ramps both rules overshoot by the sampling itself, up to one ramp step, so the
    # bias is compared through the ramp dependence below)
    single, windowed = _stops(_first_sample, ramp), _stops(_detector, ramp)
    assert windowed.std() < 0.9 * single.std() and windowed.std() < NOISE_MA


def test_the_stop_depends_less_on_the_ramp_rate_so_calibration_and_probing_agree():
    """The force is calibrated on a padded load cell (fast ramp) and used on cubes (slow ramp):
    what matters is how much the stop moves between the two."""
    spread = {}
    for name, rule in (("single", _first_sample), ("windowed", _detector)):
        biases = [_stops(rule, r, n=1000, seed=1).mean() for r in (1.5, 6.0)]
        spread[name] = abs(biases[1] - biases[0])
    assert spread["windowed"] < 0.75 * spread["single"]


def test_it_needs_a_full_window_and_ignores_a_lone_glitch():
    det = StopDetector(400.0)
    for k in range(WINDOW_SAMPLES - 1):
        assert not det.update(k * PERIOD_S, 900.0)  # window not yet full
    assert det.update(WINDOW_SAMPLES * PERIOD_S, 900.0)
    det = StopDetector(400.0)
    samples = [300.0] * 25
    samples[12] = 450.0  # one corrupt read over the threshold: the old rule stopped on it
    assert not any(det.update(k * PERIOD_S, i) for k, i in enumerate(samples))
    assert det.level_ma == pytest.approx(300.0)


def test_it_stays_fired_and_refuses_bad_input():
    det = StopDetector(400.0, window=3)
    assert [det.update(t, i) for t, i in ((0, 390), (1, 400), (2, 410), (3, 0))] == [False, False, True, True]
    with pytest.raises(ValueError, match="positive current"):
        StopDetector(0.0)
    with pytest.raises(ValueError, match="at least 3"):
        StopDetector(400.0, window=2)
    with pytest.raises(ValueError, match="not finite"):
        StopDetector(400.0).update(0.0, float("nan"))
    det = StopDetector(400.0)
    det.update(1.0, 300.0)
    with pytest.raises(ValueError, match="must not go back"):
        det.update(0.5, 300.0)
