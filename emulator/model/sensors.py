"""Throttle position sensors as a real body has them: two ratiometric tracks and an ADC.

A reading is made in two stages, so that sensor faults (:mod:`emulator.faults`) act where
they act on a real body: on the analog track voltages (offset, drift, noise, an open or
shorted wire), before the ECU's ADC clamps them to its rails and quantises them.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np

from emulator.model.params import SensorConfig

Track = Literal["tps1", "tps2"]


class TpsReading(NamedTuple):
    tps1_v: float
    tps2_v: float


def tps_analog(theta_rad: float, config: SensorConfig, rng: np.random.Generator | None = None) -> TpsReading:
    """TPS1 (rising) and TPS2 (falling) track voltages for a plate angle, before the ADC."""
    span = (theta_rad - config.angle_closed_rad) / (config.angle_open_rad - config.angle_closed_rad)
    tps1 = config.tps1_closed_v + span * (config.tps1_open_v - config.tps1_closed_v)
    tps2 = config.reference_v - tps1
    if config.noise_v_rms > 0 and rng is not None:
        noise = rng.normal(0.0, config.noise_v_rms, 2)
        tps1, tps2 = tps1 + float(noise[0]), tps2 + float(noise[1])
    return TpsReading(tps1, tps2)


def tps_adc(analog: TpsReading, config: SensorConfig) -> TpsReading:
    """What the ECU's ADC makes of the track voltages: clamped to the rails, quantised."""
    return TpsReading(_adc(analog.tps1_v, config), _adc(analog.tps2_v, config))


def tps_voltages(theta_rad: float, config: SensorConfig, rng: np.random.Generator | None = None) -> TpsReading:
    """TPS1 (rising) and TPS2 (falling) voltages for a plate angle, clamped and quantised."""
    return tps_adc(tps_analog(theta_rad, config, rng), config)


def track_slope_v_per_rad(track: Track, config: SensorConfig) -> float:
    """How many volts a track moves per radian of plate angle (negative for the falling TPS2)."""
    slope = (config.tps1_open_v - config.tps1_closed_v) / (config.angle_open_rad - config.angle_closed_rad)
    return slope if track == "tps1" else -slope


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
