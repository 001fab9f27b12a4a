"""The 11-column ego state array shared by the simulator and the scorer.

NAVSIM's PDM code represents an ego state as a flat float vector indexed by ``StateIndex``
(``navsim/planning/simulation/planner/pdm_planner/utils/pdm_enums.py``); every array in this
package that ends in ``11`` uses the same column order, at the **rear axle**, in the
**global** frame, SI units (m, rad, m/s, m/s^2, rad/s, rad/s^2).

Examples
--------
>>> import numpy as np
>>> s = initial_state_array(np.array([[1.0, 2.0, 0.5]]), np.array([[3.0, 0.0]]), np.array([[0.1, 0.0]]))
>>> s.shape, float(s[0, StateIndex.VELOCITY_X])
((1, 11), 3.0)
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

#: Scoring horizon: 40 steps of 0.1 s after t = 0 (41 states), as NAVSIM's proposal sampling.
NUM_STEPS = 40
NUM_STATES = NUM_STEPS + 1
STEP_S = 0.1


class StateIndex(IntEnum):
    """Columns of a state array (``pdm_enums.StateIndex``)."""

    X = 0
    Y = 1
    HEADING = 2
    VELOCITY_X = 3
    VELOCITY_Y = 4
    ACCELERATION_X = 5
    ACCELERATION_Y = 6
    STEERING_ANGLE = 7
    STEERING_RATE = 8
    ANGULAR_VELOCITY = 9
    ANGULAR_ACCELERATION = 10


STATE_SIZE = len(StateIndex)


def initial_state_array(
    pose: NDArray[np.float64], velocity: NDArray[np.float64], acceleration: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The simulator's state at t = 0 from a logged ego state.

    Parameters
    ----------
    pose : (B, 3) rear-axle x, y (m), heading (rad), global frame.
    velocity, acceleration : (B, 2) longitudinal/lateral, ego frame (m/s, m/s^2).

    Returns
    -------
    (B, 11) state array. Steering angle, steering rate, yaw rate and yaw acceleration are 0,
    as NAVSIM's metric cache builds the initial ``EgoState`` from the log's pose and
    ``ego_dynamic_state`` only.
    """
    pose = np.asarray(pose, dtype=np.float64)
    states = np.zeros((pose.shape[0], STATE_SIZE), dtype=np.float64)
    states[:, : StateIndex.HEADING + 1] = pose
    states[:, StateIndex.VELOCITY_X : StateIndex.VELOCITY_Y + 1] = velocity
    states[:, StateIndex.ACCELERATION_X : StateIndex.ACCELERATION_Y + 1] = acceleration
    return states
