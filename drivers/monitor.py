"""Plausibility monitor of the feedback stream, independent of the device's own checks and
of the protocol that carried the feedback (every backend feeds it :class:`Feedback`)."""

from __future__ import annotations

import collections
import math

from drivers.reports import DeviceState, Feedback

__all__ = ["FeedbackMonitor"]


class FeedbackMonitor:
    """Plausibility checks of the feedback stream, independent of the device's own checks.

    * spike: the second difference of displacement, (x[k] − 2x[k−1] + x[k−2])/T², must
      agree with the measured acceleration a[k−1]. The residual is pure sensor noise
      (displacement noise amplified by 1/T²) plus any spike; it is flagged when it exceeds
      ``spike_threshold`` and ``spike_sigma`` times its running rms, so a noisy
      displacement transducer does not raise false alarms;
    * stuck: displacement bit-identical for ``stuck_cycles`` cycles in a row while the
      device is armed and the spool is open by at least ``moving_spool``.

    Parameters
    ----------
    spike_threshold : float
        Smallest residual taken as a spike (m/s²). 0 disables the spike check.
    spike_sigma : float
        Residual rms multiple taken as a spike.
    stuck_cycles : int
        0 disables the stuck check.
    moving_spool : float
        Fraction of full opening above which the table must move.
    resolution : float, optional
        Displacement quantization of the wire (m): the floor of the spike threshold. The
        device sets it from its own scaling when None.
    """

    def __init__(
        self,
        *,
        spike_threshold: float = 50.0,
        spike_sigma: float = 10.0,
        stuck_cycles: int = 50,
        moving_spool: float = 5e-3,
        resolution: float | None = None,
    ):
        self.spike_threshold = float(spike_threshold)
        self.spike_sigma = float(spike_sigma)
        self.stuck_cycles = int(stuck_cycles)
        self.moving_spool = float(moving_spool)
        self.resolution = resolution
        self._noise_power = -1.0  # running mean square of the residual; < 0: not started
        self.reset()

    def reset(self) -> None:
        """Forget the sample history (after a gap or on arming); keeps the noise estimate."""
        self._hist: collections.deque[Feedback] = collections.deque(maxlen=3)
        self._in_spike = False
        self._same = 0
        self._stuck_reported = False

    @property
    def residual_rms(self) -> float:
        """Running rms of the displacement–acceleration residual (m/s²)."""
        return math.sqrt(max(self._noise_power, 0.0))

    def check(self, fb: Feedback, period: float) -> list[tuple[str, str]]:
        """Feed the next feedback; returns new events as ``(code, message)``."""
        hist = self._hist
        if hist and fb.cycle != hist[-1].cycle + 1:
            self.reset()
            hist = self._hist
        hist.append(fb)
        events: list[tuple[str, str]] = []
        if self.spike_threshold > 0 and len(hist) == 3 and period > 0:
            h0, h1, h2 = hist
            x0, x1, x2 = h0.table_displacement, h1.table_displacement, h2.table_displacement
            t2 = period * period
            d2 = (x2 - 2.0 * x1 + x0) / t2
            residual = d2 - hist[1].table_acceleration
            q = self.resolution or 0.0
            if self._noise_power < 0:
                # start from the wire's own quantization of the second difference
                self._noise_power = (q / t2) ** 2
            limit = max(
                self.spike_threshold + 2.0 * q / t2,
                self.spike_sigma * math.sqrt(self._noise_power),
            )
            if abs(residual) > limit:
                if not self._in_spike:
                    events.append(
                        (
                            "IMPLAUSIBLE_FEEDBACK",
                            f"cycle {hist[1].cycle}: displacement implies {d2:.4g} m/s², "
                            f"accelerometer says {hist[1].table_acceleration:.4g} m/s²",
                        )
                    )
                self._in_spike = True
            else:
                self._in_spike = False
                self._noise_power += 0.01 * (residual * residual - self._noise_power)
        if self.stuck_cycles > 0 and len(hist) >= 2:
            if fb.table_displacement != hist[-2].table_displacement:
                self._same = 0
                self._stuck_reported = False
            elif fb.state == DeviceState.ARMED and abs(fb.spool) >= self.moving_spool:
                # an open valve must move the table; a closed one explains a still table
                self._same += 1
                if self._same >= self.stuck_cycles and not self._stuck_reported:
                    self._stuck_reported = True
                    events.append(
                        (
                            "STUCK_SENSOR",
                            f"cycle {fb.cycle}: displacement frozen at "
                            f"{fb.table_displacement:.7g} m for {self._same} open-valve "
                            f"cycles (spool {fb.spool:.4g})",
                        )
                    )
        return events
