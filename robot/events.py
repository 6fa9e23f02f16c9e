"""One event stream for everything the pipeline does: state changes, detections, plans, tip frames, outcomes.

Subscribers are plain callables; they run in the publisher's thread and must return quickly (the console
hands events to its own queues). A subscriber that raises is dropped, with its error kept for inspection,
so one broken viewer never stops the robot.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Event:
    kind: str  # "state", "scan_view", "berries", "plan", "tip_frame", "servo", "outcome", "log"
    time_s: float
    data: dict[str, Any] = field(default_factory=dict)


Subscriber = Callable[[Event], None]


class EventBus:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: list[Subscriber] = []
        self.errors: list[tuple[Subscriber, BaseException]] = []

    def subscribe(self, fn: Subscriber) -> Callable[[], None]:
        """Register ``fn``; returns a function that unsubscribes it."""
        with self._lock:
            self._subscribers.append(fn)

        def unsubscribe() -> None:
            with self._lock:
                if fn in self._subscribers:
                    self._subscribers.remove(fn)

        return unsubscribe

    @property
    def has_subscribers(self) -> bool:
        return bool(self._subscribers)

    def publish(self, event: Event) -> None:
        with self._lock:
            subscribers = list(self._subscribers)
        for fn in subscribers:
            try:
                fn(event)
            except Exception as exc:  # a viewer's bug must not stop the arm; keep it and drop the viewer
                self.errors.append((fn, exc))
                with self._lock:
                    if fn in self._subscribers:
                        self._subscribers.remove(fn)
