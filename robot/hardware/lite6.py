"""The UFACTORY Lite 6 through the xArm Python SDK (``xarm-python-sdk``), as ``robot.interfaces.Arm``.

Joint motions go to the controller's position mode (0) as one synchronised joint move, slowed so that the tip stays
under the TCP speed limit, as the simulator does. Tip twists are turned into joint velocities here, with the URDF's
kinematics, so "the tip's own frame" is ``tip_camera_optical`` whatever TCP offset the controller holds; they go out
in joint velocity mode (4), each with a lapse time: when this process stops renewing them, the arm stops. The
gripper's air valve hangs on a digital output (or on the Lite 6's own gripper port). Every SDK call that answers
with a code other than 0 raises ``ArmFault`` with the code, and ``fault()`` reports it until a command succeeds.
"""

from __future__ import annotations

import socket
import threading
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from robot.errors import ArmFault, HardwareUnavailable
from robot.interfaces import Clock, JointState
from robot.kinematics import ArmKinematics
from robot.limits import LITE6_LIMITS, ArmLimits
from robot.model import ARM_JOINTS
from robot.transforms import FloatArray

POSITION_MODE, JOINT_VELOCITY_MODE = 0, 4
"""The xArm controller's modes used here (``set_mode``)."""
READY, STOPPING = 0, 4
"""``set_state`` values: ready to move, and stop (brake, drop the motion queue)."""
IN_MOTION = 1
"""``get_state``: the arm is moving."""


@dataclass(frozen=True)
class Lite6Config:
    ip: str = "192.168.1.185"
    """The controller's address (UFactory Studio shows it)."""
    max_speed_scale: float = 0.5
    """Cap on every motion as a share of the URDF's joint speed limits and of the tip speed limit. Start low on a
    robot that has not run this code before."""
    velocity_lapse_s: float = 0.2
    """A joint velocity command holds this long unless renewed (the SDK's ``duration``); the servo renews at 30 Hz."""
    gripper: str = "cgpio:0"
    """Where the gripper's valve is: ``cgpio:N`` (controller digital output N), ``tgpio:N`` (tool output N), or
    ``lite6`` (the Lite 6 gripper port, ``open_lite6_gripper`` / ``close_lite6_gripper``)."""
    gripper_closed_level: int = 1
    """The output's level that closes the fingers (inflates the bladder)."""
    gripper_close_s: float = 0.5
    """How long the fingers take to close; with no sensor, ``gripper_closed()`` turns true this long after the
    command."""
    arrive_tolerance_rad: float = 2e-3
    """A joint move counts as under way until every joint is this close to its target or the controller says it
    moves: its state lags the command by a report or two."""

    def __post_init__(self) -> None:
        if not 0 < self.max_speed_scale <= 1:
            raise ValueError(f"max_speed_scale is a share of the limits, in (0, 1]; got {self.max_speed_scale}")
        if self.velocity_lapse_s <= 0:
            raise ValueError(
                f"velocity_lapse_s must be above 0 (0 would let a velocity run on); got {self.velocity_lapse_s}"
            )
        kind, _, number = self.gripper.partition(":")
        if not (self.gripper == "lite6" or (kind in ("cgpio", "tgpio") and number.isdigit())):
            raise ValueError(f"gripper is 'cgpio:N', 'tgpio:N' or 'lite6'; got {self.gripper!r}")
        if self.gripper_closed_level not in (0, 1):
            raise ValueError(f"gripper_closed_level is 0 or 1; got {self.gripper_closed_level}")


class XArmLike(Protocol):
    """The part of the SDK's ``xarm.wrapper.XArmAPI`` this adapter calls (tests drive a double of it)."""

    @property
    def connected(self) -> bool: ...

    @property
    def error_code(self) -> int: ...

    @property
    def warn_code(self) -> int: ...

    def motion_enable(self, enable: bool = True) -> Any: ...

    def set_mode(self, mode: int = 0) -> Any: ...

    def set_state(self, state: int = 0) -> Any: ...

    def get_state(self) -> tuple[int, int]: ...

    def get_joint_states(self, is_radian: bool | None = None) -> tuple[int, list[list[float]]]: ...

    def set_servo_angle(
        self, *, angle: list[float], speed: float, mvacc: float, is_radian: bool, wait: bool
    ) -> Any: ...

    def vc_set_joint_velocity(self, speeds: list[float], is_radian: bool, is_sync: bool, duration: float) -> Any: ...

    def set_cgpio_digital(self, ionum: int, value: int) -> Any: ...

    def set_tgpio_digital(self, ionum: int, value: int) -> Any: ...

    def open_lite6_gripper(self) -> Any: ...

    def close_lite6_gripper(self) -> Any: ...

    def disconnect(self) -> Any: ...


