"""The whole operator flow through the REST API of a real uvicorn server, bad input, and a restart."""

from __future__ import annotations

import itertools
import math
import os
import signal
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
import pytest

from robot.base_calibration import INTO_PLANTS
from robot.model import RobotModel
from server.settings import Settings
from tests.live_server import live_server

TOKEN = "api-test"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def wait_finished(c: httpx.Client, trial_id: int, timeout_s: float = 90.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        t = c.get(f"/api/trials/{trial_id}").json()
        if t["status"] != "running":
            return t
        time.sleep(0.2)
    raise AssertionError(f"trial {trial_id} still running after {timeout_s} s")


def wait_not_busy(c: httpx.Client, timeout_s: float = 30.0) -> dict:
    t0 = time.monotonic()
    while (state := c.get("/api/state").json())["busy"] and time.monotonic() - t0 < timeout_s:
        time.sleep(0.2)
    return state


def wait_for(condition: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def arm_joints(state: dict) -> np.ndarray:
    return np.array([v for k, v in sorted(state["joints_rad"].items()) if k.startswith("joint")])


def first_proposed_plan(c: httpx.Client, berries: list[dict]) -> dict:
    for b in sorted((b for b in berries if b["ripe"]), key=lambda b: -b["confidence"]):
        plan = c.post("/api/targets", json={"berry_id": b["id"]}).json()
        if plan["status"] == "proposed":
            return plan
    raise AssertionError("no reachable ripe berry")


@pytest.mark.slow
def test_flow_bad_input_and_restart(tmp_path: Path) -> None:
    settings = Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN)
    with live_server(settings) as url, httpx.Client(base_url=url, headers=AUTH, timeout=60) as c:
        assert c.post("/api/targets", json={"berry_id": "b1"}).status_code == 404  # nothing scanned yet
        start = c.get("/api/state").json()
        assert start["base_calibration"] is None  # no --base-calibration
        r = c.post("/api/scan")
        assert r.status_code == 200
        assert {k: r.json()[k] for k in ("views", "views_total", "stopped")} == {
            "views": 6,
            "views_total": 6,
            "stopped": False,
        }
        berries = r.json()["berries"]
        scanned = c.get("/api/state").json()
        q_scan = arm_joints(scanned)
        assert 0 < start["cloud_points"] < scanned["cloud_points"]  # the startup view's cloud, then the six views'
        assert berries and c.get("/api/berries").json() == berries
        for b in berries:
            assert set(b) >= {"id", "p_base_m", "confidence", "ripe", "state"} and len(b["p_base_m"]) == 3
        # Bad input says what was wrong.
        missing = c.post("/api/targets", json={})
        assert missing.status_code == 422 and "berry_id" in missing.text
        unknown = c.post("/api/targets", json={"berry_id": "nope"})
        assert unknown.status_code == 404 and "known berries" in unknown.json()["detail"]
        assert c.get("/api/plans/p999").status_code == 404
        assert c.get("/api/trials/999").status_code == 404
        assert c.get("/api/trials", params={"limit": 0}).status_code == 422
        assert c.get("/api/trials", params={"limit": "many"}).status_code == 422
        none = c.get("/api/trials", params={"limit": 5, "review": True})
        assert none.json() == [] and none.headers["X-Total-Count"] == "0"
        # Plan until one is reachable, approve it, watch it finish.
        plan = None
        for b in sorted((b for b in berries if b["ripe"]), key=lambda b: -b["confidence"]):
            r = c.post("/api/targets", json={"berry_id": b["id"]})
            assert r.status_code == 201
            plan = r.json()
            assert set(plan) >= {"id", "berry_id", "status", "reason"}
            if plan["status"] == "proposed":
                break
            assert plan["status"] == "unreachable" and plan["reason"]
        assert plan is not None and plan["status"] == "proposed"
        assert c.get(f"/api/plans/{plan['id']}").json()["plane_polygon_m"] is not None
        stale = c.post("/api/targets/next", json={"passing_over": None})  # a client that has not seen this plan
        assert stale.status_code == 409 and f"plan {plan['id']} for berry {plan['berry_id']}" in stale.json()["detail"]
        assert c.post("/api/targets/next", json={"passing_over": 3}).status_code == 422  # a plan id is a string
        assert c.get("/api/state").json()["current_plan"]["id"] == plan["id"]  # neither touched it
        r = c.post(f"/api/plans/{plan['id']}/approve")
        assert r.status_code == 202
        trial_id = r.json()["trial_id"]
        assert c.post(f"/api/plans/{plan['id']}/approve").status_code == 409  # once only
        running = c.get(f"/api/trials/{trial_id}").json()
        if running["status"] == "running":
            assert c.put(f"/api/trials/{trial_id}/failure", json={"cause": "occlusion", "note": ""}).status_code == 409
        trial = wait_finished(c, trial_id)
        assert trial["status"] in ("succeeded", "failed", "aborted")
        assert set(trial) >= {"id", "berry_id", "plan_id", "status", "time_to_reach_s", "failure"}
        assert trial["base_calibration"] is None  # the camera's pose as the backend computes it
        auto = trial["failure"]
        assert (auto is None) == (trial["status"] == "succeeded")
        assert trial["keyframes"] > 0
        # Then the arm backs out of the plant and returns to where it scanned from, ready for the next target.
        state = wait_not_busy(c)
        assert state["state"] == "select", state
        assert len(q_scan) == 6 and np.abs(arm_joints(state) - q_scan).max() < 0.01
        # Tagging: the taxonomy only; the automatic cause is kept.
        bad = c.put(f"/api/trials/{trial_id}/failure", json={"cause": "gremlins", "note": "?"})
        assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "cause"]
        assert "occlusion" in bad.json()["detail"][0]["msg"]  # the same shape as FastAPI's own 422s
        long = c.put(f"/api/trials/{trial_id}/failure", json={"cause": "occlusion", "note": "x" * 2001})
        assert long.status_code == 422 and "2000 characters" in long.text
        assert c.get(f"/api/trials/{trial_id}").json()["failure_history"] == trial["failure_history"]  # nothing kept
        # The operator's verdict counts, against the robot's judgement too: null says the trial did not fail.
        cleared = c.put(f"/api/trials/{trial_id}/failure", json={"cause": None, "note": "held"}).json()
        assert (cleared["outcome"], cleared["outcome_source"], cleared["failure"]) == ("succeeded", "operator", None)
        assert cleared["status"] == trial["status"]  # the robot's own judgement is kept
        assert c.get("/api/summary").json()["rows"][0]["succeeded"] == 1
        assert c.get("/api/trials.csv").text.splitlines()[1].endswith(",succeeded,operator")
        tagged = c.put(f"/api/trials/{trial_id}/failure", json={"cause": "obstruction_in_gripper", "note": "leaf"})
        assert tagged.status_code == 200
        t = tagged.json()
        assert t["failure"] == {"cause": "obstruction_in_gripper", "note": "leaf", "source": "operator"}
        assert t["auto_cause"] == (None if auto is None else auto["cause"]) and t["outcome"] == "failed"
        summary = c.get("/api/summary").json()
        assert summary["rows"][0]["trials"] == 1 and summary["failures"] == {"obstruction_in_gripper": 1}
        assert summary["rows"][0]["succeeded"] == 0
        csv = c.get("/api/trials.csv")
        assert csv.status_code == 200 and "obstruction_in_gripper" in csv.text
        stopped = c.post("/api/stop")
        assert stopped.status_code == 200 and not stopped.json()["arm_moving"]
    # A restart keeps the trial and its tag history, and starts with a calibration saved for this world since.
    from robot.base_calibration import BaseCameraCalibration
    from server.calibrate_base import SAVED_FILE, robot_identity, stamped

    saved = stamped(BaseCameraCalibration(rms_m=0.0005, n_used=20), robot_identity(settings))
    saved.save(tmp_path / SAVED_FILE)
    with live_server(settings) as url, httpx.Client(base_url=url, headers=AUTH, timeout=60) as c:
        state = c.get("/api/state").json()
        assert state["base_calibration"]["file"] == str(tmp_path / SAVED_FILE)
        assert state["base_calibration"]["made_at"] == saved.made_at
        assert state["base_calibration_note"].startswith(f"applying the saved {tmp_path / SAVED_FILE}")
        t = c.get(f"/api/trials/{trial_id}").json()
        assert t["failure"]["cause"] == "obstruction_in_gripper"
        assert [h["source"] for h in t["failure_history"]][-1] == "operator"
        assert c.get("/api/trials").json()[0]["id"] == trial_id
        page = c.get("/api/trials", params={"limit": 1})  # the newest, and how many the store holds
        assert [t["id"] for t in page.json()] == [trial_id] and page.headers["X-Total-Count"] == "1"
        runs = c.get("/api/runs").json()  # each console start is a run: this one is the second
        assert [r["id"] for r in runs] == [1, 2] and runs[-1]["id"] == c.get("/api/state").json()["run_id"]
        assert runs[0]["trials"] == 1 and runs[1]["trials"] == 0 and runs[0]["detector"] == "berrynet.pt"
        assert c.get("/api/summary", params={"run": 1}).json() == c.get("/api/summary").json()
        assert c.get("/api/summary", params={"run": 2}).json() == {"rows": [], "failures": {}}
        assert c.get("/api/summary", params={"run": 9}).status_code == 404
        assert c.get("/api/summary", params={"run": 0}).status_code == 422
        one = c.get("/api/trials", params={"run": 1})
        assert [t["id"] for t in one.json()] == [trial_id] and one.headers["X-Total-Count"] == "1"
        assert (
            c.get("/api/trials", params={"run": 2}).json() == []
            and c.get("/api/trials", params={"run": 9}).status_code == 404
        )
        assert c.get("/api/trials.csv", params={"run": 2}).text.count("\n") == 1  # the header alone
        assert c.get("/api/trials.csv", params={"run": 1}).text.count("\n") == 2


