"""The realism switches the paper leaves out, and the position sensors.

The physical parameters (paper Table 2) are :class:`etcs_common.throttle.PlantParams`:
the controller keeps its own nominal copy of them, so they live outside this package.
Every value is a field of a frozen dataclass with its unit in the name; YAML overrides go
through :func:`etcs_common.config.build`, which checks every range below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from etcs_common.config import check, param
from etcs_common.throttle import PlantParams, PlantProfile

__all__ = ["IDEAL", "PlantParams", "PlantProfile", "Realism", "SensorConfig"]


@dataclass(frozen=True)
class SensorConfig:
    """Two redundant throttle position sensors (TPS1 rising, TPS2 falling) and an ADC.

    Ratiometric: TPS1 goes from ``tps1_closed_v`` at ``angle_closed_rad`` to
    ``tps1_open_v`` at ``angle_open_rad``; TPS2 = reference - TPS1. Both are clamped to
    [0, reference] (a real sensor saturates at its rails) and quantised by the ADC.
    """

    reference_v: float = param(5.0, gt=0, le=24, unit="V")
    adc_bits: int = param(12, ge=0, le=24, doc="0 = no quantisation")
    noise_v_rms: float = param(0.0, ge=0, le=1, unit="V", doc="white noise, seeded")
    tps1_closed_v: float = param(0.5, ge=0, le=24, unit="V")
    tps1_open_v: float = param(4.5, ge=0, le=24, unit="V")
    angle_closed_rad: float = param(0.0, ge=-1, le=3, unit="rad")
    angle_open_rad: float = param(math.pi / 2, ge=-1, le=3, unit="rad")

    def validate(self, problems: list[str], source: str, key: str) -> None:
        check(
            problems,
            self.angle_open_rad > self.angle_closed_rad,
            source,
            f"{key}.angle_open_rad",
            f"expected more than angle_closed_rad ({self.angle_closed_rad:g}), but got {self.angle_open_rad:g}",
        )
        for name in ("tps1_closed_v", "tps1_open_v"):
            value = getattr(self, name)
            check(
                problems,
                value <= self.reference_v,
                source,
                f"{key}.{name}",
                f"expected at most reference_v ({self.reference_v:g} V), but got {value:g}",
            )


@dataclass(frozen=True)
class Realism:
    """What the paper's idealised model leaves out; each piece can be switched off."""

    supply_saturation: bool = param(True)
    supply_voltage_v: float = param(12.0, gt=0, le=60, unit="V")
    end_stops: bool = param(True)
    end_stop_low_rad: float = param(0.0, ge=-1, le=3, unit="rad")
    end_stop_high_rad: float = param(math.pi / 2, ge=-1, le=3, unit="rad")
    end_stop_restitution: float = param(0.0, ge=0, le=1, doc="rebound speed / impact speed")
    stiction: bool = param(True, doc="Karnopp stick-slip at zero speed instead of sgn(0) = 0")
    stiction_speed_rad_s: float = param(1e-3, gt=0, le=1, unit="rad/s")
    stiction_time_constant_s: float = param(1e-3, gt=0, le=1, unit="s")
    sensors: SensorConfig = field(default_factory=SensorConfig)

    def validate(self, problems: list[str], source: str, key: str) -> None:
        check(
            problems,
            self.end_stop_high_rad > self.end_stop_low_rad,
            source,
            f"{key}.end_stop_high_rad",
            f"expected more than end_stop_low_rad ({self.end_stop_low_rad:g}), but got {self.end_stop_high_rad:g}",
        )


#: The paper's idealised plant: none of the realism, except sensors (they only feed TPS frames).
IDEAL = Realism(supply_saturation=False, end_stops=False, stiction=False)