def connect_xarm(ip: str) -> XArmLike:
    """Open the SDK's connection to the controller at ``ip``, in radians."""
    try:
        from xarm.wrapper import XArmAPI
    except ImportError as exc:
        raise HardwareUnavailable(
            "the xArm SDK is not installed: pip install 'detect2grasp[hardware]' (or xarm-python-sdk)"
        ) from exc
    api = XArmAPI(ip, is_radian=True, do_not_open=True)
    unreachable = (
        f"no Lite 6 controller answers at {ip}: check its power, its cable and its address (in UFactory Studio)"
    )
    default_timeout = socket.getdefaulttimeout()
    try:
        api.connect()
    except Exception as exc:  # the SDK raises a bare Exception when the socket does not open
        raise HardwareUnavailable(f"{unreachable} ({exc})") from exc
    finally:
        # The SDK sets a 1 s default timeout for every socket the process makes afterwards; blocking pipes and
        # sockets elsewhere (the simulator's, a web server's) then time out as if their peer had gone.
        socket.setdefaulttimeout(default_timeout)
    if not api.connected:
        raise HardwareUnavailable(unreachable)
    return api


def sdk_code(answer: Any) -> int:
    """The SDK answers a code, or a tuple whose first item is the code."""
    return int(answer[0] if isinstance(answer, (tuple, list)) else answer)


