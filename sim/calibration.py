"""The base camera's calibration in the simulator: the ball held for it, and the ground truth that judges it.

The method is ``robot.base_calibration``; here the simulator plays the person who puts the ball between the fingers,
and knows where the camera really is.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from typing import Protocol

import numpy as np

from perception.camera import Intrinsics, deproject
from perception.detection import Detector
from robot.base_calibration import (
    BaseCalibrationConfig,
    BaseCameraCalibration,
    PoseReport,
    Trail,
    calibrate_base_camera,
)
from robot.interfaces import RobotBackend
from robot.scan import ScanConfig
from robot.transforms import FloatArray

JUDGE_RANGE_M = 0.40
"""A calibration is judged by points this far in front of the camera (the fruit zone)."""
JUDGE_IMAGE_POINTS = ((0.5, 0.5), (0.1, 0.1), (0.9, 0.1), (0.1, 0.9), (0.9, 0.9))
"""... through the image's centre and near its corners (shares of the width and height)."""


class BallHolder(Protocol):
    """``SimWorld``, ``GroundTruth`` and ``SimProcess`` each put the ball between the fingers and take it away."""

    def hold_ball(self) -> None: ...

    def drop_ball(self) -> None: ...

    def hide_plants(self) -> None: ...

    def show_plants(self) -> None: ...


def calibrate_with_ball(
    backend: RobotBackend,
    holder: BallHolder,
    detector: Detector,
    config: BaseCalibrationConfig | None = None,
    on_pose: Callable[[PoseReport], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    open_space: bool = True,
    trail: Trail | None = None,
    on_look: Callable[[int], None] | None = None,
) -> tuple[BaseCameraCalibration, list[PoseReport]]:
    """``calibrate_base_camera`` (default poses unless ``config``) with the ball between the fingers while it runs,
    and gone afterwards. ``open_space``: the plants are out of the scene meanwhile (``SimWorld.hide_plants``), as
    if the robot faced open space, as the real one should for its calibration; the row comes back as it was.
    Without it the arm works in front of the row, clear of what the base camera sees (``plant_margin_m``)."""
    holder.hold_ball()
    try:
        with facing_open_space(holder if open_space else None):
            config = config or BaseCalibrationConfig()
            return calibrate_base_camera(backend, detector, config, on_pose, should_stop, trail, on_look)
    finally:
        holder.drop_ball()


@contextlib.contextmanager
def facing_open_space(holder: BallHolder | None) -> Iterator[None]:
    """The plants out of the scene while the block runs (``hide_plants``) and back afterwards, whatever ends it; no
    simulator (None), nothing."""
    if holder is None:
        yield
        return
    holder.hide_plants()
    try:
        yield
    finally:
        holder.show_plants()


def judge_points(K: Intrinsics, range_m: float = JUDGE_RANGE_M) -> FloatArray:
    """(4, N) homogeneous camera-frame points at ``range_m`` through ``JUDGE_IMAGE_POINTS``."""
    uv = np.array(JUDGE_IMAGE_POINTS) * [K.width_px, K.height_px]
    return np.c_[deproject(K, uv, np.full(len(uv), range_m)), np.ones(len(uv))].T


def pose_gaps(T_a: FloatArray, T_b: FloatArray, points: FloatArray) -> FloatArray:
    """How far apart two camera poses put the same camera-frame points (N,)."""
    return np.linalg.norm((T_a @ points - T_b @ points)[:3], axis=0)


def pose_error(
    backend: RobotBackend,
    true_pose: Callable[[], FloatArray],
    calibration: BaseCameraCalibration,
    views_rad: Sequence[tuple[float, float]] = ScanConfig.views_rad,
) -> tuple[float, float]:
    """Mean distance from the truth of the ``judge_points``, by the believed and by the calibrated pose, over
    ``views_rad``; ``true_pose`` is the simulator's (``GroundTruth.T_base_camera_true``)."""
    points = judge_points(backend.base_camera.intrinsics)
    before, after = [], []
    for pan, tilt in views_rad:
        backend.pan_tilt.move_to(pan, tilt)
        while backend.pan_tilt.is_moving():
            backend.clock.sleep(0.02)
        T_believed = backend.base_camera.capture().T_base_camera
        T_true = true_pose()
        before.append(pose_gaps(T_believed, T_true, points).mean())
        after.append(pose_gaps(calibration.apply(T_believed), T_true, points).mean())
    return float(np.mean(before)), float(np.mean(after))
