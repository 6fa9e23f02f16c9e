"""Harvest experiments: autonomous Detect2Grasp trials in fresh simulated rows, judged by the scorer.

Protocol (after the paper's lab tests): each trial grows a new row from the seed, picks one ripe target
berry 30-45 cm from the base camera and within the arm's reach (60% of trials on the periphery, 40% under
the canopy), scans, and lets the pipeline select the scanned berry nearest that target (what an operator's
click does), then runs it autonomously. The pipeline sees only robot/'s interfaces; the target's truth is
used to choose it and, by the scorer, to judge the result.

With ``targets_per_row`` above 1, a row serves that many trials in turn, closer to a real harvest: one scan,
then for each target the trial and the retreat to the ready pose, then the next target from there. A clean
grasp plucks its berry (``sim.scorer.plucked_berry``), which the retreat carries out and drops in the bin at the
ready pose, so later targets see the plant without it. Stems the arm touches while it retreats are counted for
that trial, apart from its score.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from perception.camera import Intrinsics
from perception.detection import Detector
from robot.base_calibration import BaseCalibrationConfig, calibrated_backend
from robot.calibration import load as load_calibration
from robot.collision import CollisionModel
from robot.errors import CalibrationFailed
from robot.events import Subscriber
from robot.interfaces import RobotBackend
from robot.kinematics import GRASP_FRAME, ArmKinematics
from robot.outcomes import FailureCause
from robot.pipeline import Pipeline, PipelineConfig
from robot.planning import Planner
from robot.scan import BerryEstimate
from robot.states import State
from sim.backend import make_sim_backend
from sim.calibration import calibrate_with_ball
from sim.config import get_scene
from sim.plants import Berry
from sim.render import render
from sim.scorer import score, stem_contacts_since
from sim.truth import berry_views
from sim.world import SimWorld


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    scene: str = "base"
    use_tip_camera: bool = True
    target_noise_std_m: float = 0.0
    """Zero-mean Gaussian noise added to the target position, per axis (the paper's corrupted depth: 7.5 cm)."""
    noise_along_ray: bool = False
    """Keep only the noise's component along the base camera's line of sight to the berry: a depth error, the
    bearing kept. The same draws as per axis, so trial for trial the error is the per-axis error's depth part,
    with the same spread (7.5 cm) along the ray."""


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("base", "Lab-like row at 1x light, tip-camera servoing (paper: 87.5%, 9.35 +- 3.58 s)."),
        Scenario(
            "base_depth_only",
            "No tip camera: straight to the base camera's estimate, then close (paper: 0%, 6.8 cm error).",
            use_tip_camera=False,
        ),
        Scenario(
            "corrupted_depth",
            "Gaussian noise of 7.5 cm per axis on the target position (paper: 46.7%, 8.55 +- 1.12 s).",
            target_noise_std_m=0.075,
        ),
        Scenario(
            "corrupted_depth_ray",
            "corrupted_depth's noise along the base camera's line of sight only: a depth error, the bearing kept "
            "(the paper's words allow either; not in its table).",
            target_noise_std_m=0.075,
            noise_along_ray=True,
        ),
        Scenario("light_13x", "Studio lights at 13x (paper, Table I: 60%, 8.84 +- 2.94 s).", scene="light_13x"),
        Scenario("light_20x", "Studio lights at 20x (paper: 80%, 11.89 +- 7.55 s).", scene="light_20x"),
        Scenario(
            "light_20x_exposed",
            "Studio lights at 20x, cameras that expose before they clip: colour kept, shade dark (not in the paper).",
            scene="light_20x_exposed",
        ),
        Scenario(
            "high_tunnel",
            "Full trusses of 4-8 berries (paper, outdoor high tunnel: 85%, 10.98 +- 5.81 s).",
            scene="high_tunnel",
        ),
    )
}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}") from None


