"""Joint controllers that move the simulated robot in simulated time within its limits.

Each controller integrates its own joint positions and velocities at the physics rate; the world then
drives the pybullet joints to those states. Nothing jumps: every change of velocity is bounded by the
acceleration limit, every speed by the speed limit, every position by the joint limits.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from robot.kinematics import ArmKinematics
from robot.limits import ArmLimits
from robot.trajectory import TrapezoidalMotion, limit_velocity_step, plan_trapezoidal
from robot.transforms import FloatArray


class Mode(enum.Enum):
    HOLD = "hold"
    TRAJECTORY = "trajectory"
    VELOCITY = "velocity"
    BRAKE = "brake"


@dataclass
class JointGroupController:
    lower: FloatArray
    upper: FloatArray
    max_velocity: FloatArray
    max_acceleration: FloatArray
    q: FloatArray
    velocity_timeout_s: float = 0.25
    qd: FloatArray = field(init=False)
    mode: Mode = field(init=False, default=Mode.HOLD)
    limit_hits: int = field(init=False, default=0)
    _motion: TrapezoidalMotion | None = field(init=False, default=None)
    _motion_t: float = field(init=False, default=0.0)
    _pending: tuple[FloatArray, float] | None = field(init=False, default=None)
    _qd_target: FloatArray = field(init=False)
    _velocity_age_s: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        self.q = np.clip(np.asarray(self.q, float), self.lower, self.upper)
        self.qd = np.zeros_like(self.q)
        self._qd_target = np.zeros_like(self.q)

    @property
    def moving(self) -> bool:
        return self.mode != Mode.HOLD or self._pending is not None

    def move_to(self, q_goal: FloatArray, speed_scale: float = 1.0) -> None:
        q_goal = np.asarray(q_goal, float)
        if q_goal.shape != self.q.shape:
            raise ValueError(f"expected {self.q.shape[0]} joint targets, got {q_goal.shape}")
        if not 0.0 < speed_scale <= 1.0:
            raise ValueError(f"speed_scale must be in (0, 1], got {speed_scale}")
        self._pending = (np.clip(q_goal, self.lower, self.upper), speed_scale)
        self._motion = None
        self.mode = Mode.BRAKE  # come to rest first, then start the planned motion

    def set_velocity(self, qd: FloatArray) -> None:
        self._pending = None
        self._motion = None
        self._qd_target = np.asarray(qd, float)
        self._velocity_age_s = 0.0
        self.mode = Mode.VELOCITY

    def retarget_velocity(self, qd: FloatArray) -> None:
        """Change the velocity target without renewing the command watchdog."""
        if self.mode == Mode.VELOCITY:
            self._qd_target = np.asarray(qd, float)

    def stop(self) -> None:
        self._pending = None
        self._motion = None
        if self.mode != Mode.HOLD:
            self.mode = Mode.BRAKE

    def step(self, dt: float) -> None:
        if self.mode == Mode.HOLD and not self.qd.any():
            return  # holding still: nothing to integrate
        if self.mode == Mode.TRAJECTORY:
            assert self._motion is not None
            self._motion_t += dt
            self.q, self.qd = self._motion.sample(self._motion_t)
            if self._motion_t >= self._motion.duration_s:
                self.q, self.qd = self._motion.q_goal.copy(), np.zeros_like(self.q)
                self._motion = None
                self.mode = Mode.HOLD
            return
        if self.mode == Mode.VELOCITY:
            self._velocity_age_s += dt
            if self._velocity_age_s > self.velocity_timeout_s:
                self.mode = Mode.BRAKE  # command watchdog, as on the real controller
        target = self._qd_target if self.mode == Mode.VELOCITY else np.zeros_like(self.q)
        qd = limit_velocity_step(self.qd, target, self.max_velocity, self.max_acceleration, dt)
        qd = self._respect_position_limits(qd, dt)
        self.q = np.clip(self.q + 0.5 * (self.qd + qd) * dt, self.lower, self.upper)
        self.qd = qd
        if self.mode == Mode.BRAKE and np.all(np.abs(self.qd) < 1e-9):
            self.qd = np.zeros_like(self.q)
            if self._pending is not None:
                goal, scale = self._pending
                self._pending = None
                self._motion = plan_trapezoidal(self.q, goal, self.max_velocity * scale, self.max_acceleration)
                self._motion_t = 0.0
                self.mode = Mode.TRAJECTORY
            else:
                self.mode = Mode.HOLD

    def _respect_position_limits(self, qd: FloatArray, dt: float) -> FloatArray:
        """Cap the speed towards a limit so the joint can still brake before reaching it."""
        to_upper = np.maximum(self.upper - self.q, 0.0)
        to_lower = np.maximum(self.q - self.lower, 0.0)
        a = self.max_acceleration
        cap_up = np.sqrt(2.0 * a * to_upper)
        cap_down = np.sqrt(2.0 * a * to_lower)
        limited = np.clip(qd, -cap_down, cap_up)
        # Never ask for more deceleration than allowed in one step.
        limited = np.clip(limited, self.qd - a * dt, self.qd + a * dt)
        if np.any(np.abs(limited - qd) > 1e-9) and self.mode == Mode.VELOCITY:
            self.limit_hits += 1
        return limited


@dataclass
class ArmController:
    """Joint motions plus Cartesian velocity of the tip in its own frame."""

    kinematics: ArmKinematics
    limits: ArmLimits
    joints: JointGroupController
    _twist: FloatArray | None = field(init=False, default=None)

    def set_tip_twist(self, twist_tip: FloatArray) -> None:
        twist = self.limits.clamp_twist(twist_tip)
        self._twist = twist
        self.joints.set_velocity(self.kinematics.tool_twist_to_joint_velocity(self.joints.q, twist))

    def move_to(self, q: FloatArray, speed_scale: float = 1.0) -> None:
        """Joint motion, slowed where needed so the tip never exceeds the TCP speed limit on the way."""
        self._twist = None
        q = np.clip(np.asarray(q, float), self.joints.lower, self.joints.upper)
        plan = plan_trapezoidal(self.joints.q, q, self.joints.max_velocity * speed_scale, self.joints.max_acceleration)
        if plan.duration_s > 0:
            peak_tip_speed = self.kinematics.tip_speed_along(self.joints.q, q) * plan.peak_speed
            if peak_tip_speed > self.limits.tcp_speed_m_s:
                speed_scale *= self.limits.tcp_speed_m_s / peak_tip_speed
        self.joints.move_to(q, speed_scale)

    def stop(self) -> None:
        self._twist = None
        self.joints.stop()

    def step(self, dt: float) -> None:
        if self._twist is not None and self.joints.mode == Mode.VELOCITY:
            # Re-resolve the twist at the current configuration so the tip keeps its commanded frame motion.
            self.joints.retarget_velocity(self.kinematics.tool_twist_to_joint_velocity(self.joints.q, self._twist))
        elif self.joints.mode != Mode.VELOCITY:
            self._twist = None
        self.joints.step(dt)
