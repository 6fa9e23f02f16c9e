"""The base camera's pan-tilt unit.

The paper's unit is servo-driven, with no model named, so there is no driver for it here: a unit that moves
implements ``robot.interfaces.PanTilt`` (angles, move_to, is_moving) over its own servo controller. Until then
``FixedPanTilt`` stands for a camera held still at known angles. The scan still visits its views, and each one
sees the same picture, so it finds what one view finds.
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)


class FixedPanTilt:
    def __init__(self, pan_rad: float = 0.0, tilt_rad: float = 0.3) -> None:
        self._angles = (float(pan_rad), float(tilt_rad))
        self._warned = False

    def angles(self) -> tuple[float, float]:
        return self._angles

    def move_to(self, pan_rad: float, tilt_rad: float) -> None:
        if (pan_rad, tilt_rad) != self._angles and not self._warned:
            self._warned = True
            log.warning(
                "the base camera is fixed at pan %.2f, tilt %.2f rad: a scan sees one view however many it asks for",
                *self._angles,
            )

    def is_moving(self) -> bool:
        return False
