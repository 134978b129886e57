"""Default gains from the nominal robot: the reference tuning carried over to any robot (pure).

The law's gains were tuned on one robot, the reference (the default scenario's lab robot,
``REFERENCE_ROBOT``, at 500 Hz). A gain is an absolute number only on that robot; what should carry
over to another robot is the loop it sets. So each default gain is the reference gain times the
ratio, robot over reference, of the quantity that sets its loop:

========================  ===========================================================  =======
gain                      kept from the reference                                      scales
========================  ===========================================================  =======
k1, k2, k_pass            the kinematic rates [1/s] themselves                         1
k3, xi_w                  speed-loop bandwidth ``k3 / m11``, and the adaptation's      m11
                          natural frequency and damping (``xi_w / m11`` with ``k3``)
sigma_w                   the leak rate ``xi_w sigma_w`` [1/s]                         1 / m11
k4                        the sampled current loop's pole ``a - b k4`` as the same     see below
                          fraction of its open-loop pole ``a = exp(-R T / L)``
                          (``b = (1 - a) / R``; the margins the README derives for 2)
xi_k, sigma_k             the same for the voltage level, whose "inertia" is ``L``     L, 1 / L
iota_alpha_s,             the DSC filters, in control periods                          T
iota_current_s
wheel_speed_limit_rad_s,  fractions of the no-load wheel speed ``V_bus / (N K_E)``     w_nl
fuzzy centres and width
current_limit_a           a fraction of the stall current ``V_bus / R``, and at most   I_stall
                          90 % of what the drivers' current sensing reports
========================  ===========================================================  =======

``m11 = r^2/4 (m + I0/R^2) + I_w`` is a wheel's diagonal of the inertia matrix (``RobotParams
.mass_matrix``). Written as ratios, the map is exactly the identity on the reference robot (x / x
is 1.0 in floating point), so the default scenario keeps its gains bit for bit. ``[gains]`` keys
override, one by one (``resolve_gains``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from firmware_py.law import DscGains, current_loop_pole
from plant.model import RobotParams

REFERENCE_GAINS = DscGains()
REFERENCE_ROBOT = RobotParams(  # the default scenario's [robot]: the gains above were tuned on it
    wheel_radius_m=0.05, half_axle_m=0.15, mass_kg=5.0, yaw_inertia_kg_m2=0.12, com_offset_m=0.02,
    wheel_inertia_kg_m2=0.002, viscous_friction_nms=0.005, gear_ratio=20.0,
    torque_constant_nm_a=(0.05, 0.05), back_emf_v_s_rad=(0.05, 0.05), resistance_ohm=(2.0, 2.0),
    inductance_h=(0.010, 0.010), bus_voltage_v=12.0,
)
REFERENCE_RATE_HZ = 500.0


@dataclass(frozen=True)
class LoopScales:
    """The quantities of a robot (and control rate) that set each loop of the law."""

    wheel_inertia_kg_m2: float  # m11
    inductance_h: float
    resistance_ohm: float
    no_load_speed_rad_s: float  # V_bus / (N K_E), at the wheel
    stall_current_a: float  # V_bus / R
    period_s: float
    current_sense_limit_a: float  # the largest current a driver's feedback frame carries

    @classmethod
    def of(cls, robot: RobotParams, control_rate_hz: float, current_sense_limit_a: float) -> LoopScales:
        return cls(
            wheel_inertia_kg_m2=float(robot.mass_matrix[0, 0]),
            inductance_h=robot.inductance_h[0], resistance_ohm=robot.resistance_ohm[0],
            no_load_speed_rad_s=robot.bus_voltage_v / (robot.gear_ratio * robot.back_emf_v_s_rad[0]),
            stall_current_a=robot.bus_voltage_v / robot.resistance_ohm[0],
            period_s=1.0 / control_rate_hz, current_sense_limit_a=current_sense_limit_a,
        )


REFERENCE_SCALES = LoopScales.of(REFERENCE_ROBOT, REFERENCE_RATE_HZ, current_sense_limit_a=32.767)
SENSE_FRACTION = 0.9  # the virtual current stays below what the law can still measure


def _open_loop_pole(scales: LoopScales) -> float:
    """``a = exp(-R T / L)``: the sampled current loop's pole without feedback."""
    return math.exp(-scales.resistance_ohm * scales.period_s / scales.inductance_h)


REFERENCE_POLE = current_loop_pole(REFERENCE_GAINS.k4, REFERENCE_SCALES.resistance_ohm,
                                   REFERENCE_SCALES.inductance_h, REFERENCE_SCALES.period_s)
POLE_FRACTION = REFERENCE_POLE / _open_loop_pole(REFERENCE_SCALES)  # closed over open loop, kept


