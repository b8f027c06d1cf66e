"""The ego vehicle of NAVSIM's scorer: nuPlan's Chrysler Pacifica, referenced at the rear axle."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Vehicle:
    """Footprint and axle geometry (metres): nuPlan's ``get_pacifica_parameters()``."""

    width: float = 1.1485 * 2.0
    front_length: float = 4.049
    rear_length: float = 1.127
    wheel_base: float = 3.089
    #: the steering limit of nuPlan's (and NAVSIM's) kinematic bicycle model (rad)
    max_steering: float = 1.0471975511965976  # pi / 3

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
        return self.half_length - self.rear_length


PACIFICA = Vehicle()
