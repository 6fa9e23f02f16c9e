"""Self-collision and base-collision checks for planned arm motions, from the URDF's collision geometry.

Moving links (link1 .. the fingers) are capsules: a URDF cylinder becomes the capsule on its axis, a box
the capsule along its longest side with the radius of its cross-section's circumscribed circle (never
smaller than the box). The robot's own base (chassis, arm pedestal, camera mast and head) keeps its boxes.
A configuration is in collision when two parts that are not neighbours in the chain, or a moving part and
the base, come closer than ``margin_m``. The plant is not modelled (its occupancy is unknown, as in the paper).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robot.description import URDF_PATH
from robot.model import ARM_JOINTS, Joint, RobotModel, origin_transform
from robot.transforms import FloatArray, axis_angle_to_matrices

CHAIN_INDEX: dict[str, int] = {
    "link1": 1, "link2": 2, "link3": 3, "link4": 4, "link5": 5, "link6": 5,
    "distal_link": 6, "gripper_base": 6, "finger_left": 6, "finger_right": 6,
}  # fmt: skip
"""Order along the arm; parts rigidly joined share an index. Parts fewer than ``MIN_CHAIN_GAP`` apart are not
checked against each other: the Lite 6's wrist (links 4-6) is compact, its housings nest by design (the flange,
link6, counts as part of the wrist housing)."""
MIN_CHAIN_GAP = 3
BASE_LINKS = ("base_link", "link_base", "camera_mast", "pan_link", "tilt_link", "base_camera_link")
NEIGHBOURS_OF_BASE = {"link_base": ("link1", "link2"), "base_link": ("link1",)}
"""Pairs that touch by design (the shoulder sits on the pedestal, the pedestal on the chassis)."""


@dataclass(frozen=True)
class Capsule:
    link: str
    a_m: FloatArray  # end points in the link frame
    b_m: FloatArray
    radius_m: float


@dataclass(frozen=True)
class Box:
    link: str
    T_link_box: FloatArray
    half_extents_m: FloatArray


@dataclass(frozen=True)
class CollisionReport:
    free: bool
    min_distance_m: float
    pair: tuple[str, str] | None  # the closest (or colliding) pair
    at_fraction: float | None = None  # where along a path, 0..1


def _segment_distance(p1: FloatArray, q1: FloatArray, p2: FloatArray, q2: FloatArray) -> float:
    """Shortest distance between segments p1-q1 and p2-q2 (Ericson, Real-Time Collision Detection, 5.1.9)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    if a <= 1e-12 and e <= 1e-12:
        return float(np.linalg.norm(r))
    if a <= 1e-12:
        s, t = 0.0, float(np.clip(f / e, 0.0, 1.0))
    else:
        c = float(d1 @ r)
        if e <= 1e-12:
            s, t = float(np.clip(-c / a, 0.0, 1.0)), 0.0
        else:
            b = float(d1 @ d2)
            denom = a * e - b * b
            s = float(np.clip((b * f - c * e) / denom, 0.0, 1.0)) if denom > 1e-12 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t, s = 0.0, float(np.clip(-c / a, 0.0, 1.0))
            elif t > 1.0:
                t, s = 1.0, float(np.clip((b - c) / a, 0.0, 1.0))
    return float(np.linalg.norm(p1 + d1 * s - (p2 + d2 * t)))


def _segment_box_distance(a: FloatArray, b: FloatArray, T_box: FloatArray, half: FloatArray) -> float:
    """Distance from a segment to a solid oriented box (sampled along the segment every 5 mm)."""
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.005)) + 1)
    pts = a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]
    local = (pts - T_box[:3, 3]) @ T_box[:3, :3]
    outside = np.maximum(np.abs(local) - half, 0.0)
    return float(np.min(np.linalg.norm(outside, axis=1)))


