"""Motion limits of the arm that a URDF cannot hold. Joint position and speed limits live in the URDF."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.transforms import FloatArray


@dataclass(frozen=True)
class ArmLimits:
    """Cartesian and acceleration limits; see robot/description/README.md for sources."""

    joint_acceleration_rad_s2: float = 20.0
    """The xArm SDK's joint acceleration cap (1145 deg/s^2); UFACTORY publishes none for the Lite 6."""
    tcp_speed_m_s: float = 0.5
    """Lite 6 datasheet: maximum end-effector speed."""
    tcp_acceleration_m_s2: float = 2.0
    """Conservative Cartesian acceleration for velocity commands (assumed)."""
    tcp_angular_speed_rad_s: float = 1.0
    """Cap on the tip's angular speed under Cartesian velocity control (assumed)."""

    def clamp_twist(self, twist_tip: FloatArray, scale: float = 1.0) -> FloatArray:
        """A copy of a tip twist (vx, vy, vz, wx, wy, wz) whose linear and angular parts are each scaled down, their
        directions kept, to within ``scale`` times the TCP speed limits."""
        twist = np.asarray(twist_tip, float).copy()
        if twist.shape != (6,):
            raise ValueError(f"a tip twist has 6 components (vx, vy, vz, wx, wy, wz), got shape {twist.shape}")
        for part, limit in ((slice(0, 3), self.tcp_speed_m_s), (slice(3, 6), self.tcp_angular_speed_rad_s)):
            norm = float(np.linalg.norm(twist[part]))
            if norm > scale * limit:
                twist[part] *= scale * limit / norm
        return twist


LITE6_LIMITS = ArmLimits()
