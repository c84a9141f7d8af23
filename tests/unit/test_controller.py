"""Pure controller cores: the mixer inverts A(xi) and clips with priority."""

import numpy as np
import pytest

from common.sim.controller import Mixer, allocation_matrix
from common.sim.drone import ROTOR_SPIN, DroneParams, interference_factor, rotor_positions

P = DroneParams()


@pytest.mark.parametrize("xi", np.linspace(0.0, P.xi_max, 9))
def test_mixer_inverts_allocation_for_every_xi(xi):
    xy = rotor_positions(P, xi)
    a = allocation_matrix(xy, np.array(ROTOR_SPIN), P.yaw_coef)
    assert np.linalg.cond(a) < 1e3
    mixer = Mixer(max_thrust=100.0, spin=ROTOR_SPIN, yaw_coef=P.yaw_coef)  # no clipping
    rng = np.random.default_rng(int(xi * 1000))
    for _ in range(20):
        wrench = np.array([rng.uniform(8, 14), *rng.uniform(-0.05, 0.05, 3)])
        f = mixer.mix(xy, wrench)
        np.testing.assert_allclose(a @ f, wrench, atol=1e-9)


def test_roll_authority_shrinks_with_squeeze():
    arm_x = np.abs(rotor_positions(P, 0.0)[:, 1]).mean()
    arm_h = np.abs(rotor_positions(P, P.xi_max)[:, 1]).mean()
    assert arm_h < 0.5 * arm_x


def test_clipping_keeps_thrust_and_roll_pitch_before_yaw():
    xy = rotor_positions(P, 0.0)
    mixer = Mixer(max_thrust=P.max_thrust, spin=ROTOR_SPIN, yaw_coef=P.yaw_coef)
    a = allocation_matrix(xy, np.array(ROTOR_SPIN), P.yaw_coef)
    wrench = np.array([12.0, 0.3, 0.0, 0.5])  # big yaw demand saturates motors
    f = mixer.mix(xy, wrench)
    assert np.all(f >= 0) and np.all(f <= P.max_thrust)
    got = a @ f
    assert got[0] == pytest.approx(12.0, rel=1e-6)
    assert got[1] == pytest.approx(0.3, rel=1e-6)
    assert abs(got[3]) < 0.5


def test_interference_only_near_h():
    assert interference_factor(P, rotor_positions(P, 0.0)) == 1.0
    assert interference_factor(P, rotor_positions(P, P.xi_max)) < 1.0
    assert interference_factor(P, rotor_positions(P, P.xi_max)) >= 1.0 - P.interference_loss


def test_width_geometry_matches_paper():
    assert 0.44 <= 2 * P.half_width(0.0) <= 0.49
    assert P.half_width(P.xi_max) / P.half_width(0.0) == pytest.approx(0.524, abs=1e-9)
    assert 2.0 <= 4 * P.max_thrust / (P.mass * 9.81) <= 3.0