class CollisionModel:
    def __init__(self, model: RobotModel, capsules: list[Capsule], boxes: list[Box], margin_m: float = 0.01) -> None:
        self.model = model
        self.capsules = capsules
        self.boxes = boxes
        self.margin_m = margin_m
        self._order = self._joint_order()
        self._pairs = self._pair_list()

    @classmethod
    def from_urdf(
        cls, model: RobotModel | None = None, path: Path = URDF_PATH, margin_m: float = 0.01
    ) -> CollisionModel:
        model = model or RobotModel.from_urdf(path)
        capsules: list[Capsule] = []
        boxes: list[Box] = []
        for link_el in ET.parse(path).getroot().findall("link"):
            name = link_el.attrib["name"]
            if name not in CHAIN_INDEX and name not in BASE_LINKS:
                continue
            for col in link_el.findall("collision"):
                T = origin_transform(col.find("origin"))
                geom = col.find("geometry")
                if geom is None:
                    continue
                cyl, box = geom.find("cylinder"), geom.find("box")
                if cyl is not None:
                    r, length = float(cyl.attrib["radius"]), float(cyl.attrib["length"])
                    axis = T[:3, 2] * length / 2
                    capsules.append(Capsule(name, T[:3, 3] - axis, T[:3, 3] + axis, r))
                elif box is not None:
                    size = np.array([float(v) for v in box.attrib["size"].split()])
                    if name in BASE_LINKS:
                        boxes.append(Box(name, T, size / 2))
                    else:
                        k = int(np.argmax(size))
                        others = np.delete(size, k)
                        axis = T[:3, k] * (size[k] / 2 - min(others) / 2)
                        capsules.append(Capsule(name, T[:3, 3] - axis, T[:3, 3] + axis, float(np.hypot(*others) / 2)))
        return cls(model, capsules, boxes, margin_m)

    def _joint_order(self) -> list:
        """Joints sorted so that every parent frame is computed before its children."""
        joints = list(self.model.joints.values())
        done = {self.model.root}
        ordered = []
        while joints:
            rest = []
            for j in joints:
                if j.parent in done:
                    ordered.append(j)
                    done.add(j.child)
                else:
                    rest.append(j)
            if len(rest) == len(joints):
                break
            joints = rest
        return ordered

    def _pair_list(self) -> list[tuple[int, int, bool]]:
        """The parts that may collide, in a fixed order (ties name the first pair): (capsule index, capsule or box
        index, whether the second is a box). Each moving capsule against the moving capsules after it at least
        ``MIN_CHAIN_GAP`` apart in the chain, then the base's capsules, then the base's boxes, bar the neighbours
        that touch by design."""
        pairs = []
        moving = [i for i, c in enumerate(self.capsules) if c.link in CHAIN_INDEX]
        for k, i in enumerate(moving):
            ci = self.capsules[i]
            for j in moving[k + 1 :]:
                if abs(CHAIN_INDEX[ci.link] - CHAIN_INDEX[self.capsules[j].link]) >= MIN_CHAIN_GAP:
                    pairs.append((i, j, False))
            for j, cj in enumerate(self.capsules):
                if cj.link not in CHAIN_INDEX and ci.link not in NEIGHBOURS_OF_BASE.get(cj.link, ()):
                    pairs.append((i, j, False))
            for j, box in enumerate(self.boxes):
                if ci.link not in NEIGHBOURS_OF_BASE.get(box.link, ()):
                    pairs.append((i, j, True))
        return pairs

    def _pair_name(self, i: int, j: int, is_box: bool) -> tuple[str, str]:
        return (self.capsules[i].link, (self.boxes[j] if is_box else self.capsules[j]).link)

    def link_poses(self, q_arm: FloatArray, q_other: dict[str, float] | None = None) -> dict[str, FloatArray]:
        q = dict(q_other or {})
        q.update(zip(ARM_JOINTS, (float(v) for v in q_arm), strict=True))
        poses = {self.model.root: np.eye(4)}
        for j in self._order:
            poses[j.child] = poses[j.parent] @ j.T_parent_child(q.get(j.name, 0.0))
        return poses

    def check(self, q_arm: FloatArray, q_other: dict[str, float] | None = None) -> CollisionReport:
        """Closest approach between parts that may collide, at one configuration."""
        poses = self.link_poses(q_arm, q_other)
        ends = []
        for c in self.capsules:
            R, t = poses[c.link][:3, :3], poses[c.link][:3, 3]
            ends.append((R @ c.a_m + t, R @ c.b_m + t))
        box_poses = [poses[box.link] @ box.T_link_box for box in self.boxes]
        best, pair = np.inf, None
        for i, j, is_box in self._pairs:
            ci = self.capsules[i]
            if is_box:
                box = self.boxes[j]
                d = _segment_box_distance(*ends[i], box_poses[j], box.half_extents_m) - ci.radius_m
            else:
                d = _segment_distance(*ends[i], *ends[j]) - ci.radius_m - self.capsules[j].radius_m
            if d < best:
                best, pair = d, (i, j, is_box)
        return CollisionReport(
            bool(best >= self.margin_m), float(best), None if pair is None else self._pair_name(*pair)
        )

    def check_path(
        self,
        q_start: FloatArray,
        q_goal: FloatArray,
        q_other: dict[str, float] | None = None,
        step_rad: float = 0.05,
        leaving: bool = False,
    ) -> CollisionReport:
        """The straight joint-space path (what the trapezoidal motions follow), sampled every ``step_rad``.

        ``leaving``: the start may lie inside the margin, not touching (where a servo under the canopy can leave
        the elbow), if the clearance only grows until the path is outside the margin; from there on, the margin
        holds as usual."""
        samples = joint_path(q_start, q_goal, step_rad)
        fractions = np.linspace(0.0, 1.0, len(samples))
        distances, pairs = self.distances_many(samples, q_other)
        closest = CollisionReport(True, np.inf, None)
        escaping, previous = leaving, 0.0
        for s, d, pair in zip(fractions, distances, pairs, strict=True):
            free = bool(d >= self.margin_m)
            if not free and escaping and d > 0.0 and d >= previous:
                previous = float(d)
                continue
            escaping = False
            if not free:
                return CollisionReport(False, float(d), pair, float(s))
            if d < closest.min_distance_m:
                closest = CollisionReport(True, float(d), pair, float(s))
        return closest

    def distances_many(
        self, Q_arm: FloatArray, q_other: dict[str, float] | None = None
    ) -> tuple[FloatArray, list[tuple[str, str] | None]]:
        """``check``'s closest approach and pair at each row of ``Q_arm`` (N, 6), computed as arrays."""
        Q = np.asarray(Q_arm, float).reshape(-1, 6)
        n = len(Q)
        poses = self._link_poses_many(Q, q_other)
        ends = [self._ends(c, poses) for c in self.capsules]
        box_poses = [poses[box.link][0] @ box.T_link_box for box in self.boxes]  # the base does not move with the arm
        if not self._pairs:
            return np.full(n, np.inf), [None] * n
        columns = []
        for i, j, is_box in self._pairs:
            ci = self.capsules[i]
            if is_box:
                box = self.boxes[j]
                columns.append(_segment_box_distances(*ends[i], box_poses[j], box.half_extents_m) - ci.radius_m)
            else:
                columns.append(segment_distances(*ends[i], *ends[j]) - ci.radius_m - self.capsules[j].radius_m)
        D = np.stack(columns, axis=1)
        k = np.argmin(D, axis=1)
        return D[np.arange(n), k], [self._pair_name(*self._pairs[i]) for i in k]

    def capsule_ends_many(
        self, Q_arm: FloatArray, q_other: dict[str, float] | None = None, links: tuple[str, ...] | None = None
    ) -> list[tuple[Capsule, FloatArray, FloatArray]]:
        """Each capsule (of ``links``, default all) with its end points in the base frame at every row of ``Q_arm``
        (N, 6): (capsule, (N, 3), (N, 3))."""
        poses = self._link_poses_many(np.asarray(Q_arm, float).reshape(-1, 6), q_other)
        return [(c, *self._ends(c, poses)) for c in self.capsules if links is None or c.link in links]

    def _link_poses_many(self, Q: FloatArray, q_other: dict[str, float] | None) -> dict[str, FloatArray]:
        """Every link's pose at each row of ``Q`` (N, 6): (N, 4, 4) per link."""
        fixed = dict(q_other or {})
        column = {name: i for i, name in enumerate(ARM_JOINTS)}
        poses: dict[str, FloatArray] = {self.model.root: np.broadcast_to(np.eye(4), (len(Q), 4, 4))}
        for j in self._order:
            if j.name in column and j.movable:
                poses[j.child] = poses[j.parent] @ _joint_transforms(j, Q[:, column[j.name]])
            else:
                poses[j.child] = poses[j.parent] @ j.T_parent_child(fixed.get(j.name, 0.0))
        return poses

    @staticmethod
    def _ends(c: Capsule, poses: dict[str, FloatArray]) -> tuple[FloatArray, FloatArray]:
        R, t = poses[c.link][:, :3, :3], poses[c.link][:, :3, 3]
        return R @ c.a_m + t, R @ c.b_m + t


