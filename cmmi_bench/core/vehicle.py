"""Ego vehicle dimensions relative to the rear axle (the ego frame's origin).

One definition serves the NAVSIM scorer, the synthetic expert and the pictures.

Examples
--------
>>> round(PACIFICA.length, 3), round(PACIFICA.rear_axle_to_center, 3)
(5.176, 1.461)
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class VehicleParameters:
    """A vehicle's box relative to its rear axle, metres (nuPlan ``VehicleParameters``)."""

    width: float
    front_length: float
    rear_length: float
    wheel_base: float
    cog_position_from_rear_axle: float
    height: float

    @property
    def length(self) -> float:
        return self.front_length + self.rear_length

    @property
    def half_length(self) -> float:
        return self.length / 2.0

    @property
    def half_width(self) -> float:
        return self.width / 2.0

    @property
    def rear_axle_to_center(self) -> float:
        """Rear axle to box centre along the heading (1.461 m for the Pacifica)."""
        return self.half_length - self.rear_length


#: nuPlan ``get_pacifica_parameters()`` (nuplan/common/actor_state/vehicle_parameters.py),
#: the ego of NAVSIM and of the synthetic world.
PACIFICA = VehicleParameters(
    width=1.1485 * 2.0,
    front_length=4.049,
    rear_length=1.127,
    wheel_base=3.089,
    cog_position_from_rear_axle=1.67,
    height=1.777,
)
