"""Plain data that crosses the bus contract, shared by the rig side and the ECU side."""

from __future__ import annotations

from typing import NamedTuple


class Reference(NamedTuple):
    """What the rest of the car asks of the throttle at one instant (ETC_Target + ETC_Limits).

    ``envelope_*`` are the paper's Y_l, Y_h (the range the target stays in during the
    phase); ``bound_*`` are k_c low and k_c high (the angles the throttle must not reach).
    """

    angle_rad: float
    rate_rad_s: float
    accel_rad_s2: float
    envelope_low_rad: float
    envelope_high_rad: float
    bound_low_rad: float
    bound_high_rad: float

    def error_limits(self) -> tuple[float, float]:
        """(k_a1, k_b1) of eq. (7): how far below and above theta* the angle may go."""
        return self.envelope_low_rad - self.bound_low_rad, self.bound_high_rad - self.envelope_high_rad


class Measurement(NamedTuple):
    """What the ECU knows of the throttle at one instant (ETC_Status)."""

    angle_rad: float
    rate_rad_s: float
