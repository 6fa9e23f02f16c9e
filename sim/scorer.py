"""The simulator's judge: from ground truth only, did a trial put the selected berry between the fingers?

Independent of what the pipeline believes. Success: at the stop the selected berry's centre lies in the
space between the open fingers, nothing else (leaf, stem, other fruit) reaches into that space, and the
robot touched no stem (main stem, petiole or peduncle) since the target was selected. Otherwise the cause
is named from what the truth shows (collision, obstruction_in_gripper, wrong_target), and only when the
truth shows nothing wrong at the gripper does it fall back on the pipeline's own cause.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from robot.description import URDF_PATH
from robot.outcomes import FailureCause
from robot.transforms import FloatArray, invert
from sim.plants import Berry
from sim.world import Contact, SimWorld, quaternion_xyzw

STEM_KINDS = ("main", "petiole", "peduncle")
"""Stems whose touch is a collision. Pedicels (a berry's own stalk, 1 mm) bend away and are not counted."""
STEM_CONTACT_TOLERANCE_M = 0.001
"""A contact counts once the robot reaches this far into the stem. pybullet also reports pairs that are merely
within its contact margin (a few tenths of a millimetre apart, not touching); a real stem yields a millimetre."""


BERRY_INTRUSION = 0.5
"""Another berry counts as between the fingers when it reaches this many of its radii into the grip space."""


@dataclass(frozen=True)
class GripSpace:
    """The space between the open fingers, in the gripper_base frame (read from the URDF)."""

    half_gap_m: float  # x: from the axis to a finger's inner face
    half_depth_m: float  # y: the fingers' half width
    z_min_m: float  # finger roots
    z_max_m: float  # finger tips

    @property
    def center_m(self) -> FloatArray:
        return np.array([0.0, 0.0, (self.z_min_m + self.z_max_m) / 2])

    @property
    def half_extents_m(self) -> FloatArray:
        return np.array([self.half_gap_m, self.half_depth_m, (self.z_max_m - self.z_min_m) / 2])


def grip_space(world: SimWorld) -> GripSpace:
    joint = world.model.joints["finger_left_joint"]
    root = ET.parse(URDF_PATH).getroot()
    link = next(el for el in root.findall("link") if el.attrib["name"] == "finger_left")
    box = link.find("collision/geometry/box")
    origin = link.find("collision/origin")
    if box is None or origin is None:
        raise ValueError("finger_left in the URDF needs a collision box with an origin")
    size = [float(v) for v in box.attrib["size"].split()]
    oz = float(origin.attrib["xyz"].split()[2])
    x_root = abs(float(joint.T_parent_joint[0, 3]))
    z_root = float(joint.T_parent_joint[2, 3]) + oz - size[2] / 2
    return GripSpace(x_root - size[0] / 2, size[1] / 2, z_root, z_root + size[2])


@dataclass(frozen=True)
class Score:
    success: bool
    cause: str | None
    final_error_m: float
    """Distance from the grasp centre to the selected berry's centre at the stop."""
    detail: str
    p_grip_berry_m: list[float]
    """The selected berry's centre in the gripper_base frame."""


def _inside(p_grip: FloatArray, space: GripSpace, slack_y_m: float) -> bool:
    local = p_grip - space.center_m
    half = space.half_extents_m + np.array([0.0, slack_y_m, 0.0])
    return bool(np.all(np.abs(local) <= half))


def _between_fingers(berry: Berry, T_grip_base: FloatArray, space: GripSpace) -> bool:
    """The berry's centre lies in the grip space (fingers a little wider than their faces: 0.4 of its radius)."""
    p_grip = (T_grip_base @ np.append(berry.center_m, 1.0))[:3]
    return _inside(p_grip, space, slack_y_m=0.4 * berry.radius_m)


def obstructions(world: SimWorld, target_id: str, space: GripSpace) -> list[str]:
    """What, besides the target, reaches into the grip space: 'leaf', a stem kind, or 'berry:<id>'."""
    c = world.client
    T = world.T_base_frame("gripper_base")
    p_center = T[:3, :3] @ space.center_m + T[:3, 3]
    quat = quaternion_xyzw(T[:3, :3])
    shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=space.half_extents_m.tolist(), physicsClientId=c)
    target = world.truth.layout.berry(target_id)
    found: list[str] = []
    try:
        for body, kind in world.truth.kinds.items():
            hits = pb.getClosestPoints(
                bodyA=-1, bodyB=body, distance=0.0, collisionShapeA=shape,
                collisionShapePositionA=p_center.tolist(), collisionShapeOrientationA=list(quat), physicsClientId=c,
            )  # fmt: skip
            if not hits:
                continue
            if kind == "berry":
                berry_id = world.truth.berry_bodies[body]
                depth = -min(float(h[8]) for h in hits)
                # A neighbour on the truss that brushes the space is pushed aside by the closing fingers;
                # one reaching in by half its radius is held with (or instead of) the target.
                if berry_id != target_id and depth >= BERRY_INTRUSION * world.truth.layout.berry(berry_id).radius_m:
                    found.append(f"berry:{berry_id}")
            elif kind == "stem":
                for hit in hits:
                    p = np.asarray(hit[6])
                    stem = world.nearest_stem(body, p)
                    near_target = np.linalg.norm(stem.p1_m - target.center_m) < 1.5 * target.radius_m
                    own_stalk = stem.kind == "pedicel" and near_target
                    if not own_stalk:
                        found.append(stem.kind)
                        break
            else:
                found.append(kind)
    finally:
        pb.removeCollisionShape(shape, physicsClientId=c)
    return found


