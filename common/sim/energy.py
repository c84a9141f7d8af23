"""Electrical power of the four rotors from momentum theory: pure numpy, no MuJoCo.

    p = rotor_power(params, raw_thrusts)      # W, summed over the rotors
    p0 = hover_power(params, xi=0.0)           # W, hovering in X (the energy term's reference)

An ideal rotor of disc area A = pi r^2 producing thrust T in still air of density rho needs the
induced power T^1.5 / sqrt(2 rho A) (actuator-disc momentum theory); a real rotor needs that divided
by its figure of merit FM (profile drag, tip losses, swirl), and the motor and its controller lose a
little more, which FM here is taken to include. So the electrical power of rotor i is

    P_i = T_i^1.5 / (sqrt(2 rho A) FM),    P = sum_i P_i

Constants: `AIR_DENSITY` 1.225 kg/m^3 (ISA sea level); `FIGURE_OF_MERIT` 0.65 (small multirotor props
measure 0.6-0.7); the rotor radius is `DroneParams.prop_radius` (0.06 m: a 4.7-inch prop, the disc
the collision cylinder models, which fits the 0.47 m X width: the four discs clear each other in X).
With the defaults the 1.1 kg drone hovers in X on about 164 W (2.70 N per rotor, 41 W each).

`T_i` is the thrust a rotor *produces*, before the interference loss: when props come close in H
(`drone.interference_factor`) only a fraction eff < 1 of it reaches the airframe, and the controller
raises the rotor thrust by 1 / eff to hold its wrench (Fabris, Kleber, Falanga, Scaramuzza,
"Geometry-aware Compensation Scheme for Morphing Drones", ICRA 2021). The power therefore follows the
raised thrust, and hovering in H costs eff^-1.5 times the X hover power (about 1.24 with the default
15 % loss). Folded configurations whose props overlap each other or the airframe lose thrust, hence
cost power, on the real foldable drone too (Falanga, Kleber, Mintchev, Floreano, Scaramuzza, "The
Foldable Drone: A Morphing Quadrotor That Can Squeeze and Fly", IEEE RA-L 2019); the 15 % here is
this simulator's `interference_loss`, not a figure from either paper.

The env (`SqueezeDroneEnv`) evaluates `rotor_power` after every physics step on the motors' state
(the thrust after the first-order motor lag) divided by the last control step's interference
factor, and integrates it over physics steps.
"""

from __future__ import annotations

import math

import numpy as np

from common.sim.controller import GRAVITY
from common.sim.drone import DroneParams, interference_factor, rotor_positions

AIR_DENSITY = 1.225  # kg/m^3, ISA sea level
FIGURE_OF_MERIT = 0.65  # ideal induced power / electrical power, small multirotor props: 0.6-0.7


def disc_area(params: DroneParams) -> float:
    """Rotor disc area A = pi r^2 (m^2), r = `prop_radius`."""
    return math.pi * params.prop_radius**2


def power_coefficient(params: DroneParams) -> float:
    """k in P_i = k T_i^1.5: 1 / (sqrt(2 rho A) FM), in W / N^1.5."""
    return 1.0 / (math.sqrt(2.0 * AIR_DENSITY * disc_area(params)) * FIGURE_OF_MERIT)


def rotor_power(params: DroneParams, raw_thrusts) -> float:
    """Electrical power (W) of the rotors producing `raw_thrusts` (N, one per rotor, before interference)."""
    t = np.maximum(np.asarray(raw_thrusts, dtype=float), 0.0)
    return power_coefficient(params) * float(np.sum(t * np.sqrt(t)))


def hover_power(params: DroneParams, xi: float = 0.0) -> float:
    """Power (W) to hover at squeeze angle xi: four equal rotors carry m g / eff(xi) together."""
    eff = interference_factor(params, rotor_positions(params, xi))
    return rotor_power(params, np.full(4, params.mass * GRAVITY / 4 / eff))


def max_relative_excess(params: DroneParams) -> float:
    """Upper bound of (P - P_hover_X) / P_hover_X: every rotor at `max_thrust` / (1 - `interference_loss`),
    the most a rotor can be asked to produce (the controller's thrusts are clipped to `max_thrust` before the
    interference factor, which is at least 1 - `interference_loss`). The lower bound is -1 (all rotors idle)."""
    raw_max = params.max_thrust / max(1.0 - params.interference_loss, 1e-3)
    return rotor_power(params, np.full(4, raw_max)) / hover_power(params, 0.0) - 1.0
