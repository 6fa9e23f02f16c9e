"""The console's service layer: every operator action is one function here.

The REST routes (server/api.py) and the 3D scene's click handlers (server/scene.py) both call these, so a
click on a berry sphere and ``POST /api/targets`` do exactly the same thing. The pipeline runs in a worker
thread; while it does, the session's idle clock is paused (the pipeline drives time itself).
"""

from __future__ import annotations

import asyncio
import csv
import io
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import EllipsisType
from typing import Any

import cv2
import numpy as np

from perception.detection import Detector
from robot.base_calibration import (
    INTO_PLANTS,
    BaseCalibrationConfig,
    BaseCameraCalibration,
    CalibratedBaseCamera,
    PoseReport,
    Trail,
    ball_residuals,
    return_arm,
    skipped_reasons,
)
from robot.calibration import load as load_calibration
from robot.collision import CollisionModel
from robot.errors import CalibrationFailed, CalibrationStopped, RobotError
from robot.events import Event
from robot.interfaces import RGBDFrame
from robot.kinematics import ArmKinematics
from robot.outcomes import CAUSES, FailureCause
from robot.pipeline import Pipeline, PipelineConfig, TrialOutcome
from robot.planning import Planner
from robot.states import State
from server.calibrate_base import (
    SAVED_FILE,
    calibrate_on,
    instructions,
    robot_identity,
    save_keeping_previous,
    stamped,
    undo_save,
)
from server.session import RobotSession
from server.settings import Settings
from server.store import FINISHED, StorageError, Store
from server.tip import KEYFRAME_EVERY, Keyframe, TipPublisher, TipStream, encode_tip_jpeg
from sim.calibration import facing_open_space, pose_error

log = logging.getLogger(__name__)
STOP_SETTLE_S = 1.0
"""How long a stop waits for the arm to come to rest before it answers."""


FINISHING_S = 2.0
"""How long a request waits for a worker (a trial the console leaves in place, a calibration) whose outcome is already
out to finish telling its listeners (the 3D view), rather than answer 409 to a client that saw the outcome and went
on at once."""
DISK_LOW_MB = 500.0
"""Below this much free space for the data directory the page warns (``disk_free_mb`` in the state): a trial keeps
about 0.5 MB of tip keyframes (15 JPEGs in the simulator, 2026-12-24), so this is room for about a thousand more."""
DISK_CHECK_S = 5.0
"""How often the state reads the free space again."""
REPLAN_OFFSET_M = (0.04, 0.25)
"""The initial tip distances from the berry a re-plan takes (``replan``'s ``offset_m``, and the API's bounds on it)."""


class ConflictError(RuntimeError):
    """The action does not fit what the robot is doing now (HTTP 409)."""


class NotFoundError(KeyError):
    """No such berry, plan or trial (HTTP 404)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "not found"


class InvalidInput(ValueError):
    """Well-formed but unacceptable input (HTTP 422): ``field`` names the request body's field that holds it."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.field = field


def ball_target(report: PoseReport) -> dict[str, Any]:
    """One ball position of a calibration run, for the 3D view and API clients: where (base frame, m; see
    ``PoseReport.target_m``) and what became of it (``PoseReport.outcome``)."""
    where = None if report.target_m is None else [round(c, 4) for c in report.target_m]
    return {
        "view": report.view, "point": report.point, "p_base_m": where, "outcome": report.outcome,
        "moved": report.moved,
    }  # fmt: skip


def pose_residuals(reports: list[PoseReport], calibration: BaseCameraCalibration) -> list[dict[str, Any]]:
    """Each pose where the ball was seen: how far the camera put it from where the arm held it, uncorrected and
    calibrated (the page draws them; a pose the fit dropped as an outlier stands out by its calibrated bar)."""
    seen = [r for r in reports if r.observation is not None]
    observations = [r.observation for r in seen if r.observation is not None]
    before = np.linalg.norm(ball_residuals(observations, BaseCameraCalibration()), axis=1)
    after = np.linalg.norm(ball_residuals(observations, calibration), axis=1)
    return [
        {"view": r.view, "point": r.point, "before_m": float(b), "after_m": float(a)}
        for r, b, a in zip(seen, before, after, strict=True)
    ]


