"""Physical parameters of an electronic throttle body (paper Table 2).

Shared data type: the emulator's true plant and the controller's nominal model are two
separate instances of it, usually loaded from two separate YAML sections.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from etcs_common.config import param

PlantProfile = Literal["paper", "realistic"]


@dataclass(frozen=True)
class PlantParams:
    """Paper Table 2, SI units. Symbols in brackets are the paper's.

    Every range is what a real throttle body (a DC motor behind a 10..30:1 gear on a
    30..80 mm plate) can plausibly have, with an order of magnitude of margin each way
    around the paper's values; a value outside one is a typo or a unit slip, and would
    make the integration stiff or non-finite long before it meant anything.
    """

    # [k_f] paper 4e-4: bearing and seal friction, 1e-5..1e-2 in ETB identifications
    friction_viscous_nm_s_per_rad: float = param(4.0e-4, ge=0, le=1.0, unit="N m s/rad", doc="[k_f]")
    # [k_tf] paper 0.0048: Coulomb friction of a few mN m to 0.1 N m
    friction_coulomb_nm: float = param(0.0048, ge=0, le=2.0, unit="N m", doc="[k_tf] 'static friction coefficient'")
    # [k_sp] paper 0.0247: return springs of 0.01..0.5 N m/rad
    spring_stiffness_nm_per_rad: float = param(0.0247, ge=0, le=10.0, unit="N m/rad", doc="[k_sp]")
    limp_home_angle_rad: float = param(0.0349, ge=-0.5, le=2.0, unit="rad", doc="[theta_0]")
    airflow_torque_nm: float = param(0.02, ge=-1, le=1, unit="N m", doc="[T_d], closes the plate when > 0")
    # [n] paper 16.95: a reduction gear, 10..30 in ETBs; below 1 it would be a step-up
    gear_ratio: float = param(16.95, ge=1, le=200, doc="[n], motor turns per plate turn")
    # [k_b] paper 0.016: small DC motors have 1e-3..0.05 V s/rad (numerically k_t in SI)
    back_emf_v_s_per_rad: float = param(0.016, ge=0, le=1.0, unit="V s/rad", doc="[k_b], at the motor shaft")
    # [R_a] paper 2.8: ETB motors 0.5..5 ohm; the lower bound keeps the current finite
    resistance_ohm: float = param(2.8, ge=0.01, le=1000, unit="ohm", doc="[R_a]")
    torque_constant_nm_per_a: float = param(0.016, ge=0, le=1.0, unit="N m/A", doc="[k_t], at the motor shaft")
    # [J] paper 1.15e-3: real ETBs 1e-5..1e-2 kg m^2 (plate, shaft, gear and n^2 J_motor)
    inertia_kg_m2: float = param(1.15e-3, ge=1e-6, le=1.0, unit="kg m^2", doc="[J], equivalent, at the plate")
    motor_damping_nm_s_per_rad: float = param(1.6e-6, ge=0, le=1e-2, unit="N m s/rad", doc="[k_m], at the motor shaft")
    spring_preload_nm: float = param(0.107, ge=0, le=2.0, unit="N m", doc="[k_pre], limp-home preload torque")
    preload_band_rad: float = param(
        0.0, ge=0, le=0.1, unit="rad", doc="width of the linear zone of the preload around theta_0; 0 = exact sgn"
    )

    def torque_per_volt(self, profile: PlantProfile) -> float:
        """Plate torque per armature volt at standstill [N m / V].

        The motor torque k_t i acts on the motor shaft and reaches the plate multiplied
        by n once: ``n k_t / R_a``. The paper's eq. (1)/(5) write ``n^2 k_t / R_a``;
        that is the ``paper`` profile. The n^2 on the back-EMF and motor-damping terms is
        right (the motor turns n times faster than the plate, and its torque is again
        multiplied by n), so both profiles keep those.
        """
        gain = self.gear_ratio**2 if profile == "paper" else self.gear_ratio
        return gain * self.torque_constant_nm_per_a / self.resistance_ohm

    def damping_nm_s_per_rad(self) -> float:
        """Total viscous damping at the plate: n^2 k_m + k_f + n^2 k_b k_t / R_a."""
        n2 = self.gear_ratio**2
        return (
            n2 * self.motor_damping_nm_s_per_rad
            + self.friction_viscous_nm_s_per_rad
            + n2 * self.back_emf_v_s_per_rad * self.torque_constant_nm_per_a / self.resistance_ohm
        )
