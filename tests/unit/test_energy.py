"""The rotor power model (common.sim.energy) against a hand computation, and the energy term's reward bound."""

import math

import numpy as np
import pytest

from common.config import EnvConfig
from common.sim.drone import DroneParams
from common.sim.energy import (
    AIR_DENSITY,
    FIGURE_OF_MERIT,
    hover_power,
    max_relative_excess,
    rotor_power,
)
from common.wire import protocol as P

# By hand, default DroneParams: m = 0.78 + 4 (0.045 + 0.035) = 1.1 kg, r = 0.06 m, rho = 1.225, FM = 0.65.
# A = pi 0.06^2 = 0.0113097 m^2; sqrt(2 rho A) = 0.166459; per rotor T = 1.1 x 9.81 / 4 = 2.69775 N,
# T^1.5 = 4.43099; P_X = 4 x 4.43099 / 0.166459 / 0.65 = 163.81 W.
# H: widths 0.470056 m (X) and 0.524 x that = 0.246309 m; front prop edge-to-edge clearance
# 0.246309 - 4 r = 0.006309 m < 0.06 m, so eff = 1 - 0.15 (0.06 - 0.006309) / 0.06 = 0.865772;
# rotors produce T / eff each: P_H = P_X x eff^-1.5 = 163.81 x 1.24135 = 203.35 W.
HAND_P_X = 163.81
HAND_EFF_H = 0.865772
HAND_P_H = 203.35


def test_hover_power_in_x_and_h_matches_the_hand_computation():
    p = DroneParams()
    assert AIR_DENSITY == 1.225 and FIGURE_OF_MERIT == 0.65 and p.prop_radius == 0.06
    p_x, p_h = hover_power(p, 0.0), hover_power(p, p.xi_max)
    assert p_x == pytest.approx(HAND_P_X, abs=0.01)
    assert p_h == pytest.approx(HAND_P_H, abs=0.01)
    assert p_h / p_x == pytest.approx(HAND_EFF_H**-1.5, rel=1e-5) == pytest.approx(1.2414, abs=1e-4)


def test_power_follows_thrust_to_the_1_5_and_sums_over_rotors():
    p = DroneParams()
    one = rotor_power(p, [2.0, 0.0, 0.0, 0.0])
    assert one == pytest.approx(2.0**1.5 / math.sqrt(2 * 1.225 * math.pi * 0.06**2) / 0.65)
    assert rotor_power(p, [2.0, 2.0, 2.0, 2.0]) == pytest.approx(4 * one)
    assert rotor_power(p, [8.0, 0.0, 0.0, 0.0]) == pytest.approx(8 * one)  # (4 T)^1.5 = 8 T^1.5
    assert rotor_power(p, np.zeros(4)) == 0.0


def test_no_interference_loss_makes_h_hover_as_cheap_as_x():
    p = DroneParams(interference_loss=0.0)
    assert hover_power(p, p.xi_max) == pytest.approx(hover_power(p, 0.0))


def test_the_reward_bound_includes_the_energy_term():
    excess = max_relative_excess(DroneParams())
    # every rotor at 6.5 N / 0.85 = 7.647 N: (7.647 / 2.69775)^1.5 = 4.7724 times hover power
    assert excess == pytest.approx((6.5 / 0.85 / 2.69775) ** 1.5 - 1, rel=1e-4) == pytest.approx(3.772, abs=1e-3)
    base = P.reward_bound(EnvConfig(), 1)
    assert base == pytest.approx(160.0)  # the paper's rules, unchanged
    assert P.reward_bound(EnvConfig(energy_weight=2.0), 1) == pytest.approx(160.0 + 2.0 * excess)
    assert P.reward_bound(EnvConfig(energy_weight=2.0), 3) == pytest.approx(3 * (160.0 + 2.0 * excess))
