"""Forward and inverse kinematics of the Lite 6 with the Detect2Grasp end effector.

Pure functions of joint vectors; the chain is derived from the URDF (robot/description).
``q`` is always the 6-vector of joint1..joint6 in radians.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from robot.errors import JointLimitViolation
from robot.model import ARM_JOINTS, RobotModel
from robot.transforms import FloatArray, axis_angle_to_matrices, axis_angle_to_matrix, rotation_log

TIP_FRAME = "tip_camera_optical"
GRASP_FRAME = "grasp_center"


class Unreachable(str, enum.Enum):
    """Why a tip pose has no joint solution."""

    OUT_OF_REACH = "out_of_reach"  # farther from the shoulder than the arm stretches
    JOINT_LIMITS = "joint_limits"  # the position is reachable, but only beyond a joint limit
    ORIENTATION = "orientation"  # the position is reachable, the orientation is not
    NO_SOLUTION = "no_solution"  # the solver did not converge from any seed


@dataclass(frozen=True)
class IKResult:
    q: FloatArray
    position_error_m: float
    rotation_error_rad: float
    reason: Unreachable | None = None
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.reason is None


@dataclass(frozen=True)
class IKOptions:
    position_tolerance_m: float = 1e-4
    rotation_tolerance_rad: float = 1e-3
    max_iterations: int = 300
    damping: float = 1e-2
    restarts: int = 12
    seed: int = 0
    diagnose: bool = True
    """On failure, find out why (two more solves); off when only success matters."""


_MAX_REACH_BY_CHAIN: dict[bytes, float] = {}
"""``ArmKinematics.max_reach_m`` of each kinematic chain met so far in this process."""


@dataclass
class ArmKinematics:
    """Kinematics from ``base_frame`` to ``tool_frame`` through joint1..joint6."""

    model: RobotModel
    base_frame: str = "base_link"
    tool_frame: str = TIP_FRAME

    def __post_init__(self) -> None:
        path = self.model.path_to(self.tool_frame)
        base_path = self.model.path_to(self.base_frame)
        if path[: len(base_path)] != base_path:
            raise ValueError(f"{self.tool_frame} does not hang below {self.base_frame}")
        chain = path[len(base_path) :]
        movable = [j for j in chain if j.movable]
        if tuple(j.name for j in movable) != ARM_JOINTS:
            names = [j.name for j in movable]
            raise ValueError(f"chain {self.base_frame}->{self.tool_frame} moves {names}, expected {ARM_JOINTS}")
        # Fold fixed joints into the origins: T = O0 M(q1) O1 M(q2) ... M(q6) O6.
        origins: list[FloatArray] = []
        T = np.eye(4)
        for joint in chain:
            T = T @ joint.T_parent_joint
            if joint.movable:
                origins.append(T)
                T = np.eye(4)
        self._origins = origins
        self._tail = T
        self._axes = [j.axis for j in movable]
        self.lower, self.upper = self.model.limits(ARM_JOINTS)
        self.velocity_limits = self.model.velocity_limits(ARM_JOINTS)

    @classmethod
    def default(cls, tool_frame: str = TIP_FRAME) -> ArmKinematics:
        return cls(RobotModel.from_urdf(), tool_frame=tool_frame)

    # ------------------------------------------------------------------ forward
    def frames(self, q: FloatArray) -> tuple[list[FloatArray], FloatArray]:
        """Joint frames (each after its joint's origin, before its motion) and T_base_tool."""
        T = np.eye(4)
        joint_frames = []
        for origin, axis, qi in zip(self._origins, self._axes, q, strict=True):
            T = T @ origin
            joint_frames.append(T)
            T = T @ _joint_motion(axis, float(qi))
        return joint_frames, T @ self._tail

    def fk(self, q: FloatArray) -> FloatArray:
        """``T_base_tool`` at joint vector ``q``."""
        return self.frames(np.asarray(q, float))[1]

    def jacobian(self, q: FloatArray) -> FloatArray:
        """Geometric Jacobian (6x6, rows vx vy vz wx wy wz) of the tool origin in the base frame."""
        return self._jacobian(*self.frames(np.asarray(q, float)))

    def _jacobian(self, joint_frames: list[FloatArray], T: FloatArray) -> FloatArray:
        Z = np.array([Tj[:3, :3] @ axis for Tj, axis in zip(joint_frames, self._axes, strict=True)])
        r = T[:3, 3] - np.array([Tj[:3, 3] for Tj in joint_frames])
        J = np.empty((6, 6))
        J[0] = Z[:, 1] * r[:, 2] - Z[:, 2] * r[:, 1]  # z_i x (p_tool - p_i), written out: np.cross is slow here
        J[1] = Z[:, 2] * r[:, 0] - Z[:, 0] * r[:, 2]
        J[2] = Z[:, 0] * r[:, 1] - Z[:, 1] * r[:, 0]
        J[3:] = Z.T
        return J

    def jacobian_tool(self, q: FloatArray) -> FloatArray:
        """Jacobian with the twist expressed in the tool frame (what velocity commands use)."""
        T = self.fk(q)
        R = T[:3, :3]
        J = self.jacobian(q)
        return np.vstack([R.T @ J[:3], R.T @ J[3:]])

    # ----------------------------------------------------------------- workspace
    @cached_property
    def shoulder_base(self) -> FloatArray:
        """Position of the joint2 axis origin (the shoulder) in the base frame."""
        frames, _ = self.frames(np.zeros(6))
        return frames[1][:3, 3]

    @cached_property
    def max_reach_m(self) -> float:
        """Largest shoulder-to-tool distance over the joint limits (sampled, then refined). The search takes
        0.2-0.4 s here, and every simulated world builds its own kinematics, so results are kept per chain (its joint
        origins, axes and limits), not per instance."""
        key = b"".join(
            np.asarray(a, float).tobytes() for a in (*self._origins, self._tail, *self._axes, self.lower, self.upper)
        )
        if key not in _MAX_REACH_BY_CHAIN:
            _MAX_REACH_BY_CHAIN[key] = self._search_max_reach()
        return _MAX_REACH_BY_CHAIN[key]

    def _search_max_reach(self) -> float:
        rng = np.random.default_rng(0)
        qs = rng.uniform(self.lower, self.upper, size=(4000, 6))
        dists = np.array([np.linalg.norm(self.fk(q)[:3, 3] - self.shoulder_base) for q in qs])
        best = qs[int(np.argmax(dists))]
        # Coordinate ascent from the best sample.
        step = 0.2
        d_best = float(dists.max())
        while step > 1e-3:
            improved = False
            for i in range(6):
                for sgn in (-1.0, 1.0):
                    cand = best.copy()
                    cand[i] = np.clip(cand[i] + sgn * step, self.lower[i], self.upper[i])
                    d = float(np.linalg.norm(self.fk(cand)[:3, 3] - self.shoulder_base))
                    if d > d_best:
                        best, d_best, improved = cand, d, True
            if not improved:
                step /= 2
        return d_best

    def joint_targets(self, q_rad: FloatArray) -> FloatArray:
        """``q_rad`` as a joint target the arm takes: six values within the joint limits (a ``ValueError`` for
        another shape, ``JointLimitViolation`` naming the first joint outside its limits)."""
        q = np.asarray(q_rad, float)
        if q.shape != (6,):
            raise ValueError(f"the Lite 6 takes 6 joint targets, got shape {q.shape}")
        for name, v, lo, hi in zip(ARM_JOINTS, q, self.lower, self.upper, strict=True):
            if not lo <= v <= hi:
                raise JointLimitViolation(name, float(v), float(lo), float(hi))
        return q

    def within_limits(self, q: FloatArray, margin: float = 0.0) -> bool:
        q = np.asarray(q, float)
        return bool(np.all(q >= self.lower + margin) and np.all(q <= self.upper - margin))

    # ------------------------------------------------------------------ inverse
    def _solve_from(
        self,
        T_target: FloatArray,
        q0: FloatArray,
        opts: IKOptions,
        position_only: bool = False,
        bounds: tuple[FloatArray, FloatArray] | None = None,
    ) -> tuple[FloatArray, float, float]:
        lower, upper = bounds if bounds is not None else (self.lower, self.upper)
        q = np.clip(np.asarray(q0, float), lower, upper)
        lam2 = opts.damping**2
        pos_err = rot_err = np.inf
        for _ in range(opts.max_iterations):
            joint_frames, T = self.frames(q)
            e_p = T_target[:3, 3] - T[:3, 3]
            e_r = T[:3, :3] @ rotation_log(T[:3, :3].T @ T_target[:3, :3])
            pos_err, rot_err = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))
            if pos_err < opts.position_tolerance_m and (position_only or rot_err < opts.rotation_tolerance_rad):
                break
            J = self._jacobian(joint_frames, T)
            if position_only:
                J, e = J[:3], e_p
            else:
                # Weight rotation so 1 rad counts like 0.1 m: balances a tool a decimetre long.
                J = np.vstack([J[:3], 0.1 * J[3:]])
                e = np.concatenate([e_p, 0.1 * e_r])
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(J.shape[0]), e)
            n = float(np.linalg.norm(dq))
            if n > 0.5:
                dq *= 0.5 / n
            q = np.clip(q + dq, lower, upper)
        return q, pos_err, rot_err

    def ik(self, T_base_tool: FloatArray, q_seed: FloatArray | None = None, opts: IKOptions | None = None) -> IKResult:
        """Joint vector within limits that puts the tool at ``T_base_tool``, or why there is none.

        Damped least squares from the seed, then from random restarts; the solution nearest the seed wins.
        """
        opts = opts or IKOptions()
        T_target = np.asarray(T_base_tool, float)
        q_seed = np.zeros(6) if q_seed is None else np.asarray(q_seed, float)
        distance = float(np.linalg.norm(T_target[:3, 3] - self.shoulder_base))
        if distance > self.max_reach_m:
            return IKResult(
                q_seed, distance - self.max_reach_m, np.inf, Unreachable.OUT_OF_REACH,
                f"target is {distance:.3f} m from the shoulder; the arm reaches {self.max_reach_m:.3f} m",
            )  # fmt: skip
        rng = np.random.default_rng(opts.seed)
        seeds = [q_seed] + [rng.uniform(self.lower, self.upper) for _ in range(opts.restarts)]
        best: tuple[float, FloatArray, float, float] | None = None
        closest: tuple[float, FloatArray, float, float] | None = None
        for q0 in seeds:
            q, pe, re = self._solve_from(T_target, q0, opts)
            score = pe + 0.1 * re
            if closest is None or score < closest[0]:
                closest = (score, q, pe, re)
            if pe < opts.position_tolerance_m and re < opts.rotation_tolerance_rad:
                dist = float(np.linalg.norm(q - q_seed))
                if best is None or dist < best[0]:
                    best = (dist, q, pe, re)
                    if q0 is q_seed:
                        break
        if best is not None:
            return IKResult(best[1], best[2], best[3])
        assert closest is not None
        _, q, pe, re = closest
        if not opts.diagnose:
            return IKResult(q, pe, re, Unreachable.NO_SOLUTION, "not diagnosed")
        # Diagnose: can the position alone be reached?
        _, pe_pos, _ = self._solve_from(T_target, q, opts, position_only=True)
        pe_free = np.inf
        if pe_pos >= 1e-3:
            _, pe_free, _ = self._solve_from(T_target, q, opts, position_only=True, bounds=_UNBOUNDED)
        return _diagnosed(q, pe, re, pe_pos, pe_free)

    def ik_many(self, T_targets: FloatArray, q_seeds: FloatArray, opts: IKOptions | None = None) -> list[IKResult]:
        """``ik`` for several tip poses at once, each from its own seed (``q_seeds``: (N, 6), or one (6,) for all):
        the same answers, up to rounding, in the time of a few single solves (the iterations run as arrays)."""
        opts = opts or IKOptions()
        T_all = np.asarray(T_targets, float).reshape(-1, 4, 4)
        n = len(T_all)
        q_seed = np.broadcast_to(np.asarray(q_seeds, float), (n, 6)).copy()
        results: list[IKResult | None] = [None] * n
        distance = np.linalg.norm(T_all[:, :3, 3] - self.shoulder_base, axis=1)
        for i in np.flatnonzero(distance > self.max_reach_m):
            results[i] = IKResult(
                q_seed[i], float(distance[i] - self.max_reach_m), np.inf, Unreachable.OUT_OF_REACH,
                f"target is {distance[i]:.3f} m from the shoulder; the arm reaches {self.max_reach_m:.3f} m",
            )  # fmt: skip
        todo = np.flatnonzero(distance <= self.max_reach_m)
        rng = np.random.default_rng(opts.seed)
        restarts = [rng.uniform(self.lower, self.upper) for _ in range(opts.restarts)]
        best_dist = np.full(n, np.inf)
        closest = np.full(n, np.inf)
        q_out, pe_out, re_out = q_seed.copy(), np.full(n, np.inf), np.full(n, np.inf)
        pending = todo
        for attempt, q0 in enumerate([None, *restarts]):
            if len(pending) == 0:
                break
            start = q_seed[pending] if q0 is None else np.broadcast_to(q0, (len(pending), 6))
            q, pe, re = self._solve_many(T_all[pending], start, opts)
            score, ok = pe + 0.1 * re, (pe < opts.position_tolerance_m) & (re < opts.rotation_tolerance_rad)
            dist = np.where(ok, np.linalg.norm(q - q_seed[pending], axis=1), np.inf)
            # A success beats any failure; among successes the nearest to the seed, among failures the closest.
            take = np.where(ok, dist < best_dist[pending], np.isinf(best_dist[pending]) & (score < closest[pending]))
            rows = pending[take]
            q_out[rows], pe_out[rows], re_out[rows] = q[take], pe[take], re[take]
            best_dist[pending] = np.minimum(best_dist[pending], dist)
            closest[pending] = np.minimum(closest[pending], score)
            if attempt == 0:  # a success from the seed ends that target's search, as in ``ik``
                pending = pending[~ok]
        failed = np.array([i for i in todo if np.isinf(best_dist[i])], dtype=int)
        for i in todo:
            if not np.isinf(best_dist[i]):
                results[i] = IKResult(q_out[i], float(pe_out[i]), float(re_out[i]))
        if len(failed) and not opts.diagnose:
            for i in failed:
                results[i] = IKResult(
                    q_out[i], float(pe_out[i]), float(re_out[i]), Unreachable.NO_SOLUTION, "not diagnosed"
                )
        elif len(failed):
            _, pe_pos, _ = self._solve_many(T_all[failed], q_out[failed], opts, position_only=True)
            pe_free = np.full(len(failed), np.inf)
            far = pe_pos >= 1e-3
            if far.any():
                _, pe_free[far], _ = self._solve_many(
                    T_all[failed[far]], q_out[failed[far]], opts, position_only=True, bounds=_UNBOUNDED
                )
            for k, i in enumerate(failed):
                results[i] = _diagnosed(
                    q_out[i], float(pe_out[i]), float(re_out[i]), float(pe_pos[k]), float(pe_free[k])
                )
        assert all(r is not None for r in results)
        return results  # type: ignore[return-value]

    def _frames_many(self, Q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``frames`` for each row of ``Q`` (N, 6): joint frames (N, 6, 4, 4) and T_base_tool (N, 4, 4)."""
        T = np.broadcast_to(np.eye(4), (len(Q), 4, 4))
        joint_frames = []
        for origin, axis, qi in zip(self._origins, self._axes, Q.T, strict=True):
            T = T @ origin
            joint_frames.append(T)
            T = T @ _joint_motions(axis, qi)
        return np.stack(joint_frames, axis=1), T @ self._tail

    def _jacobian_many(self, joint_frames: FloatArray, T: FloatArray) -> FloatArray:
        """``_jacobian`` for each of N configurations: (N, 6, 6)."""
        Z = np.einsum("njab,jb->nja", joint_frames[:, :, :3, :3], np.asarray(self._axes, float))
        r = T[:, None, :3, 3] - joint_frames[:, :, :3, 3]
        J = np.empty((len(T), 6, 6))
        J[:, 0] = Z[..., 1] * r[..., 2] - Z[..., 2] * r[..., 1]
        J[:, 1] = Z[..., 2] * r[..., 0] - Z[..., 0] * r[..., 2]
        J[:, 2] = Z[..., 0] * r[..., 1] - Z[..., 1] * r[..., 0]
        J[:, 3:] = Z.transpose(0, 2, 1)
        return J

    def _solve_many(
        self,
        T_targets: FloatArray,
        Q0: FloatArray,
        opts: IKOptions,
        position_only: bool = False,
        bounds: tuple[FloatArray, FloatArray] | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``_solve_from`` for N targets and seeds at once; each row stops when it converges."""
        lower, upper = bounds if bounds is not None else (self.lower, self.upper)
        q = np.clip(np.asarray(Q0, float), lower, upper)
        n = len(q)
        lam2 = opts.damping**2
        pos_err, rot_err = np.full(n, np.inf), np.full(n, np.inf)
        live = np.arange(n)
        for _ in range(opts.max_iterations):
            joint_frames, T = self._frames_many(q[live])
            Tt = T_targets[live]
            e_p = Tt[:, :3, 3] - T[:, :3, 3]
            R = T[:, :3, :3]
            e_r = np.einsum("nab,nb->na", R, _rotation_logs(R.transpose(0, 2, 1) @ Tt[:, :3, :3]))
            pe, re = np.linalg.norm(e_p, axis=1), np.linalg.norm(e_r, axis=1)
            pos_err[live], rot_err[live] = pe, re
            done = pe < opts.position_tolerance_m
            if not position_only:
                done &= re < opts.rotation_tolerance_rad
            if done.all():
                break
            go = ~done
            J = self._jacobian_many(joint_frames[go], T[go])
            if position_only:
                J, e = J[:, :3], e_p[go]
            else:  # weighted as in ``_solve_from``
                J = np.concatenate([J[:, :3], 0.1 * J[:, 3:]], axis=1)
                e = np.concatenate([e_p[go], 0.1 * e_r[go]], axis=1)
            JJt = J @ J.transpose(0, 2, 1) + lam2 * np.eye(J.shape[1])
            dq = np.einsum("nab,na->nb", J, np.linalg.solve(JJt, e[..., None])[..., 0])
            norm = np.linalg.norm(dq, axis=1)
            dq *= np.where(norm > 0.5, 0.5 / np.maximum(norm, 1e-12), 1.0)[:, None]
            live = live[go]
            q[live] = np.clip(q[live] + dq, lower, upper)
        return q, pos_err, rot_err

    def translation_joint_gain(self, q: FloatArray) -> float:
        """Joint speed per tool speed (rad/s per m/s) that the hardest tool-frame translation at fixed orientation
        needs at ``q``: the 2-norm of the translational columns of the inverse tool Jacobian. It grows without
        bound near a singularity of the full Jacobian, where a velocity command that holds the orientation asks
        for joint speeds the arm cannot give (the position rows alone can stay well conditioned there)."""
        J = self.jacobian_tool(q)
        try:
            inv = np.linalg.inv(J)
        except np.linalg.LinAlgError:
            return math.inf
        return float(np.linalg.norm(inv[:, :3], 2))

    def tip_speed_along(self, q_from: FloatArray, q_to: FloatArray, samples: int = 21) -> float:
        """The most the tip moves (m) per unit of path on the straight joint-space path from ``q_from`` to ``q_to``
        (sampled): times the path's peak rate (1/s) it is the tip's peak speed, so a joint motion can be slowed to
        keep the tip within its speed limit."""
        q0 = np.asarray(q_from, float)
        delta = np.asarray(q_to, float) - q0
        return max(float(np.linalg.norm(self.jacobian(q0 + s * delta)[:3] @ delta)) for s in np.linspace(0, 1, samples))

    def tool_twist_to_joint_velocity(self, q: FloatArray, twist_tool: FloatArray, damping: float = 1e-3) -> FloatArray:
        """Joint velocities that realise a tool-frame twist (vx, vy, vz, wx, wy, wz), damped near singularities."""
        J = self.jacobian_tool(q)
        return J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), np.asarray(twist_tool, float))


