"""Throttle position sensors as a real body has them: two ratiometric tracks and an ADC."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from emulator.params import SensorConfig


class TpsReading(NamedTuple):
    tps1_v: float
    tps2_v: float


def tps_voltages(theta_rad: float, config: SensorConfig, rng: np.random.Generator | None = None) -> TpsReading:
    """TPS1 (rising) and TPS2 (falling) voltages for a plate angle, clamped and quantised."""
    span = (theta_rad - config.angle_closed_rad) / (config.angle_open_rad - config.angle_closed_rad)
    tps1 = config.tps1_closed_v + span * (config.tps1_open_v - config.tps1_closed_v)
    tps2 = config.reference_v - tps1
    if config.noise_v_rms > 0 and rng is not None:
        noise = rng.normal(0.0, config.noise_v_rms, 2)
        tps1, tps2 = tps1 + float(noise[0]), tps2 + float(noise[1])
    return TpsReading(_adc(tps1, config), _adc(tps2, config))


def _adc(voltage: float, config: SensorConfig) -> float:
    clamped = min(max(voltage, 0.0), config.reference_v)
    if config.adc_bits == 0:
        return clamped
    full_scale = (1 << config.adc_bits) - 1
    return round(clamped / config.reference_v * full_scale) * config.reference_v / full_scale


def angle_from_tps(reading: TpsReading, config: SensorConfig) -> float:
    """The angle an ECU would infer from the mean of both tracks."""
    tps1_from_both = 0.5 * (reading.tps1_v + config.reference_v - reading.tps2_v)
    span = (tps1_from_both - config.tps1_closed_v) / (config.tps1_open_v - config.tps1_closed_v)
    return config.angle_closed_rad + span * (config.angle_open_rad - config.angle_closed_rad)
