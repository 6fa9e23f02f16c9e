"""The tip camera's intrinsics from photos of a printed chessboard (OpenCV's calibration), at the size the robot
uses its frames (320x240): what ``[tip_camera] intrinsics_px`` in the hardware file takes.

The pipeline models the tip camera as a pinhole. The calibration also fits the lens's distortion and reports how far
it bends the corners seen; ``[tip_camera] distortion`` then has every frame undistorted before the pipeline sees it
(``robot.hardware.cameras.undistortion``), so a wide lens does not bend the boxes near the edges.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perception.camera import Intrinsics


@dataclass(frozen=True)
class TipCalibration:
    intrinsics: Intrinsics
    distortion: tuple[float, ...]
    """OpenCV's k1, k2, p1, p2, k3 (k3 held at 0)."""
    rms_px: float
    """Root-mean-square reprojection error of the board's corners."""
    distortion_shift_px: float
    """The most the fitted distortion moves any board corner seen, against where a pinhole puts it: what the
    pinhole model the pipeline uses leaves out, where the board reached."""
    used: tuple[str, ...]
    """The images the board was found in."""
    skipped: tuple[str, ...]

    def toml_line(self) -> str:
        K = self.intrinsics
        values = ", ".join(f"{v:.2f}" for v in (K.fx_px, K.fy_px, K.cx_px, K.cy_px))
        return f"intrinsics_px = [{values}]  # at {K.width_px}x{K.height_px}, RMS {self.rms_px:.2f} px"

    def distortion_line(self) -> str:
        """``[tip_camera] distortion``: the frames undistorted with it, as the pinhole model needs."""
        values = ", ".join(f"{v:.5f}" for v in self.distortion)
        return f"distortion = [{values}]  # k1, k2, p1, p2, k3: frames are undistorted"


MIN_VIEWS = 5


def calibrate_tip_camera(
    images: Sequence[Path],
    inner_corners: tuple[int, int] = (9, 6),
    square_m: float = 0.025,
    size_px: tuple[int, int] = (320, 240),
    progress: Callable[[int], None] = lambda n: None,
) -> TipCalibration:
    """Find the board (``inner_corners`` across and down) in each image, resized to ``size_px`` as the camera's frames
    are, and fit the intrinsics. Needs the board in at least ``MIN_VIEWS`` images, from several angles."""
    cols, rows = inner_corners
    board = np.zeros((rows * cols, 3), np.float32)
    board[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    object_points, image_points, used, skipped = [], [], [], []
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    for path in images:
        bgr = cv2.imread(str(path))
        if bgr is None:
            skipped.append(path.name)
            progress(1)
            continue
        gray = cv2.cvtColor(cv2.resize(bgr, size_px, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
        found, corners = cv2.findChessboardCorners(
            gray, (cols, rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if found:
            corners = cv2.cornerSubPix(gray, corners, (3, 3), (-1, -1), criteria)
            object_points.append(board)
            image_points.append(corners)
            used.append(path.name)
        else:
            skipped.append(path.name)
        progress(1)
    if len(used) < MIN_VIEWS:
        raise ValueError(
            f"found the {cols}x{rows} board in {len(used)} of {len(images)} images; calibration needs {MIN_VIEWS} "
            "or more, from several angles (--board counts inner corners, across and down)"
        )
    # k3 stays 0: with a board that seldom reaches the corners it only fits noise there (OpenCV's advice as well).
    flags = cv2.CALIB_FIX_K3
    rms, K, dist, _, _ = cv2.calibrateCamera(object_points, image_points, size_px, None, None, flags=flags)
    seen = np.concatenate(image_points).reshape(-1, 1, 2).astype(np.float64)
    pinhole = cv2.undistortPoints(seen, K, dist, P=K)
    shift = float(np.max(np.linalg.norm((seen - pinhole).reshape(-1, 2), axis=1)))
    intrinsics = Intrinsics(size_px[0], size_px[1], float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    distortion = tuple(float(v) for v in np.ravel(dist)[:5])
    return TipCalibration(intrinsics, distortion, float(rms), shift, tuple(used), tuple(skipped))