@dataclass(frozen=True)
class HarvestConfig:
    camera_distance_m: tuple[float, float] = (0.30, 0.45)
    reach_margin_m: float = 0.02
    """Targets lie at least this far inside the arm's reach (from the shoulder, for the grasp centre)."""
    min_visible_fraction: float = 0.5
    """Targets are berries the base camera can see (at least this share of the disc unoccluded in one of the scan's
    views, by ground truth), as in the paper, whose targets were berries its base camera saw."""
    selection_radius_m: float = 0.02
    """The scanned berry nearest the target is selected if it is this close (else: detection failure). Less than
    half the distance between neighbours on a truss, so a neighbour's estimate never stands in for the target."""
    layout_attempts: int = 20
    """Rows regrown (new sub-seeds) until one has a target of the wanted placement."""
    base_calibration: BaseCalibrationConfig | None = None
    """Calibrate the base camera in each row before its scan, with a ball between the fingers, held at these poses
    (``robot.base_calibration``): the row's pan-tilt and mount errors are then mostly taken out. None: not."""
    pipeline: PipelineConfig = field(default_factory=lambda: PipelineConfig(mode="autonomous"))


@dataclass
class TrialRecord:
    berry_id: str
    placement: str
    success: bool
    time_to_reach_s: float | None
    failure_cause: str | None
    final_error_m: float
    detail: str = ""
    pipeline_cause: str | None = None
    pipeline_reached: bool = False
    pipeline_detail: str = ""
    """What the pipeline said of its own outcome (why it stopped, when it did)."""
    plan_detail: str = ""
    """The executed plan's detail: which candidate approach it took (angle, turn, roll) and its caveats."""
    selected_estimate_error_m: float | None = None
    target_noise_m: list[float] | None = None
    """In the corrupted-depth scenarios: the noise added to the selected berry's estimate (base frame, m)."""
    world_seed: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0
    search_poses_tried: int = 0
    servo_frames: int = 0
    row: int = 0
    """Which row (world) the trial ran in; with one target per row, the trial's own index."""
    retreat: str | None = None
    """With several targets per row: "ready" (back at the ready pose), or why the retreat stopped."""
    retreat_stem_contacts: int = 0
    """While retreating from this trial: how many (robot link, stem) pairs touched, a main stem, petiole or
    peduncle reached more than the scorer's tolerance into."""
    picked: bool | None = None
    """With several targets per row: whether the target ended in the bin (plucked, carried out, dropped)."""
    base_calibration: str | None = None
    """With ``HarvestConfig.base_calibration``: the fit's residual and views, or why it failed (the row then ran
    without)."""


def grasp_reach_m(kin: ArmKinematics) -> float:
    """How far from the shoulder the grasp centre gets with the arm stretched."""
    tool = ArmKinematics(kin.model, tool_frame=GRASP_FRAME)
    return tool.max_reach_m


def choose_target(
    world: SimWorld,
    placement: str,
    cfg: HarvestConfig,
    rng: np.random.Generator,
    grasp_reach: float,
    exclude: list[Berry] | None = None,
) -> Berry | None:
    """A target as the protocol wants it, none of ``exclude`` (targets chosen already in this row) and not their
    neighbour (closer than twice ``selection_radius_m``, so that each has its own scanned berry);
    ``grasp_reach`` is ``grasp_reach_m`` of the arm (costly: pass it in)."""
    p_cam = world.T_base_camera_true()[:3, 3]
    shoulder = world.kinematics.shoulder_base
    reach = grasp_reach - cfg.reach_margin_m
    lo, hi = cfg.camera_distance_m
    candidates = [
        b
        for b in world.truth.layout.berries
        if b.ripe
        and b.placement == placement
        and lo <= float(np.linalg.norm(b.center_m - p_cam)) <= hi
        and float(np.linalg.norm(b.center_m - shoulder)) <= reach
        and all(float(np.linalg.norm(b.center_m - e.center_m)) > 2 * cfg.selection_radius_m for e in exclude or [])
    ]
    if not candidates:
        return None
    visible = set(visible_berries(world, cfg.min_visible_fraction, cfg.pipeline.scan.views_rad))
    candidates = [b for b in candidates if b.id in visible]
    return candidates[int(rng.integers(len(candidates)))] if candidates else None