@pytest.mark.slow
def test_retreat_on_request_when_the_console_leaves_the_arm_in_place(tmp_path: Path) -> None:
    settings = Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN, retreat_after_trial=False)
    with live_server(settings) as url, httpx.Client(base_url=url, headers=AUTH, timeout=60) as c:
        berries = c.post("/api/scan").json()["berries"]
        q_scan = arm_joints(c.get("/api/state").json())
        assert c.post("/api/retreat").status_code == 409  # nothing to retreat from yet
        plan = first_proposed_plan(c, berries)
        wait_finished(c, c.post(f"/api/plans/{plan['id']}/approve").json()["trial_id"])
        state = wait_not_busy(c)
        assert state["state"] in ("done", "failed")
        assert np.abs(arm_joints(state) - q_scan).max() > 0.05  # left where the trial ended
        r = c.post("/api/retreat")
        assert r.status_code == 202, r.text
        state = wait_not_busy(c)
        assert state["state"] == "select", state
        assert np.abs(arm_joints(state) - q_scan).max() < 0.01
        assert state["current_plan"] is None and state["selected_berry"] is None  # nothing pending
        assert c.get(f"/api/plans/{plan['id']}").json()["status"] == "executed"
        again = c.post("/api/retreat")
        assert again.status_code == 409 and "follows a trial" in again.json()["detail"]


