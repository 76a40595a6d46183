"""The controller's own configuration: gains, limits and its *nominal* plant model.

The nominal model is separate from the emulator's true parameters so that model
mismatch can be tested: by default both are the paper's Table 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from etcs_common.config import build, param, read_yaml
from etcs_common.throttle import PlantParams, PlantProfile

LawName = Literal["ablf", "qlf", "pid"]
LAWS: tuple[str, ...] = ("ablf", "qlf", "pid")


@dataclass(frozen=True)
class NominalModel:
    """What the ECU believes the plant is (f(x) and g(x) of eq. 6)."""

    profile: PlantProfile = param("paper")
    params: PlantParams = field(default_factory=PlantParams)


@dataclass(frozen=True)
class PidGains:
    kp_v_per_rad: float = param(60.0, ge=0, le=1e6)
    ki_v_per_rad_s: float = param(600.0, ge=0, le=1e8)
    kd_v_s_per_rad: float = param(0.6, ge=0, le=1e4)


@dataclass(frozen=True)
class ControllerParams:
    """Gains of section 3 (k1, k2, gamma) and the ECU's limits."""

    law: LawName = param("ablf")
    k1: float = param(190.0, gt=0, le=1e6)
    k2: float = param(150.0, gt=0, le=1e6)
    gamma: float = param(1.0, gt=0, le=1e6)
    eta_hat_initial: float = param(0.0, ge=0, le=1e6, doc="initial estimate of the disturbance bound")
    sign_smoothing_rad_s: float = param(
        0.0, ge=0, le=1e3, doc="0 = exact sign(z2); > 0 = tanh(z2 / this), removes chattering"
    )
    output_limit_v: float = param(math.inf, gt=0, doc="the ECU's supply: |u| is clipped to this")
    period_s: float = param(0.001, gt=0, le=1, doc="ECU task period, integrates eta_hat and PID")
    barrier_margin: float = param(
        1e-3, gt=0, lt=1, doc="if z1 leaves the barrier set, the law uses z1 held this fraction inside it"
    )
    model: NominalModel = field(default_factory=NominalModel)
    pid: PidGains = field(default_factory=PidGains)

    def with_law(self, law: str | None) -> ControllerParams:
        return self if law is None else replace(self, law=law)  # type: ignore[arg-type]


def controller_params_from_mapping(data: Any, *, source: str, key: str = "controller") -> ControllerParams:
    return build(ControllerParams, {} if data is None else data, source=source, key=key)


def load_controller_params(path: str | Path) -> ControllerParams:
    """The ``controller`` section of a scenario file, or a file holding only that section.

    A scenario (it has ``phases``) without the section gets the defaults; any other file
    is the section itself, so a mistyped key in it is reported, not ignored.
    """
    data = read_yaml(path)
    if "controller" in data:
        return controller_params_from_mapping(data["controller"], source=str(path))
    return controller_params_from_mapping({} if "phases" in data else data, source=str(path), key="")
