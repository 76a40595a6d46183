"""Is what the throttle reports believable? Pure functions: one status and its sensor frame in, a reason or None out.

The ECU gets the plate angle twice: in ETC_Status (the ETB's own measurement) and as the
two raw position-sensor tracks of ETC_Sensors (TPS1 rising, TPS2 = reference - TPS1,
both through a 12-bit ADC). :func:`check_status` tests, in this order (the first failing
test names the fault, the most specific cause first: an open circuit also makes the tracks
disagree):

1. ``tps_out_of_range``: a track outside [tps_low_v, tps_high_v] (an open circuit reads
   near 0 V, a short to the supply near the reference);
2. ``tps_disagreement``: the tracks' implied angles differ by more than
   ``tps_disagreement_rad`` (the same as |TPS1 + TPS2 - reference| > that angle times the
   track slope: 0.05 rad = 0.127 V by default);
3. ``angle_out_of_range``: the status angle beyond the end stops by more than
   ``angle_margin_rad``;
4. ``angle_tps_mismatch``: the status angle and the tracks' mean angle differ by more
   than ``angle_mismatch_rad``.

Without a sensor frame for this status (``tps`` is None) only test 3 is made: the node
counts the missing frames itself (``sensors_missing``).
"""

from __future__ import annotations

from typing import Literal, NamedTuple, get_args

from controller.params import FailSafeParams, TpsCalibration
from etcs_common.signals import Measurement

#: Why the ECU is in its safe state. Their codes (ETC_ControllerDiag.FailSafe) are the DBC's value table.
Reason = Literal[
    "status_missing",  # no valid ETC_Status for stale_after_periods (rejected, lost, absent; or a silent bus)
    "status_counter_frozen",  # stale_after_periods statuses in a row repeated their alive counter
    "sensors_missing",  # no valid ETC_Sensors with stale_after_periods statuses (once one has come)
    "tps_out_of_range",
    "tps_disagreement",
    "angle_out_of_range",
    "angle_tps_mismatch",
    "no_fresh_target",
    "no_fresh_limits",
    "limits_leave_no_room",  # k_a1 <= 0 or k_b1 <= 0
    "non_finite_output",  # the law produced a value the bus cannot carry
]
REASONS: tuple[Reason, ...] = get_args(Reason)


class TpsVoltages(NamedTuple):
    """The two tracks as ETC_Sensors carries them."""

    tps1_v: float
    tps2_v: float


def track_angles(tps: TpsVoltages, cal: TpsCalibration) -> tuple[float, float]:
    """The plate angle each track implies on its own (rad)."""
    per_volt = (cal.angle_open_rad - cal.angle_closed_rad) / (cal.tps1_open_v - cal.tps1_closed_v)
    angle1 = cal.angle_closed_rad + (tps.tps1_v - cal.tps1_closed_v) * per_volt
    angle2 = cal.angle_closed_rad + (cal.reference_v - tps.tps2_v - cal.tps1_closed_v) * per_volt
    return angle1, angle2


def check_status(measurement: Measurement, tps: TpsVoltages | None, params: FailSafeParams) -> Reason | None:
    """The first implausibility of a status and its sensor frame (see the module docstring), or None."""
    cal = params.sensors
    tps_angle: float | None = None
    if tps is not None:
        if not all(params.tps_low_v <= v <= params.tps_high_v for v in tps):
            return "tps_out_of_range"
        angle1, angle2 = track_angles(tps, cal)
        if abs(angle1 - angle2) > params.tps_disagreement_rad:
            return "tps_disagreement"
        tps_angle = 0.5 * (angle1 + angle2)
    angle = measurement.angle_rad
    if not (cal.angle_closed_rad - params.angle_margin_rad <= angle <= cal.angle_open_rad + params.angle_margin_rad):
        return "angle_out_of_range"
    if tps_angle is not None and abs(angle - tps_angle) > params.angle_mismatch_rad:
        return "angle_tps_mismatch"
    return None
