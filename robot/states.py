"""The Detect2Grasp state machine's states and every allowed transition, in one table.

Why a table and not a library: the paper used Smach, which needs ROS. The maintained pure-Python options
(python-statemachine, transitions) would add a dependency, callbacks by naming convention and their own
threading rules, for twelve states and a dozen edges. A dict that a reader (and the console) can print, and
one ``transition`` that refuses anything not in it, says the same with nothing hidden.
"""

from __future__ import annotations

import enum


class State(str, enum.Enum):
    IDLE = "idle"
    SCAN = "scan"
    SELECT = "select"  # berries known, waiting for a target
    PLAN = "plan"
    AWAIT_APPROVAL = "await_approval"
    MOVE = "move_to_approach"
    SEARCH = "search"
    SERVO = "servo"
    GRASP = "grasp"
    DONE = "done"
    FAILED = "failed"
    RETREAT = "retreat"  # after a trial: back out of the plant, then to the pose the arm scanned from


ACTIVE = frozenset({State.SCAN, State.PLAN, State.MOVE, State.SEARCH, State.SERVO, State.GRASP, State.RETREAT})
"""States in which the robot is doing something; a stop there ends the step as aborted (in RETREAT the trial is
already over: the arm halts where it is)."""

TRANSITIONS: dict[State, frozenset[State]] = {
    State.IDLE: frozenset({State.SCAN, State.SELECT}),
    State.SCAN: frozenset({State.SELECT}),
    State.SELECT: frozenset({State.SCAN, State.PLAN}),
    State.PLAN: frozenset({State.AWAIT_APPROVAL, State.SELECT}),  # SELECT: no plan, pick another berry
    State.AWAIT_APPROVAL: frozenset({State.MOVE, State.PLAN, State.SELECT, State.IDLE}),  # approve, re-plan, reject
    State.MOVE: frozenset({State.SEARCH, State.SERVO, State.GRASP}),  # GRASP: depth-only, no tip camera
    State.SEARCH: frozenset({State.SERVO}),
    State.SERVO: frozenset({State.GRASP}),
    State.GRASP: frozenset({State.DONE}),
    State.DONE: frozenset({State.IDLE, State.SCAN, State.SELECT, State.RETREAT}),
    State.FAILED: frozenset({State.IDLE, State.SCAN, State.SELECT, State.RETREAT}),
    State.RETREAT: frozenset({State.SELECT}),
}
"""Plus, from every state but DONE and FAILED, the edge to FAILED (a failure, or a stop while active)."""


class IllegalTransition(RuntimeError):
    def __init__(self, current: State, requested: State) -> None:
        self.current, self.requested = current, requested
        allowed = ", ".join(s.value for s in sorted(allowed_from(current), key=lambda s: s.value))
        super().__init__(f"cannot go from {current.value} to {requested.value}; from {current.value}: {allowed}")


def allowed_from(state: State) -> frozenset[State]:
    edges = TRANSITIONS[state]
    return edges if state in (State.DONE, State.FAILED) else edges | {State.FAILED}


def check_transition(current: State, requested: State) -> None:
    if requested not in allowed_from(current):
        raise IllegalTransition(current, requested)
