"""The pybullet world: ground, tunnel, a row of procedurally grown plants, and the robot from its URDF.

The world advances only in simulated time (``step``). Ground truth (berry ids and poses, contacts)
is exposed here for the simulator, the snapshot tool and the scorer; the pipeline sees only the
backend in sim/backend.py, which implements robot/'s interfaces.
"""

from __future__ import annotations

import bisect
import contextlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import pybullet as pb

from perception.camera import Intrinsics
from robot.base_calibration import BALL_RADIUS_M
from robot.description import URDF_PATH
from robot.kinematics import ArmKinematics
from robot.limits import LITE6_LIMITS, ArmLimits
from robot.model import ARM_JOINTS, FINGER_JOINTS, PAN_TILT_JOINTS, RobotModel
from robot.transforms import FloatArray, invert, make_transform, matrix_to_rpy, rpy_to_matrix
from sim.config import SceneConfig
from sim.meshes import Mesh, calyx, ellipse, ellipsoid, prism, tiled_rectangle
from sim.motion import ArmController, JointGroupController, Mode
from sim.plants import STEM_GREEN, Leaf, PlantLayout, Stem, grow_row

HOME_Q = np.array([math.pi / 2, -0.7, 0.6, 0.0, 1.3, 0.0])
"""Arm rest pose: folded above the base, tip camera level and looking at the row from ~35 cm before the fruit."""
PAN_TILT_ACCELERATION_RAD_S2 = 10.0
FINGER_ACCELERATION_M_S2 = 2.0
GROUP_ROBOT, GROUP_PLANT, GROUP_LEAF = 1, 2, 4
"""Collision groups: the plant and its leaves collide with the robot only, never with each other."""


LEAF_REST_M_S = 1e-5
LEAF_REST_RAD_S = 1e-4
"""Below these speeds a leaf counts as at rest (settled leaves read about 1e-14)."""


@dataclass(frozen=True)
class Contact:
    time_s: float
    robot_link: str
    kind: str  # "main", "petiole", "peduncle", "pedicel", "leaf", "berry", "ground"
    object_id: str
    normal_force_n: float
    penetration_m: float = 0.0
    """How far the robot reaches into the object (the arm is driven kinematically, so it can pass through)."""


BALL_RED = (0.80, 0.16, 0.10)
"""The calibration ball's colour: a ripe cherry tomato's red."""
CONTACT_HORIZON_S = 600.0
"""Contacts are kept for this long in simulated time, far longer than any trial (the scorer reads back to the
selection): a grazing arm records thousands a trial, and a day in the console would keep them all."""
CONTACT_PRUNE_AT = 50_000
"""Older contacts are only looked for once this many are kept."""


@dataclass
class WorldTruth:
    """What only the simulator and the scorer may read."""

    layout: PlantLayout
    berry_bodies: dict[int, str] = field(default_factory=dict)  # body id -> berry id
    kinds: dict[int, str] = field(default_factory=dict)  # body id -> kind
    T_camera_error: FloatArray = field(default_factory=lambda: np.eye(4))
    """T_true_believed of the base camera: the extrinsic calibration error."""
    pan_tilt_offset_rad: FloatArray = field(default_factory=lambda: np.zeros(2))
    picked: list[str] = field(default_factory=list)
    """Berries plucked and dropped into the harvest bin, in order: gone from the world."""


def quaternion_xyzw(R: FloatArray) -> list[float]:
    """pybullet's (x, y, z, w) quaternion of a rotation matrix."""
    return list(pb.getQuaternionFromEuler(matrix_to_rpy(R)))


def _cylinder_pose(stem: Stem) -> tuple[FloatArray, list[float], float]:
    d = stem.p1_m - stem.p0_m
    length = float(np.linalg.norm(d))
    z = d / max(length, 1e-9)
    x = np.cross(z, [0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z])
    return (stem.p0_m + stem.p1_m) / 2, quaternion_xyzw(R), length


