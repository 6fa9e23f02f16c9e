"""Stalks the scan implies: where the arm should not go although no camera saw a stem there.

A tomato hangs on its pedicel from its truss's rachis, a few centimetres above the fruit, and the truss hangs on
its peduncle from the main stem. The base camera rarely sees those stalks (thin, and mostly behind leaves), but it
sees the berries. So every berry the scan found stands for a stalk: a vertical segment from its centre up to
``rise_m`` above it, of radius ``radius_m``. The planner keeps the arm from ``ARM_LINKS`` off those segments on
the motion to the initial pose and along the servo's line (``PlanningConfig.avoid_stalks``). Berries near the
target are left out: they hang on the target's own truss, which the fingers must reach into anyway.

Pure functions over numpy arrays; the robot's capsules come from ``CollisionModel.capsule_ends_many``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from robot.collision import CHAIN_INDEX, CollisionModel, segment_distances
from robot.transforms import FloatArray

ARM_LINKS = tuple(link for link, index in CHAIN_INDEX.items() if index >= 3)
"""The links that reach into the plant: from the forearm (link3) out to the fingers."""


@dataclass(frozen=True)
class Stalks:
    """Vertical segments ``p0_m[i]`` to ``p1_m[i]`` (base frame), each a stalk of ``radius_m``."""

    p0_m: FloatArray  # (M, 3)
    p1_m: FloatArray  # (M, 3)
    radius_m: float

    def __len__(self) -> int:
        return len(self.p0_m)

    @property
    def segments_m(self) -> FloatArray:
        """(M, 2, 3): each stalk's two ends."""
        return np.stack([self.p0_m, self.p1_m], axis=1)


def stalks_above(
    berry_centers_m: Iterable[FloatArray],
    p_target_m: FloatArray,
    rise_m: float,
    radius_m: float,
    exclude_within_m: float,
) -> Stalks:
    """The stalk above each berry centre (base frame, z up), but for those within ``exclude_within_m`` of the
    target (its own truss)."""
    target = np.asarray(p_target_m, float)
    centers = np.array([np.asarray(c, float) for c in berry_centers_m]).reshape(-1, 3)
    keep = np.linalg.norm(centers - target, axis=1) > exclude_within_m
    p0 = centers[keep]
    return Stalks(p0, p0 + np.array([0.0, 0.0, rise_m]), radius_m)


def arm_clearance_m(
    collisions: CollisionModel,
    Q_arm: FloatArray,
    stalks: Stalks,
    links: tuple[str, ...] = ARM_LINKS,
    q_other: dict[str, float] | None = None,
) -> float:
    """The smallest gap between the surfaces of the arm's capsules (``links``) and of the stalks over every row
    of ``Q_arm`` (N, 6); inf with no stalks."""
    if len(stalks) == 0:
        return float("inf")
    Q = np.asarray(Q_arm, float).reshape(-1, 6)
    m = len(stalks)
    best = float("inf")
    for capsule, a, b in collisions.capsule_ends_many(Q, q_other, links):
        # Every sample's capsule against every stalk: N x M pairs of segments.
        d = segment_distances(
            np.repeat(a, m, axis=0), np.repeat(b, m, axis=0), np.tile(stalks.p0_m, (len(Q), 1)),
            np.tile(stalks.p1_m, (len(Q), 1)),
        )  # fmt: skip
        best = min(best, float(d.min()) - capsule.radius_m - stalks.radius_m)
    return best
