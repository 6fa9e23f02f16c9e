"""The failure taxonomy of the paper (Koe et al., Fig. "failure cases"), plus timeout and aborted.

One enum, used by the pipeline (what it believes went wrong), the simulator's scorer (what the ground truth
says) and the console (what the operator tags).
"""

from __future__ import annotations

import enum


class FailureCause(str, enum.Enum):
    OCCLUSION = "occlusion"
    """The tip camera lost the berry (or never found it) behind leaves or other fruit."""
    COLLISION = "collision"
    """The arm or gripper hit a stem (main stem, petiole or peduncle)."""
    WORKSPACE_LIMIT = "workspace_limit"
    """The pose the approach needed lies beyond the arm's reach or joint limits."""
    PLANNING_FAILURE = "planning_failure"
    """No collision-free joint motion to the approach pose was found."""
    DETECTION_FAILURE = "detection_failure"
    """The detector missed the berry, or stopped on something that was not it."""
    OBSTRUCTION_IN_GRIPPER = "obstruction_in_gripper"
    """A leaf or stem lies between the fingers with the berry."""
    WRONG_TARGET = "wrong_target"
    """The gripper reached a berry, but not the selected one."""
    TIMEOUT = "timeout"
    """The trial ran past its time budget."""
    ABORTED = "aborted"
    """An operator (or a script) stopped the trial."""


CAUSES: tuple[str, ...] = tuple(c.value for c in FailureCause)