@pytest.mark.slow
def test_events_stream_reports_the_scan_and_a_trials_frames_are_kept(tmp_path: Path) -> None:
    """The events socket carries the scan and the trial's tip frames; of those, every fifth frame that has boxes is
    kept, and the trial's last frame with boxes too, each served as the stored JPEG or with its boxes drawn."""
    import asyncio
    import json

    import cv2
    import websockets

    from server.tip import KEYFRAME_EVERY

    settings = Settings(seed=3, realtime=False, data_dir=tmp_path, token=TOKEN)
    with live_server(settings) as url, httpx.Client(base_url=url, headers=AUTH, timeout=60) as c:
        ws_url = url.replace("http", "ws") + "/api/events"

        async def run() -> tuple[list[str], int, list[dict]]:
            async with websockets.connect(ws_url, additional_headers=AUTH) as ws:
                kinds = [json.loads(await ws.recv())["kind"]]
                scan = asyncio.create_task(asyncio.to_thread(c.post, "/api/scan"))
                while "berries" not in kinds:
                    kinds.append(json.loads(await asyncio.wait_for(ws.recv(), 30))["kind"])
                berries = (await scan).json()["berries"]
                plan = await asyncio.to_thread(first_proposed_plan, c, berries)
                trial_id = (await asyncio.to_thread(c.post, f"/api/plans/{plan['id']}/approve")).json()["trial_id"]
                frames: list[dict] = []  # the trial's tip frames, from its start to its end
                started = False
                while True:
                    ev = json.loads(await asyncio.wait_for(ws.recv(), 90))
                    if ev["kind"] == "trial" and ev["data"]["id"] == trial_id:
                        if ev["data"]["status"] != "running":
                            return kinds, trial_id, frames
                        started = True
                    elif ev["kind"] == "tip_frame" and started:
                        frames.append(ev["data"])

        kinds, trial_id, frames = asyncio.run(run())
        assert kinds[0] == "hello" and "state" in kinds and "scan_view" in kinds and "berries" in kinds
        with pytest.raises(websockets.exceptions.InvalidStatus) as err:
            asyncio.run(websockets.connect(ws_url).__aenter__())
        assert err.value.response.status_code == 401

        with_boxes = [f["index"] for f in frames if f["detections"] is not None]
        assert with_boxes, "the trial's tip camera saw no frame with boxes"
        every_fifth = [
            f["index"] for n, f in enumerate(frames, 1) if f["detections"] is not None and n % KEYFRAME_EVERY == 0
        ]
        kept = c.get(f"/api/trials/{trial_id}/keyframes").json()
        assert [k["idx"] for k in kept] == sorted({*every_fifth, with_boxes[-1]})
        assert c.get(f"/api/trials/{trial_id}").json()["keyframes"] == len(kept)
        assert kept[0]["since_first_s"] == 0.0 and all(a["time_s"] <= b["time_s"] for a, b in itertools.pairwise(kept))
        last = kept[-1]
        assert last["boxes"] == next(f["detections"] for f in frames if f["index"] == last["idx"])
        plain = c.get(last["url"], params={"boxes": "false"})
        assert plain.status_code == 200 and plain.headers["content-type"] == "image/jpeg"
        stored = next(tmp_path.glob(f"keyframes/{trial_id}/{last['idx']:05d}.jpg")).read_bytes()
        assert plain.content == stored  # the training image, as kept
        drawn = c.get(last["url"])
        a, b = (cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR) for r in (plain, drawn))
        assert a.shape == b.shape == (240, 320, 3)
        diff = np.abs(a.astype(int) - b.astype(int)).sum(axis=2)
        outline = np.zeros(diff.shape, bool)
        for x1, y1, x2, y2 in (
            np.clip(np.array(box[:4], float), 0, [319, 239, 319, 239]).astype(int) for box in last["boxes"]
        ):
            outline[[y1, y2], x1 : x2 + 1] = outline[y1 : y2 + 1, [x1, x2]] = True
        if last["boxes"]:  # the boxes are drawn: along their outlines the images differ far more than elsewhere
            assert diff[outline].mean() > 5 * diff[~outline].mean() + 20, (diff[outline].mean(), diff[~outline].mean())
        else:
            assert diff.mean() < 5  # only the second JPEG encoding
        missing = c.get(f"/api/trials/{trial_id}/keyframes/999999.jpg")
        assert missing.status_code == 404 and "lists them" in missing.json()["detail"]
        assert c.get("/api/trials/999/keyframes").status_code == 404
        assert c.get("/api/trials/999/keyframes/0.jpg").status_code == 404
        assert httpx.get(url + last["url"]).status_code == 401  # no token, no image


def test_tip_overlay_writes_each_score_where_it_can_be_read() -> None:
    """A box away from the top gets its score above it; one touching the top (or the right edge) below it, inside
    the image; the text is outlined in black, so it reads on the pale film behind the fruit."""
    import cv2

    from server.tip import encode_tip_jpeg

    grey = np.full((240, 320, 3), 200, np.uint8)

    def drawn(box: list[float]) -> np.ndarray:
        jpeg = encode_tip_jpeg(grey, [[*box, 0.87, "ripe"]], quality=100)
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        return np.abs(bgr.astype(int) - 200).sum(axis=2) > 120  # ink: the box, the score and its outline

    middle = drawn([100, 100, 130, 130])
    assert middle[88:99, 100:130].any() and not middle[131:145, 100:130].any()  # above, none below
    top = drawn([100, 0, 130, 20])
    assert top[21:36, 100:130].any()  # below the box
    right = drawn([300, 0, 320, 20])
    assert right[21:36, 280:320].any() and not right[:, :270].any()  # pulled in from the right edge
    outlined = encode_tip_jpeg(grey, [[100, 100, 130, 130, 0.87, "ripe"]], quality=100)
    bgr = cv2.imdecode(np.frombuffer(outlined, np.uint8), cv2.IMREAD_COLOR)
    assert (bgr[85:99, 95:140].max(axis=2) < 60).any()  # black outline pixels around the score