def plucked_berry(world: SimWorld) -> str | None:
    """The berry that fingers which have just closed pluck, if any: the one whose centre lies between them, when no
    other berry, leaf or stem does (the paper: ripe fruit needs little force, so a grasp without obstruction
    plucks it). None when the grasp holds nothing or more than the one berry."""
    space = grip_space(world)
    T_grip_base = invert(world.T_base_frame("gripper_base"))
    layout = world.truth.layout
    between = [
        berry_id
        for berry_id in world.truth.berry_bodies.values()
        if _between_fingers(layout.berry(berry_id), T_grip_base, space)
    ]
    if len(between) != 1 or obstructions(world, between[0], space):
        return None
    return between[0]


def stem_contacts_since(world: SimWorld, since_s: float) -> list[Contact]:
    """The robot's contacts with stems (``STEM_KINDS``) deeper than the tolerance, from ``since_s`` on."""
    return [
        c
        for c in world.contacts
        if c.time_s >= since_s and c.kind in STEM_KINDS and c.penetration_m > STEM_CONTACT_TOLERANCE_M
    ]


def score(world: SimWorld, target_id: str, since_s: float, pipeline_cause: str | None) -> Score:
    """Judge the trial now (after the stop); ``since_s`` is when the target was selected."""
    target = world.truth.layout.berry(target_id)
    space = grip_space(world)
    T_grip_base = invert(world.T_base_frame("gripper_base"))
    p_grip = (T_grip_base @ np.append(target.center_m, 1.0))[:3]
    error = float(np.linalg.norm(world.T_base_frame("grasp_center")[:3, 3] - target.center_m))
    stem_contacts = stem_contacts_since(world, since_s)
    hits = sorted({c.kind for c in stem_contacts})
    between = _between_fingers(target, T_grip_base, space)
    others = obstructions(world, target_id, space)
    p_list = [round(float(v), 4) for v in p_grip]

    def fail(cause: FailureCause | str, detail: str) -> Score:
        value = cause.value if isinstance(cause, FailureCause) else cause
        return Score(False, value, error, detail, p_list)

    if hits:
        first = stem_contacts[0]
        deepest = max(c.penetration_m for c in stem_contacts)
        return fail(
            FailureCause.COLLISION,
            f"touched the plant's {', '.join(hits)} (first by {first.robot_link}, {first.time_s - since_s:.2f} s "
            f"after selection; at most {1000 * deepest:.0f} mm deep)",
        )
    plant_parts = [o for o in others if not o.startswith("berry:")]
    if between:
        if plant_parts:
            parts = ", ".join(sorted(set(plant_parts)))
            return fail(FailureCause.OBSTRUCTION_IN_GRIPPER, f"{parts} between the fingers")
        if others:
            return fail(FailureCause.WRONG_TARGET, f"another berry between the fingers too ({', '.join(others)})")
        return Score(True, None, error, "selected berry between the fingers", p_list)
    other_berries = [o for o in others if o.startswith("berry:")]
    if other_berries:
        return fail(FailureCause.WRONG_TARGET, f"reached {', '.join(other_berries)} instead")
    if pipeline_cause is not None:
        return fail(pipeline_cause, f"the pipeline stopped: {pipeline_cause}")
    if plant_parts:
        return fail(FailureCause.OBSTRUCTION_IN_GRIPPER, f"stopped on {', '.join(sorted(set(plant_parts)))}")
    return fail(FailureCause.DETECTION_FAILURE, f"stopped {error * 100:.1f} cm from the berry, nothing in the gripper")
