"""A kinematic tree read from the URDF, and forward kinematics over it.

The URDF is the one place where dimensions live; everything here is derived from it.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from robot.description import URDF_PATH
from robot.errors import UnknownFrame, URDFError
from robot.transforms import FloatArray, axis_angle_to_matrix, invert, make_transform, rpy_to_matrix

ARM_JOINTS: tuple[str, ...] = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
PAN_TILT_JOINTS: tuple[str, ...] = ("camera_pan", "camera_tilt")
FINGER_JOINTS: tuple[str, ...] = ("finger_left_joint", "finger_right_joint")


@dataclass(frozen=True)
class Joint:
    name: str
    type: str  # "revolute", "prismatic", "continuous" or "fixed"
    parent: str
    child: str
    T_parent_joint: FloatArray
    axis: FloatArray
    lower: float = -np.inf
    upper: float = np.inf
    velocity: float = np.inf  # rad/s or m/s

    @property
    def movable(self) -> bool:
        return self.type != "fixed"

    def T_parent_child(self, q: float) -> FloatArray:
        """Pose of the child frame in the parent frame at joint position ``q``."""
        if self.type in ("revolute", "continuous"):
            return self.T_parent_joint @ make_transform(axis_angle_to_matrix(self.axis, q))
        if self.type == "prismatic":
            return self.T_parent_joint @ make_transform(p=self.axis * q)
        return self.T_parent_joint


def origin_transform(el: ET.Element | None) -> FloatArray:
    """The transform of a URDF <origin> element (identity when absent)."""
    if el is None:
        return np.eye(4)
    xyz = np.array([float(v) for v in el.get("xyz", "0 0 0").split()])
    rpy = [float(v) for v in el.get("rpy", "0 0 0").split()]
    return make_transform(rpy_to_matrix(*rpy), xyz)


def _link_of(joint: ET.Element, tag: str, path: Path | str) -> str:
    el = joint.find(tag)
    if el is None or "link" not in el.attrib:
        raise URDFError(f"joint {joint.get('name')!r} in {path} has no <{tag} link=...>")
    return el.attrib["link"]


@dataclass
class RobotModel:
    """Links, joints and the tree between them, parsed from a URDF file."""

    name: str
    links: list[str]
    joints: dict[str, Joint]
    root: str
    _child_joint: dict[str, Joint] = field(default_factory=dict, repr=False)

    @classmethod
    def from_urdf(cls, path: Path | str = URDF_PATH) -> RobotModel:
        try:
            tree = ET.parse(path)
        except (ET.ParseError, OSError) as exc:
            raise URDFError(f"cannot read URDF {path}: {exc}") from exc
        root_el = tree.getroot()
        links = [el.attrib["name"] for el in root_el.findall("link")]
        joints: dict[str, Joint] = {}
        for el in root_el.findall("joint"):
            limit = el.find("limit")
            axis_el = el.find("axis")
            axis = np.array(
                [float(v) for v in (axis_el.get("xyz", "1 0 0") if axis_el is not None else "1 0 0").split()]
            )
            joint = Joint(
                name=el.attrib["name"],
                type=el.attrib["type"],
                parent=_link_of(el, "parent", path),
                child=_link_of(el, "child", path),
                T_parent_joint=origin_transform(el.find("origin")),
                axis=axis / np.linalg.norm(axis),
                lower=float(limit.get("lower", -np.inf)) if limit is not None else -np.inf,
                upper=float(limit.get("upper", np.inf)) if limit is not None else np.inf,
                velocity=float(limit.get("velocity", np.inf)) if limit is not None else np.inf,
            )
            joints[joint.name] = joint
        children = {j.child for j in joints.values()}
        roots = [name for name in links if name not in children]
        if len(roots) != 1:
            raise URDFError(f"URDF {path} must have exactly one root link, found {roots}")
        model = cls(name=root_el.attrib.get("name", ""), links=links, joints=joints, root=roots[0])
        model._child_joint = {j.child: j for j in joints.values()}
        return model

    @cached_property
    def movable_joints(self) -> list[str]:
        return [name for name, j in self.joints.items() if j.movable]

    def path_to(self, frame: str) -> list[Joint]:
        """Joints from the root down to ``frame``, root first."""
        if frame not in self.links:
            raise UnknownFrame(frame, self.links)
        chain: list[Joint] = []
        link = frame
        while link != self.root:
            joint = self._child_joint[link]
            chain.append(joint)
            link = joint.parent
        return chain[::-1]

    def forward(self, q: Mapping[str, float], frame: str) -> FloatArray:
        """``T_root_frame`` with the joints in ``q`` set (missing joints at 0)."""
        T = np.eye(4)
        for joint in self.path_to(frame):
            T = T @ joint.T_parent_child(q.get(joint.name, 0.0))
        return T

    def relative(self, q: Mapping[str, float], frame_a: str, frame_b: str) -> FloatArray:
        """``T_a_b``: the pose of frame ``b`` expressed in frame ``a``."""
        return invert(self.forward(q, frame_a)) @ self.forward(q, frame_b)

    def limits(self, names: tuple[str, ...] | list[str]) -> tuple[FloatArray, FloatArray]:
        lower = np.array([self.joints[n].lower for n in names])
        upper = np.array([self.joints[n].upper for n in names])
        return lower, upper

    def velocity_limits(self, names: tuple[str, ...] | list[str]) -> FloatArray:
        return np.array([self.joints[n].velocity for n in names])