def test_scores_in_a_dense_cluster_do_not_cover_one_another() -> None:
    """Boxes side by side, closer than a score is wide: the surest keeps its score above it, the next takes the spot
    below its own box, and a score with no free spot is left out; no two written scores overlap."""
    from perception.overlay import score_label_positions

    text, image = (26, 9), (320, 240)
    boxes = [(100.0 + 12 * i, 100.0, 110.0 + 12 * i, 110.0) for i in range(4)]  # 10 px boxes, 2 px apart
    spots = score_label_positions(boxes, text, image)
    assert spots[0] == (100, 97) and spots[1] == (112, 122)  # above, then below its box
    placed = [(x - 1, y - text[1] - 1, x + text[0] + 1, y + 2) for x, y in (s for s in spots if s is not None)]
    assert len(placed) < len(boxes)  # not every score fits
    for i, a in enumerate(placed):
        for b in placed[i + 1 :]:
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)
    apart = score_label_positions([(10.0, 50.0, 20.0, 60.0), (200.0, 50.0, 210.0, 60.0)], text, image)
    assert apart == [(10, 47), (200, 47)]  # boxes far apart: each score above its own box


def wait_calibration_progress(c: httpx.Client, poses: int, timeout_s: float = 60.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        run = c.get("/api/calibration/base-camera").json()["last_run"]
        if run["status"] != "running" or run["poses_done"] >= poses:
            return run
        time.sleep(0.1)
    raise AssertionError(f"the calibration saw fewer than {poses} poses in {timeout_s} s")


@pytest.mark.slow
def test_a_stop_halts_the_consoles_calibration_where_the_arm_is_and_back_out_returns_it(tmp_path: Path) -> None:
    """The calibration's run through the API up to a stop: busy meanwhile, the arm stays among the ball's poses, the
    calibration it was served with stays in force, a new run is refused until Back out brings the arm back, and a
    trial then records which calibration it ran with. The whole run, to its file, is the browser test's
    (tests/test_browser.py), so the suite pays for one."""
    from robot.base_calibration import BaseCameraCalibration

    served = tmp_path / "served.json"
    BaseCameraCalibration().save(served)  # no correction, as if made on another day
    settings = Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN, base_calibration=served)
    with live_server(settings) as url, httpx.Client(base_url=url, headers=AUTH, timeout=60) as c:
        info = c.get("/api/calibration/base-camera").json()
        assert info["applied"]["file"] == str(served) and info["applied"]["rms_m"] is None
        assert info["last_run"] is None and "simulator puts a red ball" in info["instructions"]
        nothing = c.post("/api/calibration/base-camera/undo")
        assert nothing.status_code == 409 and "none has run" in nothing.json()["detail"]
        assert c.post("/api/scan").json()["berries"]
        q_scan = arm_joints(c.get("/api/state").json())
        r = c.post("/api/calibration/base-camera")
        assert r.status_code == 202 and r.json()["status"] == "running" and r.json()["poses_total"] == 30
        assert r.json()["plants"] == "taken away" and r.json()["views_total"] == 6
        busy = c.post("/api/scan")
        assert busy.status_code == 409 and "calibration" in busy.json()["detail"]
        assert c.post("/api/calibration/base-camera").status_code == 409
        assert wait_calibration_progress(c, poses=2)["status"] == "running"
        stopped = c.post("/api/stop").json()
        assert not stopped["arm_moving"] and not stopped["busy"]
        run = stopped["calibration"]
        assert run["status"] == "stopped" and run["arm_away"], run
        assert np.abs(arm_joints(stopped) - q_scan).max() > 0.05
        assert stopped["base_calibration"]["file"] == str(served)  # the calibration in force stays
        assert not (tmp_path / "base_camera.json").exists()
        assert c.get("/api/berries").json()  # and so do the berries it placed
        refused = c.post("/api/calibration/base-camera")
        assert refused.status_code == 409 and "Back out" in refused.json()["detail"]
        undo = c.post("/api/calibration/base-camera/undo")
        assert undo.status_code == 409 and "the last run is stopped" in undo.json()["detail"]
        assert c.post("/api/retreat").status_code == 202
        state = wait_not_busy(c)
        assert not state["calibration"]["arm_away"] and np.abs(arm_joints(state) - q_scan).max() < 0.01
        # A trial keeps which calibration its scan and plan used.
        plan = first_proposed_plan(c, c.post("/api/scan").json()["berries"])
        trial = wait_finished(c, c.post(f"/api/plans/{plan['id']}/approve").json()["trial_id"])
        assert trial["base_calibration"] == {
            "file": str(served), "made_at": None, "rms_m": None, "n_used": 0, "pan_offset_rad": 0.0
        }  # fmt: skip


@pytest.mark.slow
def test_the_console_can_calibrate_in_front_of_the_row_and_says_why_it_failed_there(tmp_path: Path) -> None:
    """``keep_plants``: seed 1's row stays in the scene. The camera looks at its six views first (the run counts
    them), the check refuses most poses among the leaves and fruit, the run fails saying so and how to do it instead,
    nothing is written, and the arm is back where it started."""
    settings = Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN)
    with live_server(settings) as url, httpx.Client(base_url=url, headers=AUTH, timeout=60) as c:
        info = c.get("/api/calibration/base-camera").json()
        assert info["simulated"] and "unless the plants are kept" in info["instructions"]
        q_start = arm_joints(c.get("/api/state").json())
        bad = c.post("/api/calibration/base-camera", json={"keep_plants": "often"})
        assert bad.status_code == 422 and c.get("/api/state").json()["calibration"] is None  # nothing started
        r = c.post("/api/calibration/base-camera", json={"keep_plants": True})
        assert r.status_code == 202 and r.json()["plants"] == "kept" and r.json()["views_looked"] == 0
        run = wait_calibration_progress(c, poses=31, timeout_s=120)  # to its outcome
        # A client that saw the outcome goes on at once: not refused while the run still tells its listeners.
        assert c.post("/api/scan").status_code == 200
        state = c.get("/api/state").json()
        assert run["status"] == "failed" and run["views_looked"] == run["views_total"] == 6, run
        assert run["skipped"][INTO_PLANTS] * 2 >= run["poses_done"] - run["ball_seen"], run["skipped"]
        assert "turn the robot to face open space" in run["detail"], run["detail"]
        assert run["detail"].endswith("In the simulator: calibrate again without keeping the plants.")
        assert not run["arm_away"] and np.abs(arm_joints(state) - q_start).max() < 0.01
        assert state["base_calibration"] is None and not (tmp_path / "base_camera.json").exists()
        # Where the ball was taken, for the 3D view: every pose, by outcome, 20-35 cm in front of the camera.
        targets, outcomes = run["targets"], [t["outcome"] for t in run["targets"]]
        assert len(targets) == run["poses_done"] == 30
        assert outcomes.count("plants") == run["skipped"][INTO_PLANTS] and outcomes.count("seen") == run["ball_seen"]
        placed = np.array([t["p_base_m"] for t in targets if t["p_base_m"] is not None])
        model = RobotModel.from_urdf()
        camera = model.relative(state["joints_rad"], model.root, "base_camera_color_optical")[:3, 3]
        ranges = np.linalg.norm(placed - camera, axis=1)
        assert len(placed) >= 25 and ranges.min() > 0.15 and ranges.max() < 0.4, ranges