_UNBOUNDED = (np.full(6, -2 * np.pi), np.full(6, 2 * np.pi))
"""Joint bounds for the diagnosis "reachable only beyond the limits"."""


def _diagnosed(q: FloatArray, pe: float, re: float, pe_pos: float, pe_free: float) -> IKResult:
    """A failed solve named from its diagnosis: the position-only error within the limits and without them."""
    if pe_pos < 1e-3:
        reason, detail = Unreachable.ORIENTATION, f"position reachable, orientation off by {np.degrees(re):.1f} deg"
    elif pe_free < 1e-3:
        reason, detail = Unreachable.JOINT_LIMITS, "reachable only with joints beyond their limits"
    else:
        reason, detail = Unreachable.NO_SOLUTION, f"closest solution misses by {pe * 1000:.1f} mm"
    return IKResult(q, pe, re, reason, detail)


def _joint_motions(axis: FloatArray, angles: FloatArray) -> FloatArray:
    """``_joint_motion`` for each of N angles: (N, 4, 4)."""
    M = np.broadcast_to(np.eye(4), (len(angles), 4, 4)).copy()
    if axis[2] == 1.0:
        c, s = np.cos(angles), np.sin(angles)
        M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1] = c, -s, s, c
    else:
        M[:, :3, :3] = axis_angle_to_matrices(axis, angles)
    return M


def _rotation_logs(R: FloatArray) -> FloatArray:
    """``rotation_log`` of each of N rotations (N, 3, 3): (N, 3)."""
    cos_theta = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos_theta)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    small, near_pi = theta < 1e-7, np.pi - theta < 1e-4
    scale = np.where(small | near_pi, 0.5, theta / (2.0 * np.sin(np.where(small | near_pi, 1.0, theta))))
    out = w * scale[:, None]
    for i in np.flatnonzero(near_pi):  # rare: the scalar version's symmetric-part branch
        out[i] = rotation_log(R[i])
    return out


def _joint_motion(axis: FloatArray, angle: float) -> FloatArray:
    """Homogeneous rotation about a joint axis, with a fast path for the common z axis."""
    M = np.eye(4)
    if axis[2] == 1.0:
        c, s = np.cos(angle), np.sin(angle)
        M[0, 0], M[0, 1], M[1, 0], M[1, 1] = c, -s, s, c
    else:
        M[:3, :3] = axis_angle_to_matrix(axis, angle)
    return M