def _pole_k4(scales: LoopScales) -> float:
    """``(a - p) / b`` with ``p = POLE_FRACTION a``: the gain that moves the sampled loop's pole
    to the same fraction of its open-loop pole as on the reference (a fixed target pole would ask
    for a negative gain on a motor whose electrical time constant is short against the period)."""
    a = _open_loop_pole(scales)
    b = (1.0 - a) / scales.resistance_ohm
    return a * (1.0 - POLE_FRACTION) / b


def design_gains(scales: LoopScales) -> tuple[DscGains, dict[str, str]]:
    """The default gains for a robot with these loop scales, and how each was derived."""
    ref, g = REFERENCE_SCALES, REFERENCE_GAINS
    inertia = scales.wheel_inertia_kg_m2 / ref.wheel_inertia_kg_m2
    inductance = scales.inductance_h / ref.inductance_h
    period = scales.period_s / ref.period_s
    speed = scales.no_load_speed_rad_s / ref.no_load_speed_rad_s
    stall = scales.stall_current_a / ref.stall_current_a
    k4 = g.k4 * (_pole_k4(scales) / _pole_k4(ref))  # exactly k4 on the reference
    gains = replace(
        g, k3=g.k3 * inertia, k4=k4, xi_w=g.xi_w * inertia, sigma_w=g.sigma_w / inertia,
        xi_k=g.xi_k * inductance, sigma_k=g.sigma_k / inductance,
        iota_alpha_s=g.iota_alpha_s * period, iota_current_s=g.iota_current_s * period,
        wheel_speed_limit_rad_s=g.wheel_speed_limit_rad_s * speed,
        fuzzy_speed_centres_rad_s=tuple(c * speed for c in g.fuzzy_speed_centres_rad_s),
        fuzzy_speed_width_rad_s=g.fuzzy_speed_width_rad_s * speed,
        current_limit_a=min(g.current_limit_a * stall, SENSE_FRACTION * scales.current_sense_limit_a),
    )
    m11 = f"m11 = {scales.wheel_inertia_kg_m2:.4g} kg m^2"
    how = {
        "k1": "kinematic rate, as tuned", "k2": "kinematic rate, as tuned",
        "k_pass": "kinematic rate (the side-passing turn), as tuned",
        "k3": f"speed-loop bandwidth {g.k3 / ref.wheel_inertia_kg_m2:.4g} rad/s x {m11}",
        "k4": f"sampled current-loop pole {POLE_FRACTION:.3f} x its open-loop pole "
              f"{_open_loop_pole(scales):.3f} (R = {scales.resistance_ohm:g} ohm, L = {scales.inductance_h:g} H, "
              f"T = {scales.period_s:g} s)",
        "xi_w": f"adaptation frequency and damping kept: {g.xi_w / ref.wheel_inertia_kg_m2:.4g} / (kg m^2) x {m11}",
        "sigma_w": f"leak rate xi_w sigma_w = {g.xi_w * g.sigma_w:g} 1/s",
        "xi_k": f"adaptation kept at the voltage level: {g.xi_k / ref.inductance_h:.4g} / H x L",
        "sigma_k": f"leak rate xi_k sigma_k = {g.xi_k * g.sigma_k:g} 1/s",
        "iota_alpha_s": f"{g.iota_alpha_s / ref.period_s:g} control periods",
        "iota_current_s": f"{g.iota_current_s / ref.period_s:g} control periods",
        "wheel_speed_limit_rad_s": f"{g.wheel_speed_limit_rad_s / ref.no_load_speed_rad_s:.0%} of the no-load "
                                   f"wheel speed {scales.no_load_speed_rad_s:.4g} rad/s",
        "fuzzy_speed_width_rad_s": f"{g.fuzzy_speed_width_rad_s / ref.no_load_speed_rad_s:.3g} x the no-load "
                                   "wheel speed (the rule centres too)",
        "current_limit_a": f"{g.current_limit_a / ref.stall_current_a:.0%} of the stall current "
                           f"{scales.stall_current_a:.4g} A, at most {SENSE_FRACTION:.0%} of the current "
                           f"sensing's {scales.current_sense_limit_a:g} A",
        "ls_damping": "as tuned", "feedforward": "as tuned",
    }
    return gains, how


def resolve_gains(scales: LoopScales, overrides: dict[str, Any]) -> tuple[DscGains, dict[str, str]]:
    """The designed gains with the scenario's ``[gains]`` keys put over them, and where each came from."""
    designed, how = design_gains(scales)
    gains = replace(designed, **overrides)
    origin = {f.name: ("[gains] (scenario)" if f.name in overrides else f"derived: {how[f.name]}")
              for f in fields(DscGains) if f.name in how}
    return gains, origin