@pytest.mark.slow
def test_a_request_right_after_a_calibrations_outcome_waits_for_it_to_finish(tmp_path: Path) -> None:
    """A client that sees the run's outcome and goes on at once is not refused while the run still tells a slow
    listener (a 3D viewer) about it: the request waits for it (``FINISHING_S``)."""
    from robot.base_calibration import BaseCalibrationConfig
    from server.app import Console

    console = Console.start(Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN))
    try:
        service = console.service
        service.calibration_config = BaseCalibrationConfig(views_rad=((0.0, 0.30),))  # 5 poses: too few, it fails

        def slow_viewer(message: dict) -> None:
            if message["kind"] == "calibration" and message["data"]["status"] == "failed":
                time.sleep(1.0)  # well within FINISHING_S, and long enough to be caught at it on a busy host

        service.add_listener(slow_viewer)
        service.calibrate_base_camera()
        t0 = time.monotonic()
        while service.calibration()["last_run"]["status"] == "running":
            assert time.monotonic() - t0 < 60
            time.sleep(0.005)
        assert service.busy  # still telling the slow viewer ...
        assert service.scan()  # ... and the scan waits for it instead of answering 409
        assert "need at least 6" in service.calibration()["last_run"]["detail"]
    finally:
        console.close()


@pytest.mark.parametrize("during", ["move_to_approach", "servo"])
def test_stop_during_a_trial_leaves_the_arm_where_it_halted_until_back_out(tmp_path: Path, during: str) -> None:
    """STOP in the middle of a trial halts the arm there: the trial ends aborted and the console's own back-out
    after a trial does not follow (the operator stopped the arm, maybe for a person in the row). Back out then
    brings it back."""
    import threading

    from server.app import Console

    settings = Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN)  # retreats after each trial
    console = Console.start(settings)
    try:
        service, arm = console.service, console.service.session.backend.arm
        entered, stopping = threading.Event(), threading.Event()
        pipeline_stop = service.pipeline.stop

        def stop_and_say() -> None:
            stopping.set()
            pipeline_stop()

        def hold(event) -> None:  # type: ignore[no-untyped-def]  # the trial waits there, the arm away, for STOP
            if entered.is_set() or service.pipeline.state.value != during:
                return
            if np.abs(arm.joint_state().positions_rad - q_scan).max() > 0.1:
                entered.set()
                assert stopping.wait(30)

        berries = [b for b in service.scan() if b["ripe"]]
        q_scan = arm.joint_state().positions_rad.copy()
        service.pipeline.stop = stop_and_say  # type: ignore[method-assign]
        service.pipeline.events.subscribe(hold)
        plan = next(p for b in berries if (p := service.select_target(b["id"]))["status"] == "proposed")
        trial_id = service.approve(plan["id"])
        assert entered.wait(60), f"the trial never reached {during}"
        stopped = service.stop()
        q_halted = arm.joint_state().positions_rad.copy()
        assert not stopped["arm_moving"] and not stopped["busy"]
        assert service.trial(trial_id)["status"] == "aborted"
        assert np.abs(q_halted - q_scan).max() > 0.05  # halted out there, not back at the scan pose
        time.sleep(1.0)
        assert service.wait_idle(30)
        assert np.allclose(arm.joint_state().positions_rad, q_halted, atol=1e-4)  # and it stays there
        assert service.state()["state"] == "failed"
        assert service.retreat()["busy"]  # Back out, asked for
        assert service.wait_idle(60)
        assert service.state()["state"] == "select"
        assert np.abs(arm.joint_state().positions_rad - q_scan).max() < 0.01
    finally:
        console.close()


@pytest.mark.slow
def test_a_trial_left_in_place_takes_the_next_request_once_its_record_is_finished(tmp_path: Path) -> None:
    """With the arm left where the trial ended (``--no-retreat``), a client that sees the trial finished and backs
    the arm out at once is not refused while the trial still tells a slow listener about it."""
    from server.app import Console

    settings = Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN, retreat_after_trial=False)
    console = Console.start(settings)
    try:
        service = console.service

        def slow_viewer(message: dict) -> None:
            if message["kind"] == "trial" and message["data"]["status"] != "running":
                time.sleep(1.0)

        service.add_listener(slow_viewer)
        berries = [b for b in service.scan() if b["ripe"]]
        plan = next(p for b in berries if (p := service.select_target(b["id"]))["status"] == "proposed")
        trial_id = service.approve(plan["id"])
        t0 = time.monotonic()
        while service.trial(trial_id)["status"] == "running":
            assert time.monotonic() - t0 < 120
            time.sleep(0.005)
        assert service.busy  # still telling the slow viewer ...
        assert service.retreat()["busy"]  # ... and the retreat waits for it instead of answering 409
        assert service.wait_idle(60)
    finally:
        console.close()


