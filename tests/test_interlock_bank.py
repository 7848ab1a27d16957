"""The interlock bank's per-cycle path against a referee written here: a plain loop over
the declared checks (peak, bound, latch, first trip in tier order) and the stroke signal
from :meth:`stsi_hil.run.program.Brake.distance` itself, over seeded random signal
sequences that cross every bound, latch and unlatch the indications and trip in turn.
The bank's own path is straight-line code generated per bank; this referee shares none
of it."""

import math

import numpy as np

from stsi_hil.run.interlocks import SIGNALS, Check, InterlockBank, Tier, default_checks
from stsi_hil.run.program import Brake
from stsi_hil.safety import Limits
from stsi_physics.profiles import load_system


class Referee:
    """The checks as the loop that evaluated them one row at a time."""

    def __init__(self, checks):
        self.checks = list(checks)
        self.order = sorted(range(len(checks)), key=lambda i: -checks[i].tier)
        self.peak = [0.0] * len(checks)
        self.latched = [False] * len(checks)
        self.indicated = []

    def evaluate(self, value):
        ix = {name: j for j, name in enumerate(SIGNALS)}
        for i in self.order:
            c = self.checks[i]
            if c.tier == Tier.INDICATE:
                continue
            v = value[ix[c.signal]]
            self.peak[i] = max(self.peak[i], v)
            if v > c.bound:
                return i
        for i in self.order:
            c = self.checks[i]
            if c.tier != Tier.INDICATE:
                continue
            v = value[ix[c.signal]]
            self.peak[i] = max(self.peak[i], v)
            if v > c.bound and not self.latched[i]:
                self.latched[i] = True
                self.indicated.append(i)
            elif not v > c.bound:  # not above: a NaN or -inf value unlatches too
                self.latched[i] = False
        return -1


def _checks(rng):
    """Up to 12 checks on random signals, bounds and tiers (two on the same signal too)."""
    n = int(rng.integers(3, 13))
    out = []
    for k in range(n):
        sig = SIGNALS[int(rng.integers(0, 6))] if k else "velocity"
        out.append(Check(f"c{k}", sig, float(rng.uniform(0.0, 1.0)), Tier(int(rng.integers(0, 4)))))
    return out


def test_evaluate_matches_a_plain_loop_over_the_checks_seeded():
    rng = np.random.default_rng(15)
    cases = mismatches = 0
    for _ in range(300):
        checks = _checks(rng)
        bank = InterlockBank(checks, 1e-3, brake_acceleration=10.0)
        ref = Referee(checks)
        for _ in range(60):
            cases += 1
            for j in range(6):
                # mostly below the bounds, sometimes above, sometimes a repeat, NaN or -inf
                u = rng.random()
                bank.value[j] = (
                    math.nan
                    if u < 0.02
                    else -math.inf
                    if u < 0.03
                    else bank.value[j]
                    if u < 0.3
                    else rng.uniform(0, 1.2)
                )
            got = bank.evaluate()
            want = ref.evaluate(bank.value)
            same = got == want and bank.peak == ref.peak and bank.indicated == ref.indicated
            mismatches += not same
    print(f"{mismatches} of {cases} evaluations differ from the referee")
    assert mismatches == 0


def test_stroke_signal_is_position_plus_the_brakes_distance_bitwise():
    p = load_system("nbut", "nbut-sdof")
    limits = Limits.for_table(p)
    rng = np.random.default_rng(16)
    fs = 1000.0
    acc, shortest, margin = 4.1, 0.063, 0.02
    bank = InterlockBank(
        default_checks(limits, period=1 / fs),
        1 / fs,
        brake_acceleration=acc,
        brake_shortest=shortest,
        brake_margin=margin,
    )
    x_prev = 0.0
    for k in range(2000):
        x = float(rng.uniform(-0.1, 0.1)) if k % 7 else x_prev  # v = 0 too
        a = float(rng.normal(0.0, 5.0)) if k % 5 else 0.0
        bank.measure(0.0, x, a, False, True)
        v = (x - x_prev) * fs if k else 0.0
        x_prev = x
        d = Brake.distance(v, a if a * v > 0.0 else 0.0, acc, shortest) + margin * abs(v)
        want = max(abs(x), abs(x + d if v > 0.0 else x - d))
        assert bank.signal("stroke") == want, (k, x, v, a)
        assert bank.signal("velocity") == abs(v)