def visible_berries(world: SimWorld, min_fraction: float, views_rad: tuple[tuple[float, float], ...]) -> list[str]:
    """Berries at least ``min_fraction`` visible from the base camera in one of the views (segmentation renders
    at a quarter of the camera's resolution, for speed)."""
    cfg = world.scene.base_camera
    K = Intrinsics.from_vertical_fov(cfg.width_px // 2, cfg.height_px // 2, np.radians(cfg.vfov_deg))
    best: dict[str, float] = {}
    for pan, tilt in views_rad:
        world.teleport(pan_tilt_q=np.array([pan, tilt]))
        T = world.T_base_camera_true()
        result = render(world.client, T, K, cfg.near_m, cfg.far_m, world.scene.lighting)
        for v in berry_views(world, result, T, K):
            best[v.berry_id] = max(best.get(v.berry_id, 0.0), v.visible_fraction)
    world.teleport(pan_tilt_q=np.zeros(2))
    return [b for b, f in best.items() if f >= min_fraction]


def placements_for(trials: int, seed: int, periphery_fraction: float = 0.6) -> list[str]:
    n_periphery = round(trials * periphery_fraction)
    out = ["periphery"] * n_periphery + ["canopy"] * (trials - n_periphery)
    np.random.default_rng([seed, 11]).shuffle(out)
    return out


class Harvester:
    """Runs trials; the detector, kinematics, collision model and calibration are built once."""

    def __init__(
        self,
        scenario: Scenario,
        detector: Detector,
        tip_detector: Detector,
        cfg: HarvestConfig = HarvestConfig(),
        on_event: Subscriber | None = None,
    ) -> None:
        """``on_event`` (optional) hears every event of every row's pipeline: scan, plans, servo frames, outcome."""
        self.scenario = scenario
        self.on_event = on_event
        self.detector = detector
        self.tip_detector = tip_detector
        self.cfg = cfg
        self.pipeline_config = replace(cfg.pipeline, use_tip_camera=scenario.use_tip_camera, mode="autonomous")
        self.calibration = load_calibration()
        self.grasp_reach_m = grasp_reach_m(ArmKinematics.default())
        # The row's simulated robot and world while its trials run (None between rows): for benches that compare
        # what the pipeline saw with the simulator's truth (bench/servo_targets.py).
        self.current_row: tuple[RobotBackend, SimWorld] | None = None

    def run_trial(self, seed: int, index: int, placement: str) -> TrialRecord:
        return self.run_row(seed, index, [placement])[0]

    def run_row(
        self,
        seed: int,
        index: int,
        placements: list[str],
        on_record: Callable[[TrialRecord], None] | None = None,
    ) -> list[TrialRecord]:
        """One row (world) for ``len(placements)`` targets in turn, distinct berries of those placements;
        ``on_record`` hears of each trial as it ends (a progress bar)."""
        rng = np.random.default_rng([seed, index, 3])
        world: SimWorld | None = None
        targets: list[Berry] = []
        world_seed = 0
        for attempt in range(self.cfg.layout_attempts):
            world_seed = int(np.random.SeedSequence([seed, index, attempt]).generate_state(1)[0] % 2**31)
            if world is not None:
                world.close()
            backend, world = make_sim_backend(get_scene(self.scenario.scene), seed=world_seed)
            targets = []
            for placement in placements:
                target = choose_target(world, placement, self.cfg, rng, self.grasp_reach_m, exclude=targets)
                if target is None:
                    break
                targets.append(target)
            if len(targets) == len(placements):
                break
        assert world is not None
        if len(targets) < len(placements):
            world.close()
            wanted = ", ".join(placements)
            raise RuntimeError(f"no row with targets ({wanted}) in {self.cfg.layout_attempts} tries for row {index}")
        try:
            calibrated = None
            if self.cfg.base_calibration is not None:
                backend, calibrated = self._calibrated(backend, world, self.cfg.base_calibration)
            self.current_row = (backend, world)
            pipeline = self._pipeline(backend, world)
            berries = pipeline.scan()
            records: list[TrialRecord] = []
            for target, placement in zip(targets, placements, strict=True):
                wall0, sim0 = time.perf_counter(), world.time_s
                record = self._run(pipeline, berries, backend, world, target, placement, world_seed, rng)
                record.row = index
                record.base_calibration = calibrated
                record.sim_s, record.wall_s = world.time_s - sim0, time.perf_counter() - wall0
                if len(placements) > 1:
                    self._retreat(pipeline, world, record)
                    record.picked = target.id in world.truth.picked
                records.append(record)
                if on_record is not None:
                    on_record(record)
            return records
        finally:
            self.current_row = None
            world.close()

    def _calibrated(
        self, backend: RobotBackend, world: SimWorld, config: BaseCalibrationConfig
    ) -> tuple[RobotBackend, str]:
        """The row's robot with its base camera calibrated (a ball held between the fingers meanwhile)."""
        try:
            calibration, _ = calibrate_with_ball(backend, world, self.detector, config)
        except CalibrationFailed as exc:
            return backend, f"failed: {exc}"
        assert calibration.rms_m is not None
        return calibrated_backend(backend, calibration), (
            f"residual {calibration.rms_m * 1000:.1f} mm on {calibration.n_used} views of the ball"
        )

    def _pipeline(self, backend: RobotBackend, world: SimWorld) -> Pipeline:
        planner = Planner(
            world.kinematics, self.calibration, CollisionModel.from_urdf(world.model), self.pipeline_config.planning
        )
        pipeline = Pipeline(backend, self.detector, planner, self.pipeline_config, tip_detector=self.tip_detector)
        if self.on_event is not None:
            pipeline.events.subscribe(self.on_event)
        return pipeline

    @staticmethod
    def _retreat(pipeline: Pipeline, world: SimWorld, record: TrialRecord) -> None:
        """Back out to the ready pose, as the console does after a trial (a grasped berry is carried out and dropped
        in the bin there, see ``Pipeline.retreat``); the stems the arm touches on the way out are counted for the
        trial it leaves. A trial that never ran (the scan missed its target) left the arm where it was: nothing to
        retreat from."""
        if pipeline.state not in (State.DONE, State.FAILED):
            return
        t0 = world.time_s
        details: list[str] = []
        unsubscribe = pipeline.events.subscribe(
            lambda e: details.append(e.data.get("detail", "")) if e.kind == "state" else None
        )
        try:
            reached = pipeline.retreat()
        finally:
            unsubscribe()
        record.retreat = "ready" if reached else (details[-1] if details else "did not start")
        record.retreat_stem_contacts = len({(c.robot_link, c.object_id) for c in stem_contacts_since(world, t0)})

    def _run(
        self,
        pipeline: Pipeline,
        berries: list[BerryEstimate],
        backend: RobotBackend,
        world: SimWorld,
        target: Berry,
        placement: str,
        world_seed: int,
        rng: np.random.Generator,
    ) -> TrialRecord:
        record = TrialRecord(target.id, placement, False, None, None, float("nan"), world_seed=world_seed)
        near = sorted(berries, key=lambda b: float(np.linalg.norm(b.p_base_m - target.center_m)))
        if not near or np.linalg.norm(near[0].p_base_m - target.center_m) > self.cfg.selection_radius_m:
            record.failure_cause = FailureCause.DETECTION_FAILURE.value
            record.detail = "the base camera's scan did not find the target"
            record.final_error_m = float(np.linalg.norm(world.T_base_frame("grasp_center")[:3, 3] - target.center_m))
        else:
            chosen = near[0]
            record.selected_estimate_error_m = float(np.linalg.norm(chosen.p_base_m - target.center_m))
            override = None
            if self.scenario.target_noise_std_m > 0:
                camera = world.T_base_camera_believed()[:3, 3] if self.scenario.noise_along_ray else None
                noise = target_noise(rng, self.scenario.target_noise_std_m, chosen.p_base_m, camera)
                override = chosen.p_base_m + noise
                record.target_noise_m = [round(float(v), 5) for v in noise]
            t_selected = backend.clock.now()
            outcome = pipeline.harvest(chosen.id, override)
            record.pipeline_cause, record.pipeline_reached = outcome.cause, outcome.reached
            record.pipeline_detail = outcome.detail
            plan = pipeline.plans.get(outcome.plan_id) if outcome.plan_id is not None else None
            record.plan_detail = "" if plan is None else plan.detail
            record.search_poses_tried, record.servo_frames = outcome.search_poses_tried, outcome.servo_frames
            judged = score(world, target.id, t_selected, None if outcome.reached else outcome.cause)
            record.success, record.failure_cause = judged.success, judged.cause
            record.final_error_m, record.detail = judged.final_error_m, judged.detail
            record.time_to_reach_s = outcome.time_to_reach_s
        return record


def target_noise(
    rng: np.random.Generator, std_m: float, p_m: NDArray[np.float64], camera_m: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """Zero-mean Gaussian noise of ``std_m`` per axis for the estimate ``p_m``; given the camera's position, only its
    component along the camera's line of sight to ``p_m`` (the same draws; a depth error of ``std_m``)."""
    noise = rng.normal(0.0, std_m, 3)
    if camera_m is None:
        return noise
    ray = np.asarray(p_m, float) - np.asarray(camera_m, float)
    ray /= np.linalg.norm(ray)
    return float(noise @ ray) * ray


def summarize(records: list[TrialRecord]) -> dict:
    times = [r.time_to_reach_s for r in records if r.success and r.time_to_reach_s is not None]
    failures: dict[str, int] = {}
    for r in records:
        if not r.success and r.failure_cause is not None:
            failures[r.failure_cause] = failures.get(r.failure_cause, 0) + 1
    by_placement = {}
    for p in ("periphery", "canopy"):
        rs = [r for r in records if r.placement == p]
        by_placement[p] = {"trials": len(rs), "success_rate": (sum(r.success for r in rs) / len(rs)) if rs else None}
    errors = [r.final_error_m for r in records if np.isfinite(r.final_error_m)]
    return {
        "trials": len(records),
        "success_rate": sum(r.success for r in records) / len(records) if records else 0.0,
        "time_mean_s": statistics.fmean(times) if times else None,
        "time_std_s": statistics.stdev(times) if len(times) > 1 else (0.0 if times else None),
        "failures": failures,
        "by_placement": by_placement,
        "final_error_mean_m": statistics.fmean(errors) if errors else None,
        "final_error_median_m": statistics.median(errors) if errors else None,
        "wall_over_sim_max": max((r.wall_s / r.sim_s for r in records if r.sim_s > 0), default=None),
        "wall_over_sim_median": statistics.median([r.wall_s / r.sim_s for r in records if r.sim_s > 0])
        if records
        else None,
    }


def run_experiment(
    scenario_name: str,
    trials: int,
    seed: int,
    out: Path | None,
    detector: Detector | None = None,
    tip_detector: Detector | None = None,
    progress: bool = True,
    cfg: HarvestConfig = HarvestConfig(),
    targets_per_row: int = 1,
    on_event: Subscriber | None = None,
) -> dict:
    """``trials`` autonomous trials, ``targets_per_row`` of them in each row (the last row may have fewer);
    ``on_event`` hears each pipeline event (``bench/servo_targets.py`` reads the servo's frames from them)."""
    from tqdm import tqdm

    from perception.learned import LearnedDetector

    if targets_per_row < 1:
        raise ValueError(f"targets_per_row must be at least 1, got {targets_per_row}")
    scenario = get_scenario(scenario_name)
    tip_detector = tip_detector or (detector if detector is not None else LearnedDetector.for_tip_camera())
    detector = detector or LearnedDetector()
    harvester = Harvester(scenario, detector, tip_detector, cfg, on_event)
    records: list[TrialRecord] = []
    placements = placements_for(trials, seed)
    bar = tqdm(total=trials, disable=not progress, unit="trial", desc=f"harvest {scenario.name}")

    def tick(record: TrialRecord) -> None:
        records.append(record)
        bar.update(1)
        bar.set_postfix(success=f"{sum(r.success for r in records)}/{len(records)}")

    for row, start in enumerate(range(0, trials, targets_per_row)):
        harvester.run_row(seed, row, placements[start : start + targets_per_row], on_record=tick)
    bar.close()
    summary = summarize(records)
    if targets_per_row > 1:
        retreats = [r for r in records if r.retreat is not None]
        summary["targets_per_row"] = targets_per_row
        summary["retreats"] = {
            "attempted": len(retreats),
            "reached_ready": sum(r.retreat == "ready" for r in retreats),
            "with_stem_contact": sum(r.retreat_stem_contacts > 0 for r in retreats),
            "picked": sum(bool(r.picked) for r in records),
        }
    result = {
        "scenario": scenario.name,
        "description": scenario.description,
        "seed": seed,
        "calibrate_base_camera": cfg.base_calibration is not None,
        "trials": [asdict(r) for r in records],
        "summary": summary,
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(result, indent=1, default=_json_default))
    return result


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot write {type(o).__name__} to JSON")