@pytest.mark.slow
def test_the_page_hears_of_a_stopped_scan_a_refused_click_and_a_robot_that_does_not_answer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """STOP during the sweep ends it before the next view. The answer says how far it got, instead of reading
    like a finished scan, and the berries of the views it saw can be chosen. A click in the 3D view that is
    refused tells the page why. A robot whose joints cannot be read leaves the state's readings null, with the
    reason, instead of failing the page's every poll. A trial left running by a console that was killed is ended
    as aborted when the next one starts."""
    from server.app import Console
    from server.store import Store

    earlier = Store(tmp_path)  # a console killed mid-trial left this one running
    left = earlier.start_trial(earlier.new_run("sim", "base", 1), "b7", "p3", "base")
    console = Console.start(Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN))
    try:
        service = console.service
        ended = service.trial(left)  # this console ended it, so it can be tagged and counted
        assert ended["status"] == "aborted" and ended["detail"].startswith("the console stopped during the trial")
        stop_at = [1]

        def operator(message: dict) -> None:  # listeners hear each view as it is taken: STOP after the second
            if message["kind"] == "scan_view" and message["data"]["index"] in stop_at:
                service.stop()

        service.add_listener(operator)
        drawn: list[int] = []  # the 3D view's point clouds, by the views each is made of
        draw = console.scene.show_point_cloud
        console.scene.show_point_cloud = lambda frames, **kw: drawn.append(len(frames)) or draw(frames, **kw)  # type: ignore[method-assign]
        berries = service.scan()
        assert service.last_scan == {"views": 2, "views_total": 6, "stopped": True}
        assert drawn == [2]  # the views it took are in the 3D view
        assert berries and service.berries() == berries and service.state()["state"] == "failed"
        assert service.select_target(berries[0]["id"])["berry_id"] == berries[0]["id"]  # what it saw can be planned
        stop_at.clear()
        full = service.scan()
        assert service.last_scan == {"views": 6, "views_total": 6, "stopped": False} and len(full) >= len(berries)
        assert service.state()["state"] == "select" and drawn[-1] == 6
        # A click on a sphere that is refused has no answer of its own: the page hears why as a notice.
        notices: list[str] = []
        service.add_listener(lambda m: notices.append(m["data"]["text"]) if m["kind"] == "notice" else None)
        console._clicked("b999")
        assert notices and notices[-1].startswith("berry b999: no berry 'b999'; known berries: b1")
        from robot.errors import HardwareUnavailable

        def unplugged() -> None:
            raise HardwareUnavailable("the controller at 192.168.1.185 does not answer")

        monkeypatch.setattr(service.session.backend.arm, "joint_state", unplugged)
        state = service.state()
        assert state["joints_rad"] is None and state["time_s"] is None and state["arm_moving"] is None
        assert state["robot_error"] == "the robot failed: the controller at 192.168.1.185 does not answer"
        assert notices[-1] == state["robot_error"]
        monkeypatch.undo()  # the cable reseated: the reads that failed go through, and the red bar goes
        state = service.state()
        assert state["robot_error"] is None and state["joints_rad"] is not None
        assert notices[-1] == "the robot answers again"
        # Between actions the idle clock finds it, and finds it back (it tries again each second).
        monkeypatch.setattr(service.session.backend.clock, "sleep", lambda duration_s: unplugged())
        assert wait_for(lambda: service.robot_error is not None, timeout_s=10)
        assert service.robot_error_from == "idle" and notices[-1] == service.robot_error
        # The state's reads work meanwhile, and do not clear what they did not find.
        assert service.state()["robot_error"] == service.robot_error
        monkeypatch.undo()
        assert wait_for(lambda: service.robot_error is None, timeout_s=10)
        assert notices[-1] == "the robot answers again"
    finally:
        console.close()