class SimWorld:
    """A seeded, reproducible pybullet world with the Detect2Grasp robot in a tomato row."""

    def __init__(self, scene: SceneConfig, seed: int = 0, limits: ArmLimits = LITE6_LIMITS) -> None:
        self.scene = scene
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.dt = 1.0 / scene.physics_rate_hz
        self.time_s = 0.0
        self.model = RobotModel.from_urdf()
        self.kinematics = ArmKinematics(self.model)
        self.limits = limits
        self.client = pb.connect(pb.DIRECT)
        pb.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=self.client)
        pb.setTimeStep(self.dt, physicsClientId=self.client)
        pb.setGravity(0, 0, -9.81, physicsClientId=self.client)
        self._build_ground()
        self.robot = pb.loadURDF(
            str(URDF_PATH), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=self.client
        )
        self.joint_index = {
            pb.getJointInfo(self.robot, j, physicsClientId=self.client)[1].decode(): j
            for j in range(pb.getNumJoints(self.robot, physicsClientId=self.client))
        }
        self.link_name = {
            j: pb.getJointInfo(self.robot, j, physicsClientId=self.client)[12].decode()
            for j in self.joint_index.values()
        }
        self.link_name[-1] = "base_link"
        for j in self.joint_index.values():  # we drive the joints ourselves; no motor fights us
            pb.setJointMotorControl2(self.robot, j, pb.VELOCITY_CONTROL, force=0, physicsClientId=self.client)
        for j in [-1, *self.joint_index.values()]:
            pb.setCollisionFilterGroupMask(self.robot, j, GROUP_ROBOT, -1, physicsClientId=self.client)
            pb.changeDynamics(
                self.robot, j, activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=self.client
            )
        lower, upper = self.model.limits(ARM_JOINTS)
        self.arm = ArmController(
            self.kinematics,
            limits,
            JointGroupController(
                lower, upper, self.model.velocity_limits(ARM_JOINTS),
                np.full(6, limits.joint_acceleration_rad_s2), HOME_Q.copy(),
            ),
        )  # fmt: skip
        pl, pu = self.model.limits(PAN_TILT_JOINTS)
        self.pan_tilt = JointGroupController(
            pl, pu, self.model.velocity_limits(PAN_TILT_JOINTS), np.full(2, PAN_TILT_ACCELERATION_RAD_S2), np.zeros(2)
        )
        fl, fu = self.model.limits(FINGER_JOINTS)
        self.fingers = JointGroupController(
            fl, fu, self.model.velocity_limits(FINGER_JOINTS), np.full(2, FINGER_ACCELERATION_M_S2), np.zeros(2)
        )
        self._apply_joint_states()
        p_cam = self.T_base_camera_true()[:3, 3]
        self.truth = WorldTruth(layout=grow_row(scene.row, p_cam, self.rng))
        self._draw_berry_shapes()
        self._stems_of: dict[int, list[Stem]] = {}
        self._stem_segments: dict[int, tuple[FloatArray, FloatArray]] = {}
        """Per stem body: its stems' start points and axes (n, 3 each), for ``nearest_stem``."""
        self._leaf_bodies: list[int] = []
        self._leaf_reach_m: list[float] = []
        """How far each leaf's mesh reaches from its body's origin (a bounding sphere for view culling)."""
        self._at_rest = False
        """Nothing moves: the robot holds still and every leaf has come to rest (see ``step``)."""
        self._sample_calibration_error()
        self._build_plants()
        self.contacts: list[Contact] = []
        """In time order; those older than ``CONTACT_HORIZON_S`` are dropped once there are many (a long session)."""
        self.held: tuple[int, FloatArray] | None = None
        """The plucked berry the closed fingers carry: its body and its pose in the gripper_base frame."""
        self.ball: tuple[int, FloatArray] | None = None
        """A calibration ball between the fingers (``hold_ball``): its body and its pose in the gripper_base frame."""
        self._hidden_plants: list[tuple[int, list[tuple[int, list[float]]]]] | None = None
        """While ``hide_plants`` holds: each plant body and its shapes' colours."""
        self.on_fingers_closed: Callable[[], None] | None = None
        """Called once each time the fingers finish closing (the backend decides there whether they pluck)."""
        self._fingers_were_closed = False
        self._settle()

    # ------------------------------------------------------------------ building
    def _visual(self, shape: int, color: tuple[float, float, float] | list[float], **kw: object) -> int:
        rgba = [*color, 1.0] if len(color) == 3 else list(color)
        return pb.createVisualShape(shape, rgbaColor=rgba, physicsClientId=self.client, **kw)

    def _build_ground(self) -> None:
        c = self.client
        ground_col = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        # The renderer's cost grows with the pixels each triangle spans, so the visible ground is
        # kept to the aisle and the bed; beyond it the renderer's pale clear colour reads as tunnel film.
        soil = tiled_rectangle((-1.2, 1.2), (-0.5, 0.44), 0.0)
        ground_vis = self._visual(pb.GEOM_MESH, (0.36, 0.29, 0.22), **soil.as_kwargs())
        self.ground = pb.createMultiBody(0, ground_col, ground_vis, [0, 0, 0], physicsClientId=c)
        pb.setCollisionFilterGroupMask(self.ground, -1, GROUP_PLANT, GROUP_ROBOT, physicsClientId=c)
        mulch = self._visual(
            pb.GEOM_MESH, (0.06, 0.06, 0.07), **tiled_rectangle((-1.2, 1.2), (0.44, 0.88), 0.002).as_kwargs()
        )
        pb.createMultiBody(0, -1, mulch, [0, 0, 0], physicsClientId=c)

    def _build_plants(self) -> None:
        """Stems: collision-only bodies per stem plus one merged visual per plant. Berries: one body each.

        Collision groups keep the plant from colliding with itself: only the robot touches it.
        """
        c = self.client
        truth = self.truth
        by_plant: dict[int, list[Stem]] = {}
        for stem in truth.layout.stems:
            by_plant.setdefault(stem.plant, []).append(stem)
        for stems in by_plant.values():
            # One static body per plant: every stem as a collision shape, one merged mesh to draw.
            # (A body without a visual would be drawn from its collision shapes, in grey.)
            mesh = Mesh()
            poses = [_cylinder_pose(s) for s in stems]
            for stem in stems:
                mesh.extend(prism(stem.p0_m, stem.p1_m, stem.radius_m))
            mesh.extend(self._calyces(stems[0].plant))
            col = pb.createCollisionShapeArray(
                shapeTypes=[pb.GEOM_CYLINDER] * len(stems),
                radii=[s.radius_m for s in stems],
                lengths=[length for _, _, length in poses],
                collisionFramePositions=[pos.tolist() for pos, _, _ in poses],
                collisionFrameOrientations=[quat for _, quat, _ in poses],
                physicsClientId=c,
            )
            vis = self._visual(pb.GEOM_MESH, STEM_GREEN, **mesh.as_kwargs())
            body = pb.createMultiBody(0, col, vis, [0, 0, 0], physicsClientId=c)
            self._plant_collisions(body)
            truth.kinds[body] = "stem"
            self._stems_of[body] = stems
            p0 = np.array([st.p0_m for st in stems], float)
            self._stem_segments[body] = (p0, np.array([st.p1_m for st in stems], float) - p0)
        for berry in truth.layout.berries:
            col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=berry.radius_m, physicsClientId=c)
            if berry.elongation == 1.0:
                vis = self._visual(pb.GEOM_SPHERE, berry.color, radius=berry.radius_m, specularColor=[0.6, 0.6, 0.6])
            else:
                shape = ellipsoid(berry.radius_m, berry.elongation)
                vis = self._visual(pb.GEOM_MESH, berry.color, specularColor=[0.6, 0.6, 0.6], **shape.as_kwargs())
            body = pb.createMultiBody(0, col, vis, berry.center_m.tolist(), physicsClientId=c)
            self._plant_collisions(body)
            truth.berry_bodies[body] = berry.id
            truth.kinds[body] = "berry"
        for leaf in truth.layout.leaves:
            body = self._build_leaf(leaf)
            truth.kinds[body] = "leaf"
            self._leaf_bodies.append(body)

    def _draw_berry_shapes(self) -> None:
        """Each berry's height over width from ``RowConfig.berry_elongation``, from a generator of its own (the
        world's seed), so that the layout and everything drawn after it stay the same with or without shapes."""
        lo, hi = self.scene.row.berry_elongation
        if (lo, hi) == (1.0, 1.0):
            return
        rng = np.random.default_rng([self.seed, 37])
        layout = self.truth.layout
        layout.berries = [replace(b, elongation=float(rng.uniform(lo, hi))) for b in layout.berries]

    def _calyces(self, plant: int) -> Mesh:
        """Calyces of one plant's berries, drawn with its stems. Their own generator (from the world's seed and the
        plant), so that the layout and everything sampled after it stay the same with or without them."""
        mesh = Mesh()
        share = self.scene.row.calyx_probability
        if share <= 0.0:
            return mesh
        rng = np.random.default_rng([self.seed, 31, plant])
        for berry in self.truth.layout.berries:
            if berry.plant != plant or rng.random() >= share:
                continue
            n = int(rng.integers(5, 7))
            reach, width, turn = rng.uniform(0.5, 1.1), rng.uniform(0.25, 0.5), rng.uniform(0, 2 * math.pi)
            mesh.extend(
                calyx(berry.center_m, berry.radius_m, n, float(reach), float(width), float(turn), berry.elongation)
            )
        return mesh

    def _plant_collisions(self, body: int) -> None:
        pb.setCollisionFilterGroupMask(body, -1, GROUP_PLANT, GROUP_ROBOT, physicsClientId=self.client)

    def _build_leaf(self, leaf: Leaf) -> int:
        """One light dynamic body per compound leaf, held to its stem by a yielding constraint."""
        c = self.client
        pos, quat, length = _cylinder_pose(leaf.petiole)
        R_base = np.array(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
        T_base_world = invert(make_transform(R_base, pos))
        # Leaves are separate (movable) bodies, and the CPU renderer pays for each body's every triangle even out of
        # view: the thin petiole gets four sides in 4 cm pieces, each leaflet an octagon.
        petiole = prism(leaf.petiole.p0_m, leaf.petiole.p1_m, leaf.petiole.radius_m, sides=4, segment_m=0.04)
        mesh = petiole.transformed(T_base_world)
        # Collision: the petiole as a cylinder, each leaflet as a thin box (parallel lists, as pybullet wants).
        shapes, radii, lengths = [pb.GEOM_CYLINDER], [leaf.petiole.radius_m], [length]
        half_extents: list[list[float]] = [[0.0, 0.0, 0.0]]
        positions: list[list[float]] = [[0.0, 0.0, 0.0]]
        orientations: list[list[float]] = [[0.0, 0.0, 0.0, 1.0]]
        for lf in leaf.leaflets:
            T_base_leaflet = T_base_world @ make_transform(lf.R, lf.base_m)
            mesh.extend(ellipse(lf.length_m, lf.width_m, n=8).transformed(T_base_leaflet))
            T_box = T_base_leaflet @ make_transform(p=np.array([lf.length_m / 2, 0.0, 0.0]))
            shapes.append(pb.GEOM_BOX)
            radii.append(0.0)
            lengths.append(0.0)
            half_extents.append([lf.length_m / 2, lf.width_m / 3, 0.001])
            positions.append(T_box[:3, 3].tolist())
            orientations.append(quaternion_xyzw(T_box[:3, :3]))
        col = pb.createCollisionShapeArray(
            shapeTypes=shapes, radii=radii, lengths=lengths, halfExtents=half_extents,
            collisionFramePositions=positions, collisionFrameOrientations=orientations, physicsClientId=c,
        )  # fmt: skip
        vis = self._visual(pb.GEOM_MESH, leaf.leaflets[0].color, **mesh.as_kwargs())
        self._leaf_reach_m.append(float(np.linalg.norm(np.asarray(mesh.vertices), axis=1).max()))
        mass = 0.004 + 0.002 * len(leaf.leaflets)
        body = pb.createMultiBody(mass, col, vis, pos.tolist(), quat, physicsClientId=c)
        pb.setCollisionFilterGroupMask(body, -1, GROUP_LEAF, GROUP_ROBOT, physicsClientId=c)
        p_base_attach = (T_base_world @ np.append(leaf.attach_m, 1.0))[:3]
        cid = pb.createConstraint(
            body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], p_base_attach.tolist(), leaf.attach_m.tolist(),
            childFrameOrientation=quat, physicsClientId=c,
        )  # fmt: skip
        pb.changeConstraint(cid, maxForce=self.scene.leaf_hold_force_n * 40, physicsClientId=c)
        # A leaf at rest falls asleep (Bullet skips it until something touches it): resting leaves are most of
        # a step's cost. The robot itself never sleeps, so its touch always wakes a leaf.
        pb.changeDynamics(
            body, -1, linearDamping=0.9, angularDamping=0.9, activationState=pb.ACTIVATION_STATE_ENABLE_SLEEPING,
            physicsClientId=c,
        )  # fmt: skip
        return int(body)

    def _sample_calibration_error(self) -> None:
        cal = self.scene.base_camera.calibration
        if not cal.enabled:
            return
        rng = np.random.default_rng([self.seed, 7])
        self.truth.pan_tilt_offset_rad = rng.normal(0.0, cal.pan_tilt_offset_std_rad, 2)
        rpy = rng.normal(0.0, cal.extrinsic_rotation_std_rad, 3)
        t = rng.normal(0.0, cal.extrinsic_translation_std_m, 3)
        self.truth.T_camera_error = make_transform(rpy_to_matrix(*rpy), t)

    def _settle(self, duration_s: float = 0.5) -> None:
        """Let the leaves come to rest before anyone looks (the clock starts at 0 afterwards)."""
        for _ in range(int(duration_s / self.dt)):
            pb.stepSimulation(physicsClientId=self.client)
        self.time_s = 0.0

    # ------------------------------------------------------------------ stepping
    def _apply_joint_states(self) -> None:
        for names, ctrl in (
            (ARM_JOINTS, self.arm.joints),
            (PAN_TILT_JOINTS, self.pan_tilt),
            (FINGER_JOINTS, self.fingers),
        ):
            for name, q, qd in zip(names, ctrl.q, ctrl.qd, strict=True):
                pb.resetJointState(self.robot, self.joint_index[name], float(q), float(qd), physicsClientId=self.client)

    def teleport(self, arm_q: FloatArray | None = None, pan_tilt_q: FloatArray | None = None) -> None:
        """Put joints somewhere at rest, instantly. For the simulator's own photographs (datasets), never for
        the robot's motion, which goes through the controllers in simulated time."""
        for ctrl, q in ((self.arm.joints, arm_q), (self.pan_tilt, pan_tilt_q)):
            if q is not None:
                ctrl.stop()
                ctrl.mode = Mode.HOLD
                ctrl.q = np.clip(np.asarray(q, float), ctrl.lower, ctrl.upper)
                ctrl.qd = np.zeros_like(ctrl.q)
        self._at_rest = False
        self._apply_joint_states()
        self._carry_held()

    def _robot_moving(self) -> bool:
        return self.arm.joints.moving or self.pan_tilt.moving or self.fingers.moving

    def _leaves_still(self) -> bool:
        for body in self._leaf_bodies:
            v, w = pb.getBaseVelocity(body, physicsClientId=self.client)
            if max(abs(x) for x in v) > LEAF_REST_M_S or max(abs(x) for x in w) > LEAF_REST_RAD_S:
                return False
        return True

    def step(self, n: int = 1) -> None:
        """Advance the world by ``n`` physics steps.

        While nothing moves (the robot holds still and the leaves have come to rest) a step changes nothing but
        the clock, so the physics engine is skipped: an idle robot then costs almost nothing, which leaves the
        CPU to the cameras and the console. Any motion command wakes the physics at once.
        """
        for _ in range(n):
            moving = self._robot_moving()
            if moving:
                self._at_rest = False
            self.arm.step(self.dt)
            self.pan_tilt.step(self.dt)
            self.fingers.step(self.dt)
            if self._at_rest:
                self.time_s += self.dt
                continue
            self._apply_joint_states()
            self._carry_held()
            pb.stepSimulation(physicsClientId=self.client)
            self.time_s += self.dt
            self._record_contacts()
            self._watch_fingers()
            if not moving and not self._robot_moving():
                self._at_rest = self._leaves_still()

    def _watch_fingers(self) -> None:
        f = self.fingers
        closed = bool(np.all(f.q > f.upper - 1e-4)) and not f.moving
        if closed and not self._fingers_were_closed and self.on_fingers_closed is not None:
            self.on_fingers_closed()
        self._fingers_were_closed = closed

    # ------------------------------------------------------------------ picking
    def hold(self, berry_id: str) -> None:
        """The closed fingers have plucked this berry: from now on it moves with the gripper."""
        body = next(b for b, name in self.truth.berry_bodies.items() if name == berry_id)
        p, q = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
        T_base_berry = make_transform(np.array(pb.getMatrixFromQuaternion(q)).reshape(3, 3), np.asarray(p))
        self.held = (body, invert(self.T_base_frame("gripper_base")) @ T_base_berry)

    def held_berry(self) -> str | None:
        return None if self.held is None else self.truth.berry_bodies[self.held[0]]

    def drop_held(self) -> str | None:
        """The fingers open over the harvest bin: the held berry leaves the world (``WorldTruth.picked``)."""
        if self.held is None:
            return None
        body = self.held[0]
        berry_id = self.truth.berry_bodies.pop(body)
        del self.truth.kinds[body]
        pb.removeBody(body, physicsClientId=self.client)
        self.held = None
        self.truth.picked.append(berry_id)
        self._at_rest = False
        return berry_id

    def hold_ball(
        self,
        radius_m: float = BALL_RADIUS_M,
        offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        color: tuple[float, float, float] = BALL_RED,
    ) -> None:
        """Put a ball between the fingers, its centre ``offset_m`` from ``grasp_center`` (in that frame), as a person
        would for the base camera's calibration. It is drawn only: it pushes no leaf, and the fingers do not close
        on it."""
        self.drop_ball()
        vis = self._visual(pb.GEOM_SPHERE, color, radius=radius_m, specularColor=[0.6, 0.6, 0.6])
        body = pb.createMultiBody(0, -1, vis, [0, 0, 0], physicsClientId=self.client)
        T_grip_center = self.model.relative(self.joint_positions(), "gripper_base", "grasp_center")
        self.ball = (body, T_grip_center @ make_transform(p=np.asarray(offset_m, float)))
        self._at_rest = False
        self._carry_held()

    def drop_ball(self) -> None:
        if self.ball is not None:
            pb.removeBody(self.ball[0], physicsClientId=self.client)
            self.ball = None

    def hide_plants(self) -> None:
        """Take the plants out of the scene, as if the robot stood facing open space: every stem, leaf and berry is
        drawn transparent (so neither camera sees it, depth included) and the robot touches none of them. For the
        base camera's calibration, which is done facing away from the row; ``show_plants`` puts them back as they
        were (they do not move meanwhile: the leaves hang from their stems and nothing pushes them)."""
        if self._hidden_plants is not None:
            return
        c = self.client
        hidden = []
        robot_links = range(-1, pb.getNumJoints(self.robot, physicsClientId=c))
        for body in self.truth.kinds:
            colours = [(shape[1], list(shape[7])) for shape in pb.getVisualShapeData(body, physicsClientId=c)]
            for link, rgba in colours:
                pb.changeVisualShape(body, link, rgbaColor=[*rgba[:3], 0.0], physicsClientId=c)
            # (A body's collision group and mask, changed once it is in the world, do not stop its contacts.)
            for link in robot_links:
                pb.setCollisionFilterPair(self.robot, body, link, -1, 0, physicsClientId=c)
            hidden.append((body, colours))
        self._hidden_plants = hidden
        self._at_rest = False

    def show_plants(self) -> None:
        """Undo ``hide_plants``."""
        if self._hidden_plants is None:
            return
        c = self.client
        robot_links = range(-1, pb.getNumJoints(self.robot, physicsClientId=c))
        for body, colours in self._hidden_plants:
            for link, rgba in colours:
                pb.changeVisualShape(body, link, rgbaColor=rgba, physicsClientId=c)
            for link in robot_links:
                pb.setCollisionFilterPair(self.robot, body, link, -1, 1, physicsClientId=c)
        self._hidden_plants = None
        self._at_rest = False

    def _carry_held(self) -> None:
        for carried in (self.held, self.ball):
            if carried is None:
                continue
            body, T_grip_body = carried
            T = self.T_base_frame("gripper_base") @ T_grip_body
            pb.resetBasePositionAndOrientation(
                body, T[:3, 3].tolist(), quaternion_xyzw(T[:3, :3]), physicsClientId=self.client
            )

    def advance(self, duration_s: float) -> None:
        self.step(max(0, round(duration_s / self.dt)))

    def _record_contacts(self) -> None:
        for cp in pb.getContactPoints(bodyA=self.robot, physicsClientId=self.client):
            other = cp[2]
            if other == self.robot:
                continue
            kind = self.truth.kinds.get(other, "ground" if other == self.ground else "other")
            if kind == "stem":  # which of the plant's stems: the one nearest the contact
                p = np.asarray(cp[6])
                kind = self.nearest_stem(other, p).kind
            obj = self.truth.berry_bodies.get(other, f"{kind}:{other}")
            self.contacts.append(
                Contact(self.time_s, self.link_name.get(cp[3], "?"), kind, obj, float(cp[9]), max(-float(cp[8]), 0.0))
            )
        if len(self.contacts) > CONTACT_PRUNE_AT:
            old = bisect.bisect_left(self.contacts, self.time_s - CONTACT_HORIZON_S, key=lambda c: c.time_s)
            del self.contacts[:old]

    @contextlib.contextmanager
    def leaves_outside_hidden(
        self, T_base_optical: FloatArray, K: Intrinsics, near_m: float, far_m: float
    ) -> Iterator[int]:
        """Make the leaves wholly outside a camera's view transparent while it renders. The CPU renderer pays
        for every triangle of every shape, seen or not, but skips transparent shapes; what is outside the view
        cannot change the image, so the image is the same (colours are restored after). Yields how many."""
        R, t = T_base_optical[:3, :3], T_base_optical[:3, 3]
        tan_x = max(K.cx_px, K.width_px - K.cx_px) / K.fx_px
        tan_y = max(K.cy_px, K.height_px - K.cy_px) / K.fy_px
        c = self.client
        origins = np.array([pb.getBasePositionAndOrientation(b, physicsClientId=c)[0] for b in self._leaf_bodies])
        hidden: list[tuple[int, list[float]]] = []
        if len(origins):
            p = (origins - t) @ R  # into the optical frame: x right, y down, z forward
            r = np.asarray(self._leaf_reach_m)
            x, y, z = np.abs(p[:, 0]), np.abs(p[:, 1]), p[:, 2]
            outside = (
                (z + r < near_m)
                | (z - r > far_m)
                | ((x - z * tan_x) / math.hypot(1.0, tan_x) > r)
                | ((y - z * tan_y) / math.hypot(1.0, tan_y) > r)
            )
            for body in np.asarray(self._leaf_bodies)[outside]:
                rgba = list(pb.getVisualShapeData(int(body), physicsClientId=c)[0][7])
                pb.changeVisualShape(int(body), -1, rgbaColor=[*rgba[:3], 0.0], physicsClientId=c)
                hidden.append((int(body), rgba))
        try:
            yield len(hidden)
        finally:
            for body, rgba in hidden:
                pb.changeVisualShape(body, -1, rgbaColor=rgba, physicsClientId=c)

    def stems_of(self, body: int) -> list[Stem]:
        """The stems a plant's stem body is made of (empty for any other body)."""
        return self._stems_of.get(body, [])

    def nearest_stem(self, body: int, p_m: FloatArray) -> Stem:
        """Which of a stem body's stems a point (a contact) is nearest to: the first of the closest axes. One
        vectorised pass over the plant's stems: contacts are looked up every physics step while the arm grazes
        a stem, and a loop over them in Python had cost half a collision trial's wall time."""
        p0, ab = self._stem_segments[body]
        to_p = np.asarray(p_m, float) - p0
        t = np.clip(np.einsum("ij,ij->i", to_p, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
        gap = np.linalg.norm(to_p - t[:, None] * ab, axis=1)
        return self._stems_of[body][int(np.argmin(gap))]

    # ------------------------------------------------------------------ poses
    def joint_positions(self) -> dict[str, float]:
        q: dict[str, float] = {}
        for names, ctrl in (
            (ARM_JOINTS, self.arm.joints),
            (PAN_TILT_JOINTS, self.pan_tilt),
            (FINGER_JOINTS, self.fingers),
        ):
            q.update(zip(names, (float(v) for v in ctrl.q), strict=True))
        return q

    def T_base_frame(self, frame: str) -> FloatArray:
        """True pose of a robot frame (base_link is the world origin: the base does not drive here)."""
        return self.model.forward(self.joint_positions(), frame)

    def T_base_camera_true(self) -> FloatArray:
        return self.T_base_frame("base_camera_color_optical")

    def T_base_camera_believed(self) -> FloatArray:
        """The camera pose the robot computes from its encoders and calibration (with their errors)."""
        q = self.joint_positions()
        q["camera_pan"] += float(self.truth.pan_tilt_offset_rad[0])
        q["camera_tilt"] += float(self.truth.pan_tilt_offset_rad[1])
        return self.model.forward(q, "base_camera_color_optical") @ self.truth.T_camera_error

    def close(self) -> None:
        if pb.isConnected(self.client):
            pb.disconnect(self.client)

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
