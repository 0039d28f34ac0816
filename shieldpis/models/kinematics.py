"""Kinematic bicycle of highway-env's ``Vehicle.step`` (``vehicle/kinematics.py``), vectorised.

With steering angle delta, acceleration a, speed v, heading psi and length L, over a step dt:

    beta   = arctan(tan(delta) / 2)                   slip angle at the centre of gravity
    p     += v [cos(psi + beta), sin(psi + beta)] dt  position first (then any pending collision impact)
    psi   += v sin(beta) / (L / 2) dt                 then heading
    v     += a dt                                     then speed

Before integrating, ``clip_actions``: a crashed vehicle steers 0 and brakes with a = -v; above MAX_SPEED
(below MIN_SPEED) the acceleration is limited to bring the speed back, a <= MAX_SPEED - v.
"""

from __future__ import annotations

import numpy as np

MAX_SPEED = 40.0  # [m/s] highway-env Vehicle.MAX_SPEED
MIN_SPEED = -40.0  # [m/s] highway-env Vehicle.MIN_SPEED


def clip_actions(steering: np.ndarray, acceleration: np.ndarray, speed: np.ndarray, crashed: np.ndarray):
    """highway-env ``Vehicle.clip_actions`` on arrays of any (equal) shape; returns (steering, acceleration)."""
    steering = np.where(crashed, 0.0, steering)
    acceleration = np.where(crashed, -1.0 * speed, acceleration)
    acceleration = np.where(speed > MAX_SPEED, np.minimum(acceleration, 1.0 * (MAX_SPEED - speed)),
                            np.where(speed < MIN_SPEED, np.maximum(acceleration, 1.0 * (MIN_SPEED - speed)),
                                     acceleration))
    return steering, acceleration


def bicycle_step(x, y, heading, speed, length, steering, acceleration, dt: float, impact_x=None, impact_y=None):
    """One explicit step of the bicycle (actions already clipped). Arrays of equal shape.

    ``impact_x/y`` (NaN where none) are added to the position after the motion, as highway-env applies a
    collision displacement computed at the previous step. Returns (x, y, heading, speed)."""
    beta = np.arctan(1 / 2 * np.tan(steering))
    x = x + speed * np.cos(heading + beta) * dt
    y = y + speed * np.sin(heading + beta) * dt
    if impact_x is not None:
        has = ~np.isnan(impact_x)
        x = np.where(has, x + np.where(has, impact_x, 0.0), x)
        y = np.where(has, y + np.where(has, impact_y, 0.0), y)
    heading = heading + speed * np.sin(beta) / (length / 2) * dt
    speed = speed + acceleration * dt
    return x, y, heading, speed