class ConsoleService:
    def __init__(
        self,
        settings: Settings,
        session: RobotSession,
        store: Store,
        detector: Detector,
        tip_detector: Detector | None = None,
        judge: Callable[[str, list[float], float, str | None], tuple[str | None, float | None, str]] | None = None,
        calibration_note: str | None = None,
    ) -> None:
        """``judge(berry_id, p_base, since_s, pipeline_cause) -> (cause, final_error_m, detail)`` decides a
        trial's automatic failure cause from ground truth where there is one (the simulator's scorer).
        ``calibration_note``: what the start said of the base camera's saved calibration (``choose_base_calibration``:
        applied, or why not)."""
        self.settings = settings
        self.session = session
        self.store = store
        self.judge = judge
        kin = ArmKinematics.default()
        planner = Planner(kin, load_calibration(), CollisionModel.from_urdf(kin.model))
        self.pipeline = Pipeline(
            session.backend, detector, planner, PipelineConfig(mode="supervised"), tip_detector=tip_detector
        )
        orphans = store.end_unfinished_trials("the console stopped during the trial (killed, or the power gone)")
        if orphans:
            log.warning("trials %s were still running when the last console stopped: ended as aborted", orphans)
        self.run_id = store.new_run(settings.backend, settings.scene, settings.seed, detector.name)
        self.berry_states: dict[str, str] = {}
        self.scan_frames: list[RGBDFrame] = []
        """The latest scan's views (the 3D scene draws their merged point cloud)."""
        self.last_scan: dict[str, Any] = {
            "views": 0,
            "views_total": len(self.pipeline.config.scan.views_rad),
            "stopped": False,
        }
        """How the latest scan went: views looked at, of how many, and whether a stop cut it short."""
        self.robot_error: str | None = None
        """What the robot (the simulator's process, a device) last failed with, until a scan or a trial goes through
        again, or, for a failure found by only reading it, until the same reads go through again (``robot_error_from``);
        the page shows it in a red bar. The API answers such a failure with 503 and the same words."""
        self.robot_error_from: str | None = None
        """What found ``robot_error``: "action" (a scan, a trial, a calibration, a retreat), "reads" (the state's
        readings) or "idle" (the idle clock). A failure found by reads or by the idle clock clears itself when they go
        through again, as a camera's cable reseated or a controller back on its network does; one an action found
        waits for the next scan or trial, since reads that work say nothing of the arm's motion."""
        self._passed_over: set[str] = set()
        """Berries ``select_next`` has passed over since the last scan (unreachable, or rejected)."""
        self._unwritten: dict[int, tuple[Any, ...]] = {}
        """Trials whose outcome the disk refused (full), by id, with ``finish_trial``'s arguments: written by the
        next action that writes (``_write_unwritten``), once there is room."""
        self._disk_checked = -math.inf
        self._disk_free: float | None = None
        self.tip = TipStream()
        self.publisher = TipPublisher(
            self.tip, store, lambda image: [d.as_list() for d in self.pipeline.tip_detector.detect(image)]
        )
        self._lock = threading.RLock()
        self._worker: threading.Thread | None = None
        self._finishing = threading.Event()
        """The worker's outcome is out (the trial's record, the calibration's run) and all it has left is telling
        the listeners: a request then waits for it (``FINISHING_S``) instead of answering 409."""
        self._trial_id: int | None = None
        self._frame_count = 0
        self._last_trial_frame: Keyframe | None = None
        """The newest tip frame of the running trial that carries boxes, and whether it was kept as a keyframe:
        a trial's last servo frame shows what ended it (what lay between the fingers at the stop)."""
        self._last_trial_frame_kept = False
        self.calibration_config = BaseCalibrationConfig()
        self.calibration_run: dict[str, Any] | None = None
        """The last base-camera calibration this console ran: its progress, then its outcome."""
        self._calibration_file = settings.base_calibration
        self._robot_identity = robot_identity(settings)
        """Which robot this console drives, as its calibrations record it (the devices' file as it was at start)."""
        self.base_calibration_note = calibration_note
        """What the start said of the saved calibration; a finished calibration clears it, its undo brings it back."""
        self._calibration_stop = threading.Event()
        self._calibration_start_q: np.ndarray | None = None
        """Where a stopped (or faulted) calibration began, while the arm is still where it halted."""
        self._calibration_trail = Trail()
        """The way the last calibration's arm went, for Back out after a stop (``robot.base_calibration.Trail``)."""
        self._calibration_undo: tuple[Any, Path | None, str | None, bool | None] | None = None
        """What the last finished calibration replaced: the base camera, its file, the note, and whether the data
        folder's file replaced one (None: it was not written)."""
        self._listeners: list[Callable[[dict[str, Any]], None]] = []
        self._async_queues: list[tuple[asyncio.AbstractEventLoop, asyncio.Queue[dict[str, Any]]]] = []
        self.pipeline.events.subscribe(self._on_event)

    # ----------------------------------------------------------------- events
    def add_listener(self, fn: Callable[[dict[str, Any]], None]) -> None:
        """Called (in the publisher's thread) with every JSON-ready event; the 3D scene listens here."""
        self._listeners.append(fn)

    def subscribe_async(self, loop: asyncio.AbstractEventLoop) -> asyncio.Queue[dict[str, Any]]:
        q: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=256)
        self._async_queues.append((loop, q))
        return q

    def unsubscribe_async(self, q: asyncio.Queue[dict[str, Any]]) -> None:
        self._async_queues = [(lp, x) for lp, x in self._async_queues if x is not q]

    def notify(self, text: str) -> None:
        """A line for the operator's page (a ``notice`` event: the page shows it in its header)."""
        self._emit("notice", {"text": text})

    def _emit(self, kind: str, data: dict[str, Any]) -> None:
        message = {"kind": kind, "time_s": self.session.backend.clock.now(), "data": data}
        for fn in list(self._listeners):
            try:
                fn(message)
            except Exception:  # a viewer's failure must not stop the robot or the other viewers; it is logged
                log.exception("event listener %r failed on a %s event", fn, kind)
        for loop, q in list(self._async_queues):

            def put(q: asyncio.Queue[dict[str, Any]] = q) -> None:
                if q.full():
                    q.get_nowait()  # a slow client loses the oldest event, never blocks the robot
                q.put_nowait(message)

            loop.call_soon_threadsafe(put)

    def _on_event(self, event: Event) -> None:
        if event.kind == "tip_frame":
            image, detections, index = event.data["image"], event.data["detections"], event.data["index"]
            # A trial's frames carry the boxes the servo saw on that very frame; frames seen while the arm
            # moves or grasps (detections None) are shown without boxes rather than with stale ones.
            self.publisher.submit(image, [] if detections is None else detections, index)
            self._frame_count += 1
            # Keyframes are training data with the detector's boxes: frames seen while moving have none.
            if self._trial_id is not None and detections is not None:
                self._last_trial_frame = Keyframe(self._trial_id, index, event.time_s, image, detections)
                self._last_trial_frame_kept = self._frame_count % KEYFRAME_EVERY == 0
                if self._last_trial_frame_kept:
                    self.publisher.keyframe(self._last_trial_frame)
            self._emit("tip_frame", {"index": index, "detections": detections})
        elif event.kind == "berries":  # the pipeline's own list lacks the console's berry states
            self._emit("berries", {"berries": self.berries()})
        elif event.kind == "scan_view":
            if event.data["index"] == 0:
                self.scan_frames = []
            self.scan_frames.append(event.data["frame"])
            self.last_scan["views"] += 1
            self.session.last_scan = event.data["frame"]
            self._emit("scan_view", {k: v for k, v in event.data.items() if k != "frame"})
        else:
            self._emit(event.kind, event.data)

    # ----------------------------------------------------------------- reads
    def state(self) -> dict[str, Any]:
        s = self.session
        plan = self.pipeline.current_plan
        try:  # what only the robot can tell; a robot that does not answer leaves them null, and says why
            time_s, joints, moving = s.backend.clock.now(), s.joint_positions(), s.backend.arm.is_moving()
        except RobotError as exc:
            time_s, joints, moving = None, None, None
            self.robot_unreadable(exc, "reads")
        else:
            self.robot_readable("reads")
        return {
            "backend": s.backend.name,
            "scene": self.settings.scene,
            "detector": self.pipeline.detector.name,
            "base_calibration": self.base_calibration(),
            "base_calibration_note": self.base_calibration_note,
            "calibration": None if self.calibration_run is None else dict(self.calibration_run),
            "time_s": time_s,
            "state": self.pipeline.state.value,
            "busy": self.busy,
            "joints_rad": joints,
            "arm_moving": moving,
            "current_plan": None if plan is None else plan.as_dict(),
            "selected_berry": None if plan is None else plan.berry_id,
            "trial_id": self._trial_id,
            "run_id": self.run_id,
            "viewers": self.viewer_count(),
            "cloud_points": self.cloud_point_count(),
            "robot_error": self.robot_error,
            "store_error": self.store.write_error,
            "disk_free_mb": self._disk_free_mb(),
            "disk_low_mb": DISK_LOW_MB,
        }

    def _disk_free_mb(self) -> float | None:
        """Free space for the trial records (``Store.free_bytes``), read at most every few seconds; None if it cannot
        be read."""
        now = time.monotonic()
        if now - self._disk_checked >= DISK_CHECK_S:
            self._disk_checked = now
            try:
                self._disk_free = self.store.free_bytes() / 1e6
            except OSError:  # the directory gone, a network share away: the writes will say so
                self._disk_free = None
        return self._disk_free

    def base_calibration(self) -> dict[str, Any] | None:
        """The base camera's calibration the frames carry (``serve --base-calibration``, the saved one the console
        started with, or one it ran), or None."""
        camera = self.session.backend.base_camera
        if not isinstance(camera, CalibratedBaseCamera):
            return None
        file = None if self._calibration_file is None else str(self._calibration_file)
        return {"file": file, **camera.calibration.as_dict()}

    viewer_count: Callable[[], int] = staticmethod(lambda: 0)
    """How many browsers show the 3D scene (the app plugs in the viser server's count)."""

    cloud_point_count: Callable[[], int] = staticmethod(lambda: 0)
    """How many points the 3D scene's cloud draws, after the thinning (the app plugs in the scene's count)."""

    @property
    def busy(self) -> bool:
        return self._worker is not None and self._worker.is_alive()

    def berries(self) -> list[dict[str, Any]]:
        out = []
        for b in self.pipeline.berries.all():
            d = b.as_dict()
            out.append(
                {
                    "id": d["id"],
                    "p_base_m": d["p_base_m"],
                    "confidence": d["confidence"],
                    "ripe": d["ripe"],
                    "state": self.berry_states.get(b.id, "candidate"),
                    "n_views": d["n_views"],
                    "sigma_m": d["sigma_m"],
                    "passed_over": b.id in self._passed_over,  # Next berry skips it until the next scan
                }
            )
        return out

    def plan(self, plan_id: str) -> dict[str, Any]:
        plan = self.pipeline.plans.get(plan_id)
        if plan is None:
            raise NotFoundError(f"no plan {plan_id!r}")
        return plan.as_dict()

    def trials(self, run_id: int | None = None, **page: Any) -> list[dict[str, Any]]:
        """Trials, oldest first: ``Store.trials`` (``page``: its ``limit``, ``before`` and ``to_review``), of one run
        (NotFoundError for a run the store does not hold) or of all."""
        self._require_run(run_id)
        return [self._as_ended(t) for t in self.store.trials(run_id=run_id, **page)]

    def count_trials(self, run_id: int | None = None, to_review: bool = False) -> int:
        """How many trials there are, of one run or of all (``to_review``: only the failures to review)."""
        self._require_run(run_id)
        return self.store.count_trials(to_review=to_review, run_id=run_id)

    def _require_run(self, run_id: int | None) -> None:
        if run_id is not None and not self.store.has_run(run_id):
            raise NotFoundError(f"no run {run_id}; GET /api/runs lists them")

    def trial(self, trial_id: int) -> dict[str, Any]:
        try:
            return self._as_ended(self.store.trial(trial_id))
        except KeyError:
            raise NotFoundError(f"no trial {trial_id}") from None

    def _as_ended(self, trial: dict[str, Any]) -> dict[str, Any]:
        """A trial as it ended, though the disk has not taken its outcome yet (``recorded`` false until it does):
        the store still reads it as running."""
        unwritten = self._unwritten.get(trial["id"])
        if unwritten is None:
            return {**trial, "recorded": True}
        status, ttr, final_error, detail, cause = unwritten
        return {
            **trial,
            "status": status,
            "outcome": status,
            "time_to_reach_s": ttr,
            "final_error_m": final_error,
            "detail": detail,
            "auto_cause": cause,
            "recorded": False,
        }

    def keyframes(self, trial_id: int) -> list[dict[str, Any]]:
        """A trial's kept tip frames, oldest first: frame index, time (and seconds since the first kept frame),
        the boxes the servo saw on it, and the URL of its image."""
        self.trial(trial_id)  # an unknown trial is a 404, not an empty list
        frames = self.store.keyframes(trial_id)
        t0 = frames[0]["time_s"] if frames else 0.0
        return [
            {
                "idx": f["idx"],
                "time_s": f["time_s"],
                "since_first_s": f["time_s"] - t0,
                "boxes": f["boxes"],
                "url": f"/api/trials/{trial_id}/keyframes/{f['idx']}.jpg",
            }
            for f in frames
        ]

    def keyframe_jpeg(self, trial_id: int, idx: int, boxes: bool = True) -> bytes:
        """One keyframe's JPEG: as stored (the plain image, training data), or with the servo's boxes drawn."""
        frame = self.store.keyframe(trial_id, idx)
        if frame is None:
            self.trial(trial_id)
            raise NotFoundError(f"trial {trial_id} has no keyframe {idx}; /api/trials/{trial_id}/keyframes lists them")
        try:
            jpeg = frame["path"].read_bytes()
        except FileNotFoundError:
            raise NotFoundError(
                f"keyframe {idx} of trial {trial_id} is in the store, but not {frame['path']}"
            ) from None
        if not boxes:
            return jpeg
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise NotFoundError(f"keyframe {idx} of trial {trial_id}: {frame['path']} is not a readable JPEG")
        return encode_tip_jpeg(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), frame["boxes"], quality=90)

    def summary(self, run_id: int | None = None) -> dict[str, Any]:
        """Table I, of every trial or of one run's (NotFoundError for a run the store does not hold)."""
        self._require_run(run_id)
        return self.store.summary(run_id)

    def runs(self) -> list[dict[str, Any]]:
        """Every console start, this one last (``run_id``)."""
        return self.store.runs()

    def trials_csv(self, run_id: int | None = None) -> str:
        """Every trial, or one run's, as CSV."""
        buf = io.StringIO()
        cols = ["id", "run_id", "scene", "berry_id", "plan_id", "status", "time_to_reach_s", "final_error_m"]
        w = csv.writer(buf)
        w.writerow(
            [*cols, "failure_cause", "failure_source", "auto_cause", "failure_note", "outcome", "outcome_source"]
        )
        for t in self.trials(run_id=run_id):
            f = t["failure"] or {}
            w.writerow(
                [
                    *(t[c] for c in cols),
                    f.get("cause"),
                    f.get("source"),
                    t["auto_cause"],
                    f.get("note"),
                    t["outcome"],
                    t["outcome_source"],
                ]
            )
        return buf.getvalue()

    # ----------------------------------------------------------------- actions
    def _launch(self, target: Callable[..., None], name: str, *args: Any) -> None:
        """Run ``target(*args)`` as the console's worker, the one thread that drives the arm until it ends."""
        self._finishing.clear()
        self._worker = threading.Thread(target=target, args=args, name=name, daemon=True)
        self._worker.start()

    def robot_failed(self, exc: RobotError, found_by: str = "action") -> str:
        """Keep and announce what the robot failed with; returns the words for the operator. ``found_by``: see
        ``robot_error_from``."""
        self.robot_error, self.robot_error_from = f"the robot failed: {exc}", found_by
        log.error("%s", self.robot_error)
        self.notify(self.robot_error)
        return self.robot_error

    def robot_unreadable(self, exc: RobotError, found_by: str) -> None:
        """A read of the robot failed (``found_by`` "reads" or "idle"); kept unless a failure is already kept."""
        if self.robot_error is None:
            self.robot_failed(exc, found_by)

    def robot_readable(self, found_by: str) -> None:
        """The reads that found the kept failure went through again: it is over."""
        if self.robot_error is not None and self.robot_error_from == found_by:
            self.robot_error = self.robot_error_from = None
            log.info("the robot answers again (%s)", found_by)
            self.notify("the robot answers again")

    def _write_unwritten(self) -> None:
        """Write the outcomes of trials the disk refused, while it takes them."""
        for trial_id, args in list(self._unwritten.items()):
            try:
                self.store.finish_trial(trial_id, *args)
            except StorageError:
                return
            del self._unwritten[trial_id]
            log.info("trial %d's outcome is written now", trial_id)
            self._emit("trial", self.trial(trial_id))

    def _keep(self, write: Callable[..., object], *args: Any) -> None:
        """Write a record the operator's action does not wait on (berries, plans): with the disk full the action
        still goes through, and the page shows the store's error (``store_error`` in the state)."""
        try:
            write(*args)
        except StorageError as exc:
            log.error("%s", exc)

    def _back_out_first(self) -> str:
        """What to do before an action that starts from the scanning pose, the arm being elsewhere."""
        if self.robot_error is not None:  # Back out would meet the same failure
            return f"{self.robot_error}; once it answers again, back the arm out first"
        return "back the arm out first"

    def _require_idle(self, action: str) -> None:
        worker = self._worker
        if worker is not None and self._finishing.is_set():
            worker.join(timeout=FINISHING_S)  # its outcome is out; what is left is telling the listeners (no lock)
        if worker is not None and worker.is_alive():
            doing = "a trial, or the retreat after one"
            if worker.name.startswith("calibration"):  # running, bringing the arm back, or telling its outcome
                doing = "the base camera's calibration"
            raise ConflictError(
                f"cannot {action} while the arm is busy (state {self.pipeline.state.value}: {doing}); wait for it"
                " to finish or stop it first"
            )

    def scan(self) -> list[dict[str, Any]]:
        """Sweep the base camera; returns when finished (or stopped: ``last_scan`` says which), with every berry
        known."""
        with self._lock:
            self._require_idle("scan")
            self._write_unwritten()
            if self.pipeline.state == State.AWAIT_APPROVAL and self.pipeline.current_plan is not None:
                self.pipeline.reject(self.pipeline.current_plan.id)
            self.last_scan = {**self.last_scan, "views": 0, "stopped": False}
            self._passed_over.clear()  # the plants may have moved: every berry is worth a plan again
            with self.session.driving():
                self.pipeline.scan()
            self.robot_error = self.robot_error_from = None  # it answered a whole scan
            self.last_scan["stopped"] = self.pipeline.state == State.FAILED  # where a stopped scan ends
            berries = self.berries()
            self._keep(self.store.put_berries, self.run_id, berries)
            self._emit("berries", {"berries": berries})
            return berries

    def select_target(self, berry_id: str) -> dict[str, Any]:
        """Make a berry the target and plan its approach: the plan is "proposed" or "unreachable"."""
        with self._lock:
            self._require_idle("select a target")
            self._write_unwritten()
            if berry_id not in self.pipeline.berries:
                known = ", ".join(b.id for b in self.pipeline.berries.all()) or "none (scan first)"
                raise NotFoundError(f"no berry {berry_id!r}; known berries: {known}")
            for b, s in list(self.berry_states.items()):
                if s == "selected":
                    self.berry_states[b] = "candidate"
            self.berry_states[berry_id] = "selected"
            plan = self.pipeline.select(berry_id).as_dict()
            if plan["status"] != "proposed":
                self._passed_over.add(berry_id)  # Next berry need not plan it again before the next scan
            self._keep(self.store.put_plan, self.run_id, plan)
            self._emit("berries", {"berries": self.berries()})
            return plan

    def select_next(self, passing_over: str | EllipsisType | None = ...) -> dict[str, Any]:
        """Plan the next ripe berry, nearest to the robot first, so an operator can work down a row with Next and
        Approve. Skipped: berries already tried (reached or failed) and those passed over since the last scan
        (their plan unreachable or rejected, whether Next or the operator's click planned it). A plan awaiting
        approval is rejected and passed over: Next is also "not this one". ``passing_over``, when given: the plan
        the caller saw waiting (None: none); ConflictError if another waits, which someone else planned meanwhile
        and the caller has not seen. Returns ``{"plan": ..., "passed_over": [...]}``; NotFoundError when no berry
        is left."""
        with self._lock:
            self._require_idle("plan the next berry")
            passed: list[dict[str, Any]] = []
            current = self.pipeline.current_plan
            if self.pipeline.state != State.AWAIT_APPROVAL:
                current = None
            if passing_over is not ... and current is not None and current.id != passing_over:
                seen = "none" if passing_over is None else f"plan {passing_over}"
                raise ConflictError(
                    f"plan {current.id} for berry {current.berry_id} is waiting, planned since you saw {seen}; approve"
                    " or reject it, or press Next again to pass it over"
                )
            if current is not None:
                self.reject(current.id)
                passed.append({"berry_id": current.berry_id, "plan_id": current.id, "why": "rejected"})
            queue = sorted(
                (b for b in self.berries() if b["ripe"] and b["state"] in ("candidate", "selected")),
                key=lambda b: math.hypot(b["p_base_m"][0], b["p_base_m"][1]),
            )
            for b in queue:
                if b["id"] in self._passed_over:
                    continue
                plan = self.select_target(b["id"])
                if plan["status"] == "proposed":
                    return {"plan": plan, "passed_over": passed}
                self.berry_states[b["id"]] = "candidate"
                passed.append({"berry_id": b["id"], "plan_id": plan["id"], "why": f"unreachable: {plan['reason']}"})
            states = [b["state"] for b in self.berries()]
            left = f"{states.count('reached')} reached, {states.count('failed')} failed"
            now = f"; this time {', '.join(p['berry_id'] + ' ' + p['why'] for p in passed)}" if passed else ""
            raise NotFoundError(
                f"no ripe berry left to plan ({left}, {len(self._passed_over)} passed over since the last scan{now});"
                " scan again, or pick one in the 3D view"
            )

    def approve(self, plan_id: str) -> int:
        """Start executing a proposed plan; returns the new trial's id at once (the trial runs on)."""
        with self._lock:
            self._require_idle("approve a plan")
            plan = self.pipeline.plans.get(plan_id)
            if plan is None:
                raise NotFoundError(f"no plan {plan_id!r}")
            if plan is not self.pipeline.current_plan or self.pipeline.state != State.AWAIT_APPROVAL:
                raise ConflictError(f"plan {plan_id} is {plan.status}; only the current proposed plan can be approved")
            self._write_unwritten()
            calibration = self.base_calibration()
            if calibration is not None:  # what a reviewer needs of it; the file holds the rest
                calibration = {k: calibration[k] for k in ("file", "made_at", "rms_m", "n_used", "pan_offset_rad")}
            trial_id = self.store.start_trial(  # first: a trial the disk cannot record does not start (507)
                self.run_id, plan.berry_id, plan.id, self.settings.scene, base_calibration=calibration
            )
            if self._calibration_start_q is not None:  # the trial's own path starts wherever the arm is
                self._calibration_start_q = None
                if self.calibration_run is not None:
                    self.calibration_run["arm_away"] = False
            self._trial_id = trial_id
            self._frame_count = 0
            self._last_trial_frame, self._last_trial_frame_kept = None, False
            t_selected = self.session.backend.clock.now()
            self._emit("trial", {"id": trial_id, "status": "running", "plan_id": plan_id})
            self._launch(self._run_trial, f"trial-{trial_id}", trial_id, plan_id, t_selected)
            return trial_id

    def _run_trial(self, trial_id: int, plan_id: str, t_selected: float) -> None:
        berry_id = self.pipeline.plans[plan_id].berry_id
        p_base = self.pipeline.plans[plan_id].p_base_berry_m.tolist()
        outcome: TrialOutcome | None = None
        detail = ""
        cause: str | None = FailureCause.PLANNING_FAILURE.value
        final_error = None
        with self.session.driving():
            try:
                outcome = self.pipeline.approve(plan_id)
                self.robot_error = self.robot_error_from = None  # it answered a whole trial
                cause, detail = outcome.cause, outcome.detail
                if self.judge is not None and cause != FailureCause.ABORTED.value:
                    cause, final_error, detail = self.judge(berry_id, p_base, t_selected, cause)
            except RobotError as exc:  # the robot itself failed (a device, the simulator's process): not a cause
                cause, detail = FailureCause.ABORTED.value, self.robot_failed(exc)  # of the taxonomy's; it ended it
            except Exception as exc:  # the trial must end in the store whatever happened; the error is kept there
                detail = f"internal error: {exc!r}"
        status = "succeeded" if cause is None else ("aborted" if cause == FailureCause.ABORTED.value else "failed")
        ttr = outcome.time_to_reach_s if outcome is not None else None
        last = self._last_trial_frame  # the trial's frames come from this thread, so the pipeline has sent them all
        if last is not None and last.trial_id == trial_id and not self._last_trial_frame_kept:
            self.publisher.keyframe(last)
        self.publisher.flush()  # the trial's keyframes are in the store before it reads as finished
        if self.pipeline.state != State.DONE:
            try:
                self.session.backend.arm.open_gripper()  # let go of what a failed grasp closed on; a berry stays held
            except RobotError as exc:  # the trial is still written down
                self.robot_failed(exc)
        try:
            self.store.finish_trial(trial_id, status, ttr, final_error, detail, cause)
        except StorageError as exc:  # the disk full: the arm is still brought back; the page shows store_error
            self._unwritten[trial_id] = (status, ttr, final_error, detail, cause)
            log.error("trial %d ended %s (%s) but %s", trial_id, status, detail, exc)
            self.notify(f"trial {trial_id} ended {status}, but {exc}; it is written once the disk takes it")
        self.berry_states[berry_id] = "reached" if status == "succeeded" else "failed"
        with self._lock:
            self._trial_id = None
        retreat = (
            self.settings.retreat_after_trial
            and self.pipeline.state in (State.DONE, State.FAILED)
            and self.robot_error is None  # a robot that failed is not driven further
        )
        if not retreat:
            self._finishing.set()
        self._emit("trial", self.trial(trial_id))
        self._emit("berries", {"berries": self.berries()})
        if retreat:
            with self.session.driving():
                try:
                    self.pipeline.retreat()  # ends in SELECT, or FAILED with the reason in the state's detail
                except RobotError as exc:
                    self.robot_failed(exc)

    def retreat(self) -> dict[str, Any]:
        """Back the arm out of the plant and return it to the pose it scanned from, after a trial (also one the
        console left in place: ``--no-retreat``, or a stop). Returns at once; the arm moves on, stoppable."""
        with self._lock:
            self._require_idle("retreat")
            state = self.pipeline.state
            if self._calibration_start_q is not None and state not in (State.DONE, State.FAILED):
                return self._start_calibration_return()
            if state not in (State.DONE, State.FAILED):
                raise ConflictError(f"the retreat follows a trial; the pipeline is {state.value}")
            self._launch(self._run_retreat, "retreat")
            return self.state()

    def _run_retreat(self) -> None:
        with self.session.driving():
            self.pipeline.retreat(despite_stop=True)

    def reject(self, plan_id: str) -> dict[str, Any]:
        with self._lock:
            self._require_idle("reject a plan")
            if plan_id not in self.pipeline.plans:
                raise NotFoundError(f"no plan {plan_id!r}")
            try:
                self.pipeline.reject(plan_id)
            except RuntimeError as exc:
                raise ConflictError(str(exc)) from None
            plan = self.pipeline.plans[plan_id]
            self.berry_states[plan.berry_id] = "candidate"
            self._passed_over.add(plan.berry_id)  # not offered by Next berry again before the next scan
            self._keep(self.store.put_plan, self.run_id, plan.as_dict())
            self._emit("berries", {"berries": self.berries()})  # its sphere and row are no longer "selected"
            return plan.as_dict()

    def replan(self, plan_id: str, offset_m: float | None = None) -> dict[str, Any]:
        with self._lock:
            self._require_idle("re-plan")
            if plan_id not in self.pipeline.plans:
                raise NotFoundError(f"no plan {plan_id!r}")
            if self.pipeline.current_plan is None or self.pipeline.current_plan.id != plan_id:
                raise ConflictError(f"plan {plan_id} is not the current plan")
            low, high = REPLAN_OFFSET_M
            if offset_m is not None and not low <= offset_m <= high:
                raise InvalidInput(f"offset_m must be within {low}-{high} m, got {offset_m}", "offset_m")
            try:
                plan = self.pipeline.replan(offset_m).as_dict()
            except RuntimeError as exc:
                raise ConflictError(str(exc)) from None
            self._keep(self.store.put_plan, self.run_id, plan)
            return plan

    def stop(self) -> dict[str, Any]:
        """Halt the arm now (any state); a running trial ends as aborted, a retreat or a calibration where the arm is,
        and no back-out follows (the page's Back out, ``retreat``, brings the arm back when the operator says).
        Answers once the arm is at rest (it brakes at its acceleration limit: tens of milliseconds), or after
        ``STOP_SETTLE_S``."""
        self._calibration_stop.set()
        self.pipeline.stop()
        worker = self._worker
        if worker is not None:
            worker.join(timeout=5.0)
        t0 = time.monotonic()
        while self.session.backend.arm.is_moving() and time.monotonic() - t0 < STOP_SETTLE_S:
            time.sleep(0.01)
        return self.state()

    def tag_failure(self, trial_id: int, cause: str | None, note: str = "") -> dict[str, Any]:
        """The operator's verdict on a finished trial: ``cause`` the failure they saw, or None when it did not
        fail. It decides the trial's ``outcome``, the summary and, for the berry's latest trial in this run, the
        berry's state (its colour in the 3D view); the robot's own ``status`` and cause are kept."""
        if cause is not None and cause not in CAUSES:
            raise InvalidInput(f"unknown cause {cause!r}; use one of: {', '.join(CAUSES)}", "cause")
        self._write_unwritten()
        if trial_id in self._unwritten:  # the store holds it as running: a tag waits for its outcome to be written
            raise StorageError(f"trial {trial_id}'s outcome is not written yet: {self.store.write_error}")
        trial = self.trial(trial_id)
        if trial["status"] not in FINISHED:
            raise ConflictError(f"trial {trial_id} is still {trial['status']}; tag it once it has finished")
        updated = self._as_ended(self.store.tag_failure(trial_id, cause, note))
        self._emit("trial", updated)
        berry = updated["berry_id"]
        latest = self.store.latest_trial(self.run_id, berry)
        if latest == trial_id and self.berry_states.get(berry) in ("reached", "failed"):  # the sphere follows it
            self.berry_states[berry] = "reached" if updated["outcome"] == "succeeded" else "failed"
            self._emit("berries", {"berries": self.berries()})
        return updated

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        t0 = time.monotonic()
        while self.busy and time.monotonic() - t0 < timeout_s:
            time.sleep(0.02)
        return not self.busy

    # ----------------------------------------------------------------- the base camera's calibration
    def calibration(self) -> dict[str, Any]:
        """What ``GET /api/calibration/base-camera`` answers: the calibration the frames carry, the last run, and
        what the operator is told before one starts."""
        return {
            "applied": self.base_calibration(),
            "note": self.base_calibration_note,
            "last_run": None if self.calibration_run is None else dict(self.calibration_run),
            "instructions": instructions(self.session.simulator is None, self.calibration_config.poses),
            "simulated": self.session.simulator is not None,
        }

    def calibrate_base_camera(self, keep_plants: bool = False) -> dict[str, Any]:
        """Start calibrating the base camera with a ball between the fingers (``robot.base_calibration``); returns
        the run at once, which goes on in a worker (stoppable). On success the frames carry the new pose at once,
        the file is written to the data folder, and the berries found so far are forgotten: they were placed with
        the old pose, so the next step is a scan. The simulator takes the plants away while it runs unless
        ``keep_plants``, which calibrates in front of the row as it stands (the real robot calibrates wherever it
        stands, so there it changes nothing)."""
        with self._lock:
            self._require_idle("calibrate the base camera")
            if self._calibration_start_q is not None:
                raise ConflictError(
                    "the arm is where a stopped calibration left it; bring it back first (Back out, POST /api/retreat)"
                )
            state = self.pipeline.state
            if state == State.AWAIT_APPROVAL and self.pipeline.current_plan is not None:
                self.reject(self.pipeline.current_plan.id)
            elif state not in (State.IDLE, State.SELECT):
                raise ConflictError(
                    f"the calibration starts from the pose the arm scans from; the pipeline is {state.value}: "
                    f"{self._back_out_first()}"
                )
            config = self.calibration_config
            self._calibration_stop.clear()
            simulated = self.session.simulator is not None
            self.calibration_run = {
                "status": "running",
                "poses_total": config.poses,
                "poses_done": 0,
                "ball_seen": 0,
                "views_total": config.looks,
                "views_looked": 0,
                "targets": [],
                "plants": ("kept" if keep_plants else "taken away") if simulated else None,
                "detail": "looking at the views with the arm still, then moving the ball through its poses",
                "arm_away": False,
                "started_s": self.session.backend.clock.now(),
            }
            self._emit("calibration", dict(self.calibration_run))
            self._launch(self._run_calibration, "calibration")
            return dict(self.calibration_run)

    def _run_calibration(self) -> None:
        run = self.calibration_run
        assert run is not None
        backend = self.session.backend
        camera = backend.base_camera
        raw = camera.camera if isinstance(camera, CalibratedBaseCamera) else camera  # fit the uncorrected pose
        uncorrected = replace(backend, base_camera=raw)
        simulator = self.session.simulator
        q_start = backend.arm.joint_state().positions_rad.copy()
        reports: list[PoseReport] = []
        self._calibration_trail = Trail()

        def on_pose(report: PoseReport) -> None:
            reports.append(report)
            run["poses_done"] += 1
            run["ball_seen"] += report.observation is not None
            run["targets"] = [*run["targets"], ball_target(report)]  # a new list: emitted copies keep theirs
            self._emit("calibration", dict(run))

        def on_look(views: int) -> None:
            run["views_looked"] = views
            self._emit("calibration", dict(run))

        with self.session.driving():
            try:
                calibration, _ = calibrate_on(
                    uncorrected, simulator, self.pipeline.detector, self.calibration_config, on_pose,
                    self._calibration_stop.is_set, open_space=run["plants"] != "kept",
                    trail=self._calibration_trail, on_look=on_look,
                )  # fmt: skip
                calibration = stamped(calibration, self._robot_identity)
                target = self.settings.data_dir / SAVED_FILE
                path: Path | None = target
                replaced: bool | None = None
                try:
                    replaced, where = save_keeping_previous(calibration, target), f"written to {target}"
                except OSError as exc:  # the fit is not lost: it applies until the console stops
                    path, where = None, f"NOT written to {target} ({exc}): it applies until the console stops"
                self._calibration_undo = (camera, self._calibration_file, self.base_calibration_note, replaced)
                backend.base_camera = CalibratedBaseCamera(raw, calibration)
                self._calibration_file = path
                self.base_calibration_note = None  # what the start said is stale now
                assert calibration.rms_m is not None and calibration.rms_before_m is not None
                done: dict[str, Any] = dict(
                    status="done",
                    file=None if path is None else str(path),
                    calibration=calibration.as_dict(),
                    detail=(
                        f"ball seen at {run['ball_seen']} of {run['poses_done']} poses; residual "
                        f"{calibration.rms_before_m * 1000:.1f} mm uncorrected, {calibration.rms_m * 1000:.1f} mm "
                        f"calibrated; {where}. The berries found before were forgotten: scan again"
                    ),
                    undoable=True,
                    skipped=dict(skipped_reasons(reports)),
                    poses=pose_residuals(reports, calibration),
                )
                if simulator is not None:  # the simulator knows where the camera really is
                    before, after = pose_error(uncorrected, simulator.T_base_camera_true, calibration)
                    done["sim_pose_error_m"] = {"before": before, "after": after}
                self._forget_berries()
                self.scan_frames = [backend.base_camera.capture()]  # the 3D view's cloud, with the new pose
                run.update(done)  # "done" once nothing is left to do but tell the listeners
            except CalibrationStopped:
                run.update(status="stopped", detail="the arm halted where it was; Back out brings it to where it began")
            except CalibrationFailed as exc:
                detail, skipped = str(exc), dict(skipped_reasons(reports))
                if run["plants"] == "kept" and skipped.get(INTO_PLANTS):
                    detail += " In the simulator: calibrate again without keeping the plants."
                run.update(status="failed", detail=detail, skipped=skipped)
            except RobotError as exc:  # the robot itself failed (a device, the simulator's process)
                run.update(status="failed", detail=self.robot_failed(exc))
            except Exception as exc:  # the run must end with its reason whatever happened
                log.exception("the base camera's calibration failed")
                run.update(status="failed", detail=f"internal error: {exc!r}")
            try:
                q_end = backend.arm.joint_state().positions_rad
            except RobotError:  # no answer: Back out would not get one either
                q_end = q_start
            away = run["status"] != "done" and not np.allclose(q_end, q_start, atol=0.01)
            run["arm_away"] = bool(away)
            self._calibration_start_q = q_start if away else None
            run["ended_s"] = backend.clock.now()
        self._finishing.set()
        self._emit("calibration", dict(run))
        self._emit("berries", {"berries": self.berries()})

    def undo_calibration(self) -> dict[str, Any]:
        """Go back to what the last finished calibration replaced: the base camera's pose it had before (calibrated
        or not) and the data folder's file (the undone one is kept as ``undone_path``). The berries are forgotten
        again, since the undone pose placed them."""
        with self._lock:
            self._require_idle("undo the base camera's calibration")
            run, undo = self.calibration_run, self._calibration_undo
            if run is None:
                raise ConflictError("there is no calibration to undo: none has run since the console started")
            if undo is None or not run.get("undoable"):
                raise ConflictError(f"there is no calibration to undo: the last run is {run['status']}")
            state = self.pipeline.state
            if state == State.AWAIT_APPROVAL and self.pipeline.current_plan is not None:
                self.reject(self.pipeline.current_plan.id)
            elif state not in (State.IDLE, State.SELECT):
                raise ConflictError(f"the pipeline is {state.value}: {self._back_out_first()}")
            camera, file, note, replaced = undo
            undone = None
            if replaced is not None:  # the run's file was written: the folder goes back too
                try:
                    undone = undo_save(self.settings.data_dir / SAVED_FILE, replaced)
                except OSError as exc:  # someone moved the files meanwhile: change nothing, say what is missing
                    raise ConflictError(
                        f"the data folder's calibration files changed since the run ({exc}); nothing was undone"
                    ) from None
            kept = "" if undone is None else f" (kept as {undone})"
            backend = self.session.backend
            backend.base_camera = camera
            self._calibration_file, self.base_calibration_note = file, note
            self._calibration_undo = None
            made = (run.get("calibration") or {}).get("made_at")
            run.update(
                status="undone",
                undoable=False,
                undone_file=None if undone is None else str(undone),
                detail=(
                    f"the calibration made {made} was undone{kept}; the base camera is back to the pose it had "
                    "before. The berries found before were forgotten: scan again"
                ),
            )
            self._forget_berries()
            self.scan_frames = [backend.base_camera.capture()]
            self._emit("calibration", dict(run))
            self._emit("berries", {"berries": self.berries()})
            return dict(run)

    def _forget_berries(self) -> None:
        """The berries, their states and the scan's views were placed with the old camera pose. The next scan's
        berries get new ids; the store keeps the old ones as they were found."""
        with self._lock:
            self.pipeline.berries.clear()
            self.pipeline.current_plan = None
            self.berry_states.clear()
            self.scan_frames = []

    def _start_calibration_return(self) -> dict[str, Any]:
        run = self.calibration_run
        assert run is not None and self._calibration_start_q is not None
        q_start = self._calibration_start_q
        self._calibration_stop.clear()
        previous = run["status"]
        run.update(status="returning", detail="bringing the arm back to where the calibration began")
        self._emit("calibration", dict(run))

        def go() -> None:
            backend = self.session.backend
            simulator = self.session.simulator
            with self.session.driving():
                try:
                    # The way back is in the world the calibration went out in: facing open space in the
                    # simulator, unless it ran in front of the row.
                    with facing_open_space(None if run["plants"] == "kept" else simulator):
                        return_arm(
                            backend, q_start, self.calibration_config, self._calibration_stop.is_set,
                            trail=self._calibration_trail,
                        )  # fmt: skip
                    if self.session.simulator is None:
                        backend.arm.open_gripper()  # let go of the ball, as a finished calibration does
                    run.update(status=previous, arm_away=False, detail="the arm is back where the calibration began")
                    self._calibration_start_q = None
                except CalibrationFailed as exc:  # stopped again, a fault, or no clear path
                    run.update(status=previous, detail=f"on the way back: {exc}")
                except Exception as exc:  # the arm refused the move (its controller's fault): say so, stay returnable
                    log.exception("bringing the arm back after a calibration failed")
                    run.update(status=previous, detail=f"on the way back: {exc!r}")
            self._finishing.set()
            self._emit("calibration", dict(run))

        self._launch(go, "calibration-return")
        return self.state()