def joint_path(q_start: FloatArray, q_goal: FloatArray, step_rad: float) -> FloatArray:
    """The straight joint-space path (what the trapezoidal motions follow), sampled at most ``step_rad`` apart in
    every joint, ends included: (N, 6)."""
    q0, q1 = np.asarray(q_start, float), np.asarray(q_goal, float)
    n = max(2, int(np.ceil(np.max(np.abs(q1 - q0)) / step_rad)) + 1)
    return q0 + np.linspace(0.0, 1.0, n)[:, None] * (q1 - q0)


def _joint_transforms(joint: Joint, q: FloatArray) -> FloatArray:
    """``joint.T_parent_child`` at each of N positions: (N, 4, 4)."""
    M = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
    if joint.type == "prismatic":
        M[:, :3, 3] = q[:, None] * joint.axis
    else:
        M[:, :3, :3] = axis_angle_to_matrices(joint.axis, q)
    return joint.T_parent_joint @ M


def segment_distances(p1: FloatArray, q1: FloatArray, p2: FloatArray, q2: FloatArray) -> FloatArray:
    """``_segment_distance`` for N pairs of segments (each end point (N, 3))."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e = np.einsum("ni,ni->n", d1, d1), np.einsum("ni,ni->n", d2, d2)
    f, c, b = np.einsum("ni,ni->n", d2, r), np.einsum("ni,ni->n", d1, r), np.einsum("ni,ni->n", d1, d2)
    short1, short2 = a <= 1e-12, e <= 1e-12
    a_, e_ = np.where(short1, 1.0, a), np.where(short2, 1.0, e)
    denom = a * e - b * b
    s = np.where(denom > 1e-12, np.clip((b * f - c * e) / np.where(denom > 1e-12, denom, 1.0), 0.0, 1.0), 0.0)
    t = (b * s + f) / e_
    low, high = t < 0.0, t > 1.0
    s = np.where(low, np.clip(-c / a_, 0.0, 1.0), np.where(high, np.clip((b - c) / a_, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    # The degenerate cases: a point against a segment, or two points.
    s = np.where(short1, 0.0, np.where(short2, np.clip(-c / a_, 0.0, 1.0), s))
    t = np.where(short1, np.where(short2, 0.0, np.clip(f / e_, 0.0, 1.0)), np.where(short2, 0.0, t))
    return np.linalg.norm(p1 + d1 * s[:, None] - (p2 + d2 * t[:, None]), axis=1)


def _segment_box_distances(a: FloatArray, b: FloatArray, T_box: FloatArray, half: FloatArray) -> FloatArray:
    """``_segment_box_distance`` for N segments (end points (N, 3)) against one box. The segments are one capsule
    at N poses; rounding can still give them sample counts one apart, so each count is sampled as the scalar
    version samples it."""
    counts = np.maximum(2, np.ceil(np.linalg.norm(b - a, axis=1) / 0.005).astype(int) + 1)
    out = np.empty(len(a))
    for n in np.unique(counts):
        rows = counts == n
        pts = a[rows, None, :] + (b - a)[rows, None, :] * np.linspace(0.0, 1.0, n)[None, :, None]
        local = (pts - T_box[:3, 3]) @ T_box[:3, :3]
        outside = np.maximum(np.abs(local) - half, 0.0)
        out[rows] = np.min(np.linalg.norm(outside, axis=2), axis=1)
    return out
