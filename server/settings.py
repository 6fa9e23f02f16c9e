"""Settings of the console server, as one typed object built by the command line or by tests."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Settings:
    backend: str = "sim"
    scene: str = "base"
    seed: int = 1
    host: str = "127.0.0.1"
    port: int = 8000
    data_dir: Path = Path("data")
    realtime: bool = True
    """Pace the simulation against the wall clock (what a person watching expects)."""
    joint_update_hz: float = 25.0
    """How often the 3D scene gets the robot's joints (the issue asks for 20 Hz or more)."""
    retreat_after_trial: bool = True
    """After each trial, back the arm out of the plant along its line of sight and return it to the pose it scanned
    from (the gripper opens first). Stoppable like a trial; the console stays busy until the arm is back."""
    token: str | None = None
    """Access token; None: a random one, kept in data_dir/token."""
    weights: Path | None = None
    """BerryNet weights for both cameras; None: the shipped default (perception/weights/berrynet.pt)."""
    hardware_config: Path | None = None
    """The real robot's devices (a TOML file, robot/hardware/backend.py), for the ``hardware`` backend."""
    base_calibration: Path | None = None
    """The base camera's calibration (``detect2grasp calibrate base-camera``), applied to every base-camera frame;
    None: the saved one in ``data_dir`` if it was made on this robot, else the pose the backend computes."""
    cloud_voxel_m: float | None = 0.005
    """The 3D view draws the scan's point cloud thinned to one point in each cube of this side, so that the views'
    overlaps are drawn once (most of what a frame costs on a weak or software-rendered GPU: ``bench/scene.py``);
    None: every point (every second pixel of each view in each direction)."""
    saved_base_calibration: bool = True
    """Without ``base_calibration``: start with ``data_dir/base_camera.json`` (the page's Calibrate camera writes it)
    when it was made on this robot (``server.calibrate_base.choose_base_calibration``)."""
