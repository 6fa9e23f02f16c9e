"""Typed errors of the robot layer. Each says what went wrong and what to do about it."""

from __future__ import annotations


class RobotError(Exception):
    """Base class of every error raised by robot/."""


class URDFError(RobotError):
    """The robot description is malformed or lacks a frame the code needs."""


class UnknownFrame(URDFError):
    def __init__(self, frame: str, known: list[str]) -> None:
        self.frame = frame
        self.known = known
        super().__init__(f"no frame named {frame!r} in the robot description; known frames: {', '.join(sorted(known))}")

    def __reduce__(self) -> tuple[type, tuple[str, list[str]]]:  # so the error crosses process boundaries
        return (type(self), (self.frame, self.known))


class JointLimitViolation(RobotError):
    """A joint target lies outside the joint's limits."""

    def __init__(self, joint: str, value_rad: float, lower_rad: float, upper_rad: float) -> None:
        self.joint, self.value_rad, self.lower_rad, self.upper_rad = joint, value_rad, lower_rad, upper_rad
        super().__init__(
            f"{joint} target {value_rad:.4f} rad is outside its limits [{lower_rad:.4f}, {upper_rad:.4f}] rad; "
            "clip the target or choose another IK solution"
        )

    def __reduce__(self) -> tuple[type, tuple[str, float, float, float]]:
        return (type(self), (self.joint, self.value_rad, self.lower_rad, self.upper_rad))


class TargetOutOfWorkspace(RobotError):
    """A tip pose is farther from the shoulder than the arm can reach."""

    def __init__(self, distance_m: float, max_reach_m: float) -> None:
        self.distance_m, self.max_reach_m = distance_m, max_reach_m
        super().__init__(
            f"target is {distance_m:.3f} m from the shoulder but the arm reaches at most {max_reach_m:.3f} m; "
            "move the base closer or pick another target"
        )

    def __reduce__(self) -> tuple[type, tuple[float, float]]:
        return (type(self), (self.distance_m, self.max_reach_m))


class ArmFault(RobotError):
    """The arm refuses commands until its fault is cleared."""


class HardwareUnavailable(RobotError):
    """A device of the real robot cannot be opened: its SDK is missing, or it does not answer."""


class CalibrationFailed(RobotError):
    """Too few usable views of the calibration ball to fit a correction; the message says what went wrong where."""


class CalibrationStopped(CalibrationFailed):
    """A calibration was stopped on request; the arm halted where it was."""
