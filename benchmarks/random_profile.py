"""The seeded random-vibration test profile that the fault matrix
(``benchmarks/fault_matrix.py``) and the sensor-fault tests (``tests/test_sensor_faults.py``)
both draw: one generator, so that both judge the same range of profiles."""

from __future__ import annotations

import numpy as np

__all__ = ["random_profile_toml"]


def random_profile_toml(rng: np.random.Generator, duration: float) -> str:
    """A ``random`` test profile drawn over the range both matrices cover.

    Parameters
    ----------
    rng : numpy.random.Generator
        Draws, in this order: the lower band edge (0.5–5 Hz), the upper one (twice the
        lower to 40 Hz), the rms (0.5–2 mm) and the signal's seed (1–9,999).
    duration : float
        s.

    Returns
    -------
    str
        The profile's TOML text (0.5 s ramp-in).
    """
    f_lo = float(rng.uniform(0.5, 5.0))
    f_hi = float(rng.uniform(2 * f_lo, 40.0))
    rms = float(rng.uniform(0.5, 2.0))
    seed = int(rng.integers(1, 10_000))
    return f"""
[test]
kind = "random"
[signal]
f_low = {{ value = {f_lo}, unit = "Hz" }}
f_high = {{ value = {f_hi}, unit = "Hz" }}
rms = {{ value = {rms}, unit = "mm" }}
duration = {{ value = {duration}, unit = "s" }}
seed = {seed}
ramp_in = {{ value = 0.5, unit = "s" }}
"""
