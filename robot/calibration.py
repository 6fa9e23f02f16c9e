"""Approach-angle calibration by workspace analysis (``detect2grasp calibrate approach``).

For points spanning the fruit zone in front of the base camera (30-45 cm away, across its field of
view), we look for the approach angle, within the approach plane, at which the arm reaches both the
initial pose (tip offset back along the line) and the grasp pose (berry between the fingers). Among the
feasible angles the one nearest a preferred, slightly upward approach wins (``CalibrationGrid``).
The points with a feasible angle, and their angles, are the calibration; the pipeline interpolates inside
their convex hull (robot/approach.py).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robot.approach import ApproachCalibration, approach_plane, initial_tip_pose
from robot.kinematics import GRASP_FRAME, ArmKinematics, IKOptions
from robot.model import RobotModel

DEFAULT_CALIBRATION = Path(__file__).with_name("calibrations") / "approach.json"


@dataclass(frozen=True)
class CalibrationGrid:
    distances_m: tuple[float, ...] = (0.28, 0.345, 0.41, 0.47)
    azimuths_deg: tuple[float, ...] = (-50.0, -35.0, -20.0, -5.0, 10.0, 25.0, 40.0)
    elevations_deg: tuple[float, ...] = (-30.0, -15.0, 0.0, 15.0, 28.0)
    angles_deg: tuple[float, ...] = tuple(float(a) for a in range(-40, 65, 8))
    preferred_angle_deg: float = -16.0
    """Feasible angles are ranked by their distance from this one. Slightly from below: fruit hang under their
    stems, so a gripper (and the wrist beside it) that comes up from below meets the fewest peduncles."""
    offset_m: float = 0.10
    """Initial tip offset back from the berry along the approach line."""


def calibrate(grid: CalibrationGrid = CalibrationGrid(), progress: bool = True) -> dict:
    from tqdm import tqdm

    model = RobotModel.from_urdf()
    tip = ArmKinematics(model)
    T_cam = model.forward({}, "base_camera_color_optical")
    p_cam = T_cam[:3, 3]
    # Grasp pose: the tip sits this far back from the berry when the berry is at the grasp centre.
    grasp_back = float(model.relative({}, "tip_camera_optical", GRASP_FRAME)[2, 3])
    opts = IKOptions(restarts=2, max_iterations=120)
    points: list[list[float]] = []
    angles: list[float] = []
    flips: list[bool] = []
    unreachable: list[list[float]] = []
    q_seed = np.array([math.pi / 2, 0.35, 1.2, 0.0, 0.85, 0.0])
    cells = [(d, a, e) for d in grid.distances_m for a in grid.azimuths_deg for e in grid.elevations_deg]
    for d, az, el in tqdm(cells, disable=not progress, unit="point", desc="workspace analysis"):
        a, e = math.radians(az), math.radians(el)
        ray_cam = np.array([math.sin(a) * math.cos(e), -math.sin(e), math.cos(a) * math.cos(e)])  # optical frame
        p = p_cam + T_cam[:3, :3] @ ray_cam * d
        plane = approach_plane(p_cam, p)
        found: tuple[float, bool] | None = None
        for ang in sorted(grid.angles_deg, key=lambda a: abs(a - grid.preferred_angle_deg)):
            alpha = math.radians(ang)
            for flipped in (True, False):
                start = tip.ik(initial_tip_pose(plane, p, alpha, grid.offset_m, flipped), q_seed, opts)
                if not start.ok:
                    continue
                end = tip.ik(initial_tip_pose(plane, p, alpha, grasp_back, flipped), start.q, opts)
                if end.ok:
                    found = (alpha, flipped)
                    q_seed = start.q
                    break
            if found:
                break
        if found:
            points.append(p.tolist())
            angles.append(found[0])
            flips.append(found[1])
        else:
            unreachable.append(p.tolist())
    return {
        "description": "desirable approach angles (rad, positive = from above) at points of the fruit zone",
        "offset_m": grid.offset_m,
        "points_m": points,
        "angles_rad": angles,
        "flipped": flips,
        "unreachable_points_m": unreachable,
    }


def save(calibration: dict, path: Path = DEFAULT_CALIBRATION) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(calibration, indent=1))


def load(path: Path = DEFAULT_CALIBRATION) -> ApproachCalibration:
    if not path.is_file():
        raise FileNotFoundError(f"no approach calibration at {path}; make one with `detect2grasp calibrate approach`")
    data = json.loads(path.read_text())
    return ApproachCalibration(
        np.array(data["points_m"], float), np.array(data["angles_rad"], float), np.array(data["flipped"], bool)
    )