@pytest.mark.slow
def test_next_berry_works_down_the_row_nearest_first_and_says_when_none_is_left(tmp_path: Path) -> None:
    """Next plans the nearest ripe berry not tried yet; with a plan waiting it passes that one over; a berry tried
    in a trial is not offered again; at the end it says what became of them."""
    from server.app import Console
    from server.service import ConflictError, NotFoundError

    console = Console.start(Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN))
    try:
        service = console.service
        with pytest.raises(NotFoundError, match="no ripe berry left"):
            service.select_next()  # nothing scanned yet
        ripe = {b["id"]: b for b in service.scan() if b["ripe"]}
        reach = {i: math.hypot(*b["p_base_m"][:2]) for i, b in ripe.items()}
        first = service.select_next()
        plan = first["plan"]
        assert plan["status"] == "proposed" and service.state()["current_plan"]["id"] == plan["id"]
        passed = [p["berry_id"] for p in first["passed_over"]]
        marked = {b["id"] for b in service.berries() if b["passed_over"]}
        assert marked == set(passed)  # the list says which, for the page
        assert all(p["why"].startswith("unreachable: ") for p in first["passed_over"])
        assert all(reach[b] <= reach[plan["berry_id"]] for b in passed)  # the nearer ones had no plan
        offered = [*passed, plan["berry_id"]]
        assert offered == sorted(ripe, key=reach.__getitem__)[: len(offered)]  # nearest first
        # The trial: its berry is not offered again.
        trial_id = service.approve(plan["id"])
        assert service.wait_idle(120) and service.trial(trial_id)["status"] != "running"
        tried = plan["berry_id"]
        # The operator overrules the robot's judgement: the berry's state (its sphere's colour) follows.
        robot_said = service.trial(trial_id)["status"]
        service.tag_failure(trial_id, "obstruction_in_gripper" if robot_said == "succeeded" else None)
        state = {b["id"]: b["state"] for b in service.berries()}[tried]
        assert state == ("failed" if robot_said == "succeeded" else "reached"), (robot_said, state)
        seen = {tried, *passed}
        while True:  # Next with a plan waiting passes it over, down to the last ripe berry
            try:
                step = service.select_next()
            except NotFoundError as exc:
                assert "scan again" in str(exc) and ("1 reached" in str(exc) or "1 failed" in str(exc))
                seen |= {b for b in ripe if f"{b} unreachable" in str(exc)}  # the last ones passed over
                break
            assert step["plan"]["berry_id"] not in seen
            seen |= {step["plan"]["berry_id"], *(p["berry_id"] for p in step["passed_over"])}
        assert seen == set(ripe)
        assert {b["id"] for b in service.berries() if b["passed_over"]} == seen - {tried}  # marked in the list
        again = passed[0] if passed else sorted(set(ripe) - {tried})[0]
        assert service.select_target(again)["berry_id"] == again  # a click still plans a berry passed over
        service.scan()  # a new scan offers every berry passed over again, and still not the one tried
        after = service.select_next()["plan"]
        assert after["berry_id"] in ripe and after["berry_id"] != tried
        # Two operators press Next at once: each names the plan it saw waiting, so that neither passes over one it
        # has not seen.
        with pytest.raises(ConflictError, match=rf"plan {after['id']} for berry \w+ is waiting, .* since you saw none"):
            service.select_next(passing_over=None)
        with pytest.raises(ConflictError, match="since you saw plan p999"):
            service.select_next(passing_over="p999")
        assert service.state()["current_plan"]["id"] == after["id"]  # still waiting
        step = service.select_next(passing_over=after["id"])
        assert step["passed_over"][0] == {"berry_id": after["berry_id"], "plan_id": after["id"], "why": "rejected"}
        assert step["plan"]["berry_id"] not in (after["berry_id"], tried)
        heard: list[list[dict]] = []
        service.add_listener(lambda m: heard.append(m["data"]["berries"]) if m["kind"] == "berries" else None)
        service.reject(step["plan"]["id"])  # the operator's Reject passes it over as well, and the page hears it
        rejected = {b["id"]: b for b in heard[-1]}[step["plan"]["berry_id"]]
        assert rejected["state"] == "candidate" and rejected["passed_over"]
        third = service.select_next(passing_over=step["plan"]["id"])["plan"]  # none waits now: no conflict
        assert third["berry_id"] not in (after["berry_id"], step["plan"]["berry_id"], tried)
    finally:
        console.close()


def sim_children() -> list[int]:
    """This process's simulator children (``sim.process``), from /proc."""
    pids = []
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        for pid in (task / "children").read_text().split():
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
            if b"sim.process" in cmdline:
                pids.append(int(pid))
    return pids