class Lite6Arm:
    def __init__(
        self,
        api: XArmLike,
        config: Lite6Config,
        clock: Clock,
        kinematics: ArmKinematics | None = None,
        limits: ArmLimits = LITE6_LIMITS,
    ) -> None:
        self.api, self.config, self.clock, self.limits = api, config, clock, limits
        self.kinematics = kinematics if kinematics is not None else ArmKinematics.default()
        self._lock = threading.RLock()  # the pipeline's thread commands; a console request may stop meanwhile
        self._mode: int | None = None
        self._ready = False
        self._stopped = False
        self._target: FloatArray | None = None
        self._velocity_until: float | None = None
        self._closed_since: float | None = None
        self._refused: str | None = None
        self._check(api.motion_enable(True), "enable its motors")

    @classmethod
    def connect(cls, config: Lite6Config, clock: Clock) -> Lite6Arm:
        api = connect_xarm(config.ip)
        try:
            return cls(api, config, clock)
        except ArmFault:  # its motors would not enable: let go of the connection, say why
            api.disconnect()
            raise

    def close(self) -> None:
        self.stop()
        self.api.disconnect()

    # ---------------------------------------------------------------- helpers
    def _check(self, answer: Any, what: str) -> None:
        code = sdk_code(answer)
        if code != 0:
            self._refused = (
                f"the Lite 6 refused to {what} (SDK code {code}; controller error {self.api.error_code}, "
                f"warning {self.api.warn_code})"
            )
            raise ArmFault(self._refused)
        self._refused = None

    def _enter(self, mode: int) -> None:
        if self._mode != mode or not self._ready:
            if self._stopped:  # after a stop, as the SDK's own emergency_stop does: motors on, then ready
                self._check(self.api.motion_enable(True), "enable its motors")
                self._stopped = False
            self._check(self.api.set_mode(mode), f"enter mode {mode}")
            self._check(self.api.set_state(READY), "get ready to move")
            self._mode, self._ready = mode, True

    # ---------------------------------------------------------------- Arm
    def joint_state(self) -> JointState:
        answer = self.api.get_joint_states(is_radian=True)
        code = sdk_code(answer)
        if code != 0:
            raise ArmFault(f"the Lite 6 did not report its joints (SDK code {code})")
        position, velocity = answer[1][0], answer[1][1]
        return JointState(
            ARM_JOINTS, np.asarray(position[:6], float), np.asarray(velocity[:6], float), self.clock.now()
        )

    def move_to_joints(self, q_rad: FloatArray, speed_scale: float = 1.0) -> None:
        kin = self.kinematics
        q = kin.joint_targets(q_rad)
        q_now = self.joint_state().positions_rad
        scale = min(max(speed_scale, 0.0), 1.0) * self.config.max_speed_scale
        speed = scale * float(np.min(kin.velocity_limits))  # of the joint that moves farthest: the move is synchronised
        span, tip_per_path = float(np.max(np.abs(q - q_now))), kin.tip_speed_along(q_now, q)
        if span > 0 and tip_per_path > 0:  # path rate = speed / span; the tip's peak speed = that times tip_per_path
            speed = min(speed, self.config.max_speed_scale * self.limits.tcp_speed_m_s * span / tip_per_path)
        with self._lock:
            self._velocity_until = None
            self._enter(POSITION_MODE)
            self._check(
                self.api.set_servo_angle(
                    angle=[float(v) for v in q],
                    speed=speed,
                    mvacc=self.limits.joint_acceleration_rad_s2,
                    is_radian=True,
                    wait=False,
                ),
                "start a joint motion",
            )
            self._target = q

    def set_tip_velocity(self, twist_tip: FloatArray) -> None:
        cap = self.config.max_speed_scale
        twist = self.limits.clamp_twist(twist_tip, cap)
        qd = self.kinematics.tool_twist_to_joint_velocity(self.joint_state().positions_rad, twist)
        over = float(np.max(np.abs(qd) / (cap * self.kinematics.velocity_limits)))
        if over > 1:
            qd /= over  # the same direction, within every joint's limit
        with self._lock:
            self._target = None
            self._enter(JOINT_VELOCITY_MODE)
            lapse = self.config.velocity_lapse_s
            self._check(
                self.api.vc_set_joint_velocity([float(v) for v in qd], is_radian=True, is_sync=True, duration=lapse),
                "take a joint velocity",
            )
            self._velocity_until = self.clock.now() + lapse if np.any(qd != 0) else None

    def stop(self) -> None:
        """Brake at the controller's limits and drop its queue; the next command makes it ready again. Never
        raises: a refusal shows in ``fault()``."""
        with self._lock:
            self._target, self._velocity_until = None, None
            answers = []
            if self._mode == JOINT_VELOCITY_MODE and self._ready:
                answers.append(self.api.vc_set_joint_velocity([0.0] * 6, is_radian=True, is_sync=True, duration=0))
            answers.append(self.api.set_state(STOPPING))
            self._ready, self._stopped = False, True
            if any(sdk_code(a) != 0 for a in answers):
                self._refused = f"the Lite 6 did not take the stop (SDK codes {[sdk_code(a) for a in answers]})"

    def _set_gripper(self, closed: bool) -> None:
        kind, _, number = self.config.gripper.partition(":")
        level = self.config.gripper_closed_level if closed else 1 - self.config.gripper_closed_level
        if kind == "lite6":
            answer = self.api.close_lite6_gripper() if closed else self.api.open_lite6_gripper()
        elif kind == "cgpio":
            answer = self.api.set_cgpio_digital(int(number), level)
        else:
            answer = self.api.set_tgpio_digital(int(number), level)
        self._check(answer, "close the gripper" if closed else "open the gripper")
        self._closed_since = self.clock.now() if closed else None

    def open_gripper(self) -> None:
        self._set_gripper(False)

    def close_gripper(self) -> None:
        self._set_gripper(True)

    def gripper_closed(self) -> bool:
        since = self._closed_since
        return since is not None and self.clock.now() - since >= self.config.gripper_close_s

    def is_moving(self) -> bool:
        answer = self.api.get_state()
        if sdk_code(answer) == 0 and answer[1] == IN_MOTION:
            return True
        if self._velocity_until is not None and self.clock.now() < self._velocity_until:
            return True
        target = self._target
        if target is not None:
            if np.max(np.abs(self.joint_state().positions_rad - target)) > self.config.arrive_tolerance_rad:
                return True
            self._target = None
        return False

    def fault(self) -> str | None:
        if not self.api.connected:
            return f"the Lite 6 controller at {self.config.ip} is not connected"
        if self.api.error_code:
            return (
                f"the Lite 6 controller reports error {self.api.error_code} (UFACTORY's controller error codes); "
                "clear it in UFactory Studio before the next command"
            )
        return self._refused
