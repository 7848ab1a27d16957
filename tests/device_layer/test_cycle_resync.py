"""The own-protocol driver keeps the device's cycle numbering through device stalls.

A real-time device on a loaded host can stall for more than the 128 periods the 8-bit
feedback cycle tells apart; when it resumes it does not burst the missed ticks (it
resynchronises its clock), so its cycle falls behind the host's wall clock. The driver
must still number the feedback as the device does, or every command it stamps with that
number is one the device reads as "not yet reached" and discards.

The stall is real: the device's plant (its public ``plant`` parameter, a real
:class:`~sim_backend.plant.Plant` inside) blocks the device thread for the chosen number
of periods. The referee is the device's own cycle counter and its command counters, which
share no code with the driver's cycle reference.
"""

from __future__ import annotations

import random
import time
import uuid

from drivers import open_device
from drivers.can_driver import CanLink
from drivers.protocol import CONTROLLER_IDS
from sim_backend.device import SimulatedServoController
from sim_backend.plant import Plant
from stsi_physics.profiles import load_system

#: seeded randomized stall matrix: stall lengths over the range that breaks a wall-clock
#: extrapolation (> 128 periods) up to well past one 8-bit wrap
SEEDS = range(20)
STALL_PERIODS = (130, 700)
RATE = 1000.0
#: loop cycles run after the last stall began (the stall itself included)
AFTER = 1200


class StallingPlant:
    """A real plant whose ``step`` blocks the calling (device) thread once per scheduled
    step number, for the given number of periods."""

    def __init__(self, plant: Plant, stalls: dict[int, float]):
        self._plant = plant
        self._stalls = dict(stalls)
        self._steps = 0
        self.supply_pressure = plant.supply_pressure

    def step(self, u: float):
        self._steps += 1
        pause = self._stalls.pop(self._steps, None)
        if pause is not None:
            time.sleep(pause)
        return self._plant.step(u)

    def measure(self):
        return self._plant.measure()

    def reset(self):
        self._steps = 0  # the device's warm-up step (before the reset) is not a tick
        return self._plant.reset()

    @property
    def pending(self) -> int:
        """Stalls not yet done."""
        return len(self._stalls)


def _trial(seed: int) -> tuple[bool, str]:
    rng = random.Random(seed)
    params = load_system("nbut", "nbut-sdof")
    period = 1.0 / RATE
    # stalls scheduled by the device's own tick count, after the loop has started
    first = rng.randint(150, 250)
    lengths = [rng.randint(*STALL_PERIODS) for _ in range(2)]
    stalls = {first: lengths[0] * period, first + rng.randint(150, 250): lengths[1] * period}
    plant = StallingPlant(Plant(params, control_period=period), stalls)
    channel = f"resync-{uuid.uuid4().hex[:8]}"
    link = CanLink("virtual", channel, receive=CONTROLLER_IDS)
    sim = SimulatedServoController(
        link, params, clock="realtime", rate=RATE, watchdog_periods=100_000, plant=plant
    ).start()
    try:
        with open_device(f"can:virtual:{channel}") as dev:
            dev.arm()
            fb = dev.recv_feedback()
            deadline = time.monotonic() + 10.0
            after = None  # device commands counted when the last stall began
            cycles_after = 0
            # close the loop (zero command) through both stalls, then AFTER more cycles
            while time.monotonic() < deadline and cycles_after < AFTER:
                dev.send_command(fb.cycle, 0.0)
                fb = dev.recv_feedback(fb.cycle + 1)
                if after is None and not plant.pending:
                    after = sim.stats.commands
                cycles_after += after is not None
            cycle_seen, device_cycle = fb.cycle, sim.cycle
            st = sim.stats
            taken = st.commands - (after or 0)
            dev.disarm()
    finally:
        sim.close()
    what = (
        f"seed {seed}: stalls {lengths} periods; driver numbers feedback {cycle_seen}, "
        f"device at {device_cycle}; device took {taken} of {cycles_after} commands after "
        f"the last stall began, {st.commands_future} future, {st.commands_late} late in all"
    )
    # the driver numbers the feedback as the device does (the newest feedback it read is
    # behind the device, never ahead, and by less than the 8-bit window), the device
    # read no command as "not yet reached" and took most of them after the last stall
    # (a soft real-time loop misses some: those are "late", not "future")
    ok = (
        0 <= device_cycle - cycle_seen < 128
        and st.commands_future == 0
        and taken >= (AFTER - max(lengths)) // 2
    )
    return ok, what


def test_feedback_cycle_follows_a_device_that_stalled_past_the_8_bit_window():
    results = [_trial(seed) for seed in SEEDS]
    failed = [what for ok, what in results if not ok]
    assert not failed, f"{len(failed)}/{len(results)} trials failed:\n" + "\n".join(failed)