@pytest.mark.slow
def test_when_the_simulator_dies_the_page_and_the_api_say_so(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The simulator's process gone (or, on the robot, a device that stops answering): the API answers 503 with the
    reason instead of a bare 500, /api/state carries it for the page's red bar, and a trial it cut short ends as
    aborted with the reason, not stuck as running; a calibration it cuts short ends failed with the reason. The
    console then shuts down cleanly, as when a service manager stops it and the simulator at once (its shutdown
    failed before, on the stop it could not send, and left the 3D scene's server running)."""
    import logging

    settings = Settings(seed=1, realtime=True, data_dir=tmp_path, token=TOKEN)
    uvicorn_log = logging.getLogger("uvicorn.error")
    with live_server(settings) as url, httpx.Client(base_url=url, headers=AUTH, timeout=60) as c:
        uvicorn_log.addHandler(caplog.handler)  # after uvicorn's own logging set-up, which the server's start runs
        assert c.get("/api/state").json()["robot_error"] is None
        plan = first_proposed_plan(c, c.post("/api/scan").json()["berries"])
        trial_id = c.post(f"/api/plans/{plan['id']}/approve").json()["trial_id"]
        time.sleep(1.0)  # on its way to the approach pose, in real time
        (pid,) = sim_children()
        os.kill(pid, signal.SIGKILL)
        trial = wait_finished(c, trial_id)
        assert trial["status"] == "aborted" and trial["detail"].startswith("the robot failed: the simulator process")
        state = wait_not_busy(c)
        assert state["robot_error"] == trial["detail"] and state["state"] == "failed"  # not stuck mid-trial
        scan = c.post("/api/scan")
        assert scan.status_code == 503 and "restart the console" in scan.json()["detail"]
        # A calibration would have to back the arm out first, which meets the same failure: the refusal says so.
        calibrate = c.post("/api/calibration/base-camera")
        assert calibrate.status_code == 409 and "the simulator process exited" in calibrate.json()["detail"]
        assert c.get("/api/state").json()["robot_error"].startswith("the robot failed: the simulator process exited")
    uvicorn_log.removeHandler(caplog.handler)
    assert "shutting down, the robot could not be told to stop: the simulator process exited" in caplog.text
    assert "Application shutdown failed" not in caplog.text and "Traceback" not in caplog.text

    # The same in the middle of the base camera's calibration: its run ends failed, with the reason.
    with (
        live_server(replace(settings, data_dir=tmp_path / "2")) as url,
        httpx.Client(base_url=url, headers=AUTH, timeout=60) as c,
    ):
        assert c.post("/api/calibration/base-camera").status_code == 202
        wait_calibration_progress(c, poses=2, timeout_s=60)
        (pid,) = sim_children()
        os.kill(pid, signal.SIGKILL)
        run = wait_calibration_progress(c, poses=31, timeout_s=60)
        assert run["status"] == "failed" and run["detail"].startswith("the robot failed: the simulator process")
        assert wait_not_busy(c)["robot_error"] == run["detail"]


@pytest.mark.slow
def test_a_full_disk_is_said_and_the_robot_goes_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The data directory's disk full in the middle of a trial: the trial still ends and the arm comes back, the
    page's red bar says why nothing is recorded, an action that must be recorded (a new trial, a tag) answers 507
    with the reason, and once there is room the trial's outcome is written and the bar goes."""
    from server.store import Store
    from tests.doubles import FullDisk

    settings = Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN)
    monkeypatch.setattr("server.service.DISK_CHECK_S", 0.0)
    with live_server(settings) as url, httpx.Client(base_url=url, headers=AUTH, timeout=60) as c:
        state = c.get("/api/state").json()  # the free space is told before it runs out
        assert state["disk_free_mb"] > 0 and state["disk_low_mb"] == 500
        monkeypatch.setattr(Store, "free_bytes", lambda self: 300_000_000)
        assert c.get("/api/state").json()["disk_free_mb"] == 300
        monkeypatch.setattr(Store, "free_bytes", lambda self: Path("/nonexistent").stat())
        assert c.get("/api/state").json()["disk_free_mb"] is None  # unreadable: the writes will say
        c.post("/api/scan").raise_for_status()
        plan = c.post("/api/targets/next").json()["plan"]
        trial_id = c.post(f"/api/plans/{plan['id']}/approve").json()["trial_id"]
        disk = FullDisk(monkeypatch, tmp_path)  # while it runs
        state = wait_not_busy(c, timeout_s=120)
        assert state["trial_id"] is None and state["state"] == "select"  # ended, and the arm backed out
        assert "database or disk is full" in state["store_error"]
        ended = c.get(f"/api/trials/{trial_id}").json()  # as it ended, though not written yet
        assert ended["status"] in ("succeeded", "failed", "aborted") and ended["recorded"] is False
        assert [t["recorded"] for t in c.get("/api/trials").json()] == [False]
        tag = c.put(f"/api/trials/{trial_id}/failure", json={"cause": "occlusion"})
        assert tag.status_code == 507 and "not written yet" in tag.json()["detail"]
        nxt = c.post("/api/targets/next")  # planning goes on: its record is not what it waits on
        assert nxt.status_code == 201
        refused = c.post(f"/api/plans/{nxt.json()['plan']['id']}/approve")  # a trial nobody could review later
        assert refused.status_code == 507 and "free space on its disk" in refused.json()["detail"]
        assert c.get("/api/state").json()["state"] == "await_approval"  # the plan still waits
        disk.full = False
        assert c.put(f"/api/trials/{trial_id}/failure", json={"cause": "occlusion"}).status_code == 200
        written = c.get(f"/api/trials/{trial_id}").json()
        assert written["status"] == ended["status"] and written["outcome"] == "failed" and written["recorded"]
        assert c.get("/api/state").json()["store_error"] is None
        assert c.post(f"/api/plans/{nxt.json()['plan']['id']}/approve").status_code == 202


def test_a_console_started_on_a_full_disk_says_why_and_lets_the_robot_go(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import asyncio

    from server.app import create_app
    from server.store import StorageError
    from tests.doubles import FullDisk

    (tmp_path / "token").write_text(TOKEN)
    FullDisk(monkeypatch, tmp_path)
    app = create_app(Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN))

    async def start() -> None:
        async with app.router.lifespan_context(app):
            pass

    with pytest.raises(StorageError, match="database or disk is full"):
        asyncio.run(start())
    assert isinstance(app.state.startup_error, StorageError)  # `serve` ends with its words
    assert wait_for(lambda: not sim_children(), timeout_s=10)  # the simulator's process did not outlive it


@pytest.mark.slow
def test_the_3d_views_tip_image_refreshes_at_5_hz_while_the_arm_moves_and_every_2_s_while_it_stands(
    tmp_path: Path,
) -> None:
    """Each change to the 3D scene makes its client draw for a quarter second: a frustum image at 5 Hz kept a view
    of a robot standing still drawing without end (on a weak GPU, every frame, with the page's buttons waiting)."""
    from server.app import FRUSTUM_PERIOD_S, FRUSTUM_STILL_PERIOD_S, Console

    settings = Settings(seed=1, realtime=True, data_dir=tmp_path, token=TOKEN, retreat_after_trial=False)
    console = Console.start(settings)
    try:
        service, arm = console.service, console.service.session.backend.arm
        drawn: list[tuple[float, bool]] = []  # when, and whether the arm was moving
        draw = console.scene.show_tip_frustum

        def recording(*args, **kwargs):  # type: ignore[no-untyped-def]
            drawn.append((time.monotonic(), arm.is_moving()))
            return draw(*args, **kwargs)

        console.scene.show_tip_frustum = recording  # type: ignore[method-assign]
        berries = [b for b in service.scan() if b["ripe"]]
        assert service.wait_idle(30)
        time.sleep(0.5)
        t0, n0 = time.monotonic(), len(drawn)
        while time.monotonic() - t0 < 4.5:  # standing still, a page watching the live view (else no frame is made)
            console.session.pulled()
            time.sleep(0.2)
        still = [t for t, _ in drawn[n0:] if t >= t0]
        assert 1 <= len(still) <= 3, np.diff(still)
        assert all(gap >= FRUSTUM_STILL_PERIOD_S - 0.05 for gap in np.diff(still)), np.diff(still)
        plan = next(p for b in berries if (p := service.select_target(b["id"]))["status"] == "proposed")
        n1 = len(drawn)
        service.approve(plan["id"])
        t1 = time.monotonic()
        while len(moving := [t for t, m in drawn[n1:] if m]) < 10 and time.monotonic() - t1 < 30:
            time.sleep(0.1)
        service.stop()
        gaps = np.diff(moving)
        assert len(moving) >= 10 and np.median(gaps) < 2 * FRUSTUM_PERIOD_S, gaps  # about 5 Hz as the arm moves
    finally:
        console.close()
