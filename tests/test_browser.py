"""The operator flow in headless Chromium: load the page, wait for the 3D scene, click a berry sphere in the
canvas, approve from the page, watch the trial finish, tag a failure, restart the server, find the tag, and see the
page at a phone's width. Also: the base camera's calibration from the page, the live views come back after the
connection breaks, a hidden page pulls no tip frames, and on a phone viser's control sheet leaves the 3D view free.

Saves tests/artifacts/console.png (the scene with robot, point cloud, berries and a plan's plane),
console-tag.png (the tag form with the trial's tip frames) and console-phone.png.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from server.settings import Settings
from tests.live_server import live_server
from tests.test_console_api import arm_joints

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
TOKEN = "browser-test"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ARTIFACTS = Path(__file__).parent / "artifacts"


SLOW = 3.0
"""Each wait below gets three times its stated time: software WebGL here takes 4-6 s a frame after a scan, and the
page answers Playwright between frames (waits of 10 s failed in fresh-clone runs)."""


# Every click, key press and choice below passes no_wait_after=True: after the input, Playwright would otherwise ask
# the page once more (a round trip that waits for navigations an action might start; none here does), and in CI that
# round trip waited over 90 s behind the 3D view's frames.


def until(check, timeout_s: float, what: str, every_s: float = 0.25):  # type: ignore[no-untyped-def]
    t0 = time.monotonic()
    while time.monotonic() - t0 < SLOW * timeout_s:
        value = check()
        if value:
            return value
        time.sleep(every_s)
    raise AssertionError(f"timed out after {SLOW * timeout_s} s waiting for {what}")


def _unloaded_file(message) -> list[str]:  # type: ignore[no-untyped-def]
    """A file the page or the 3D client could not load, from a console message (the API's refusals are the page's
    to show, and not counted here)."""
    url = message.location.get("url", "")
    if message.type == "error" and "Failed to load resource" in message.text and "/api/" not in url:
        return [f"{message.text}: {url}"]
    return []


@contextmanager
def chromium() -> Iterator[tuple[Any, list[str]]]:
    """Debian's Chromium, headless with this machine's flags, and the list its pages' errors go to: none may be
    left at the end."""
    from playwright.sync_api import sync_playwright

    assert shutil.which(CHROMIUM), "Debian's chromium is needed (make test installs it: apt-get install chromium)"
    ARTIFACTS.mkdir(exist_ok=True)
    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield browser, errors
        browser.close()
    assert not errors, errors


def open_page(browser: Any, errors: list[str]) -> Any:
    """A desktop-sized page whose script errors and unloaded files go to ``errors``."""
    page = browser.new_page(viewport={"width": 1400, "height": 860})
    page.set_default_timeout(90_000)  # software WebGL here: 4-6 s a frame, and each action waits for the page
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.extend(_unloaded_file(m)))
    return page


@pytest.mark.browser
@pytest.mark.slow
def test_operator_flow_in_a_real_browser(tmp_path: Path) -> None:
    settings = Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN)
    # An earlier run in the store: two failed trials for the review queue (trials 1 and 2), then 100 that succeeded,
    # so that the two are older than the newest 100 the table shows (this run's trial is 103).
    from server.store import Store

    store = Store(tmp_path)
    run_id = store.new_run("sim", "base", 1)
    for berry, cause in (("b7", "occlusion"), ("b9", "collision")):
        store.finish_trial(store.start_trial(run_id, berry, "p1", "base"), "failed", None, None, "earlier", cause)
    for i in range(100):
        store.finish_trial(store.start_trial(run_id, f"b{i}", "p1", "base"), "succeeded", 3.0, 0.004, "earlier", None)
    earlier = 102
    empty_run = store.new_run("sim", "base", 2)  # a console started and closed with no trial
    with chromium() as (browser, errors):
        with live_server(settings) as url, httpx.Client(base_url=url, headers=AUTH, timeout=60) as api:
            page = open_page(browser, errors)
            stops: list[str] = []
            page.on("request", lambda r: stops.append(r.url) if r.url.endswith("/api/stop") else None)
            page.goto(f"{url}/?token={TOKEN}")  # the token becomes a cookie; the iframe and websockets use it
            canvas = page.frame_locator("#scene").locator("canvas").first
            canvas.wait_for(state="visible", timeout=60_000)
            until(lambda: api.get("/api/state").json()["viewers"] >= 1, 60, "the 3D client to connect")
            page.get_by_test_id("scan").click(no_wait_after=True)
            page.wait_for_selector("#berries tbody tr", timeout=60_000)
            berries = api.get("/api/berries").json()
            ripe = sorted((b for b in berries if b["ripe"]), key=lambda b: -b["confidence"])
            assert ripe, "the scan found no ripe berry"
            time.sleep(3.0)  # SwiftShader draws a few frames a second: let the spheres arrive
            # Where the 3D view lies on the page, asked once: each question into the scene's frame waits for the page
            # between frames (4-9 s for a locator click here, and once in CI over 90 s, hung after its mouse events).
            box = canvas.bounding_box()
            assert box is not None
            middle = (box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            overview = page.get_by_test_id("overview").bounding_box()  # the header's button, asked while it answers
            assert overview is not None
            plan = None
            for berry in ripe[:6]:
                # Point the view at the berry (a button in its row), then click the middle of the canvas.
                try:
                    page.locator(f'#berries tr[data-berry="{berry["id"]}"] button[data-focus]').click(
                        no_wait_after=True, timeout=60_000
                    )
                except Exception:
                    page.screenshot(path=str(ARTIFACTS / "console-failure.png"))
                    raise
                time.sleep(4.0)
                # A real mouse click at the middle of the view, at page coordinates: the browser's own hit test finds
                # viser's canvas under its transparent overlays, and the click does not wait on the scene's frame.
                page.mouse.click(*middle)
                selected = until(
                    lambda b=berry: api.get("/api/state").json()["selected_berry"] == b["id"], 60, "the click to select"
                )
                assert selected
                plan = api.get("/api/state").json()["current_plan"]
                if plan["status"] == "proposed":
                    break
            assert plan is not None and plan["status"] == "proposed", "no reachable berry among the first six"
            # Back to the whole scene with a mouse click on the header's button: a locator click waited once over 90 s
            # for the page in the close view just drawn with the plan (a fresh-clone run, 2026-12-25).
            with page.expect_request(lambda r: r.url.endswith("/api/view/overview"), timeout=90_000):
                page.mouse.click(overview["x"] + overview["width"] / 2, overview["y"] + overview["height"] / 2)
            # viser's notice about software WebGL would cover a corner of the picture: close it if shown.
            notice = page.frame_locator("#scene").locator(".mantine-Notification-closeButton")
            for i in range(notice.count()):
                notice.nth(i).dispatch_event("click")  # no actionability wait: the toast may be sliding in
            time.sleep(5.0)
            page.screenshot(path=str(ARTIFACTS / "console.png"))
            # Approve from the page and watch the trial finish.
            until(lambda: page.get_by_test_id("approve").is_enabled(), 30, "the approve button")
            # Approve is in view as the plan arrives, below a scan's twenty-odd berries, without scrolling.
            approve = page.get_by_test_id("approve").bounding_box()
            assert approve is not None and approve["y"] >= 48 and approve["y"] + approve["height"] <= 860, approve
            page.get_by_test_id("approve").click(no_wait_after=True)
            trial = until(lambda: [t for t in api.get("/api/trials").json() if t["id"] > earlier], 10, "a trial")[-1]
            done = until(
                lambda: (t := api.get(f"/api/trials/{trial['id']}").json())["status"] != "running" and t, 120,
                "the trial to finish",
            )  # fmt: skip
            page.wait_for_selector(f'#trials tr[data-trial="{done["id"]}"] button[data-tag]', timeout=20_000)
            rows = page.locator("#trials tbody tr")
            assert rows.count() == 100 and rows.first.get_attribute("data-trial") == str(done["id"])  # newest first
            older = page.get_by_test_id("trials-older").inner_text()
            assert older == f"The newest 100 of {done['id']} trials; the CSV has every one."
            # Tag a failure from the page.
            page.locator(f'#trials tr[data-trial="{done["id"]}"] button[data-tag]').click(no_wait_after=True)
            none = page.get_by_test_id("tag-cause").locator("option").first  # the operator may say it did not fail
            assert none.get_attribute("value") == "" and none.inner_text() == "0 · none: it did not fail"
            page.get_by_test_id("tag-cause").select_option("obstruction_in_gripper", no_wait_after=True)
            page.get_by_test_id("tag-note").fill("leaf seen between the fingers")
            # In the form Esc cancels, and stops nothing.
            page.get_by_test_id("tag-note").press("Escape", no_wait_after=True)
            assert page.get_by_test_id("tag-form").is_hidden()
            page.locator(f'#trials tr[data-trial="{done["id"]}"] button[data-tag]').click(no_wait_after=True)
            # The form shows what the tip camera saw: it opens on the trial's last kept frame, and the slider steps
            # back to the first.
            kept = api.get(f"/api/trials/{done['id']}/keyframes").json()
            assert len(kept) > 1, f"trial {done['id']} kept {len(kept)} tip frames"
            frame, info = page.get_by_test_id("tag-frame"), page.get_by_test_id("tag-frame-info")
            loaded = "i => i.complete && i.naturalWidth"
            until(lambda: frame.evaluate(loaded) == 320, 20, "the trial's last tip frame")
            assert (
                frame.get_attribute("src") == kept[-1]["url"]
                and f"frame {len(kept)} of {len(kept)}" in info.inner_text()
            )
            page.get_by_test_id("tag-form").screenshot(path=str(ARTIFACTS / "console-tag.png"))
            page.get_by_test_id("tag-scrub").fill("0")
            until(
                lambda: frame.get_attribute("src") == kept[0]["url"] and frame.evaluate(loaded) == 320, 20, "the first"
            )
            assert info.inner_text().startswith(f"frame 1 of {len(kept)}")
            review = [t for t in api.get("/api/trials").json() if t["status"] in ("failed", "aborted")]
            assert page.get_by_test_id("to-review").inner_text() == f"{len(review)} failures to review"
            # The form's keys, for whoever goes through many failures: the arrows step through the frames (and leave
            # the cause alone), a digit picks the cause by its place in the list.
            cause = page.get_by_test_id("tag-cause")
            cause.focus()
            before = cause.input_value()
            page.keyboard.press("ArrowRight")
            until(lambda: info.inner_text().startswith(f"frame 2 of {len(kept)}"), 10, "the next frame")
            assert frame.get_attribute("src") == kept[1]["url"] and cause.input_value() == before
            page.keyboard.press("6")
            assert cause.input_value() == "obstruction_in_gripper"
            page.keyboard.press("0")
            assert cause.input_value() == ""  # none: it did not fail
            page.keyboard.press("6")
            page.get_by_test_id("tag-note").fill("leaf seen between the fingers")
            # Save, next: the tag is stored and the next failure no one has reviewed opens, older first, though they
            # are past the table's newest 100.
            title = page.locator("#tag-trial")
            for following in (2, 1):
                if following == 2:  # Enter, even in the note, is "Save, next"
                    page.get_by_test_id("tag-note").press("Enter", no_wait_after=True)
                else:
                    page.get_by_test_id("tag-next").click(no_wait_after=True)
                until(lambda f=following: title.inner_text() == f"#{f}", 10, f"trial {following} in the tag form")
                until(lambda: "No tip frames were kept" in info.inner_text(), 10, "the note that it kept no frames")
                assert page.get_by_test_id("tag-cause").input_value() == ("collision", "occlusion")[2 - following]
            page.get_by_test_id("tag-next").click(no_wait_after=True)  # the last: saved, and the form closes
            assert not stops  # nothing so far asked for a stop
            until(
                lambda: (api.get(f"/api/trials/{done['id']}").json()["failure"] or {}).get("source") == "operator",
                10, "the tag to be stored",
            )  # fmt: skip
            page.get_by_test_id("tag-form").wait_for(state="hidden", timeout=10_000)  # saved and closed
            assert "no other failure to review" in page.locator("#status").inner_text()
            assert page.get_by_test_id("to-review").inner_text() == ""
            # The summary counts every run's trials, or one console run's alone (the earlier run's 102 and this one's).
            runs = api.get("/api/runs").json()
            assert [r["trials"] for r in runs] == [earlier, 0, 1]
            # The list leaves out runs without trials (but this one): a season's restarts would fill it.
            listed = page.get_by_test_id("summary-run").locator("option")
            assert [listed.nth(i).get_attribute("value") for i in range(listed.count())] == [
                "",
                str(runs[-1]["id"]),
                str(run_id),
            ] and empty_run == runs[1]["id"]
            n = page.get_by_test_id("summary").locator("tbody td").nth(3)
            assert n.inner_text() == str(earlier + 1)
            page.get_by_test_id("summary-run").select_option(str(runs[-1]["id"]), no_wait_after=True)
            until(lambda: n.inner_text() == "1", 10, "this run's summary")
            assert "(this one)" in page.get_by_test_id("summary-run").locator("option:checked").inner_text()
            csv = page.get_by_test_id("summary-csv")  # that run's trials as CSV
            assert csv.get_attribute("href") == f"/api/trials.csv?run={runs[-1]['id']}"
            with page.expect_download() as download:
                csv.click(no_wait_after=True)
            rows = Path(download.value.path()).read_text().splitlines()
            assert len(rows) == 2 and rows[1].startswith(f"{done['id']},{runs[-1]['id']},")
            page.get_by_test_id("summary-run").select_option("", no_wait_after=True)
            until(lambda: n.inner_text() == str(earlier + 1), 10, "every run's summary again")
            assert csv.is_hidden()
            trials = api.get("/api/trials").json()
            tags = [(t["id"], t["failure"]["cause"], t["failure"]["source"]) for t in trials if t["failure"]]
            assert tags[:2] == [(1, "occlusion", "operator"), (2, "collision", "operator")]  # confirmed as given
            verdict = page.locator(f'#trials tr[data-trial="{done["id"]}"] td').nth(2)
            if done["status"] == "succeeded":  # the operator's tag overrules the robot's success, and the row says so
                until(lambda: verdict.inner_text() == "failed ✎", 10, "the row to show the operator's verdict")
                assert verdict.get_attribute("title") == "the robot judged it succeeded"
            else:
                assert verdict.inner_text() == "failed"
            # Next berry: the nearest ripe berry not tried yet gets its plan, from the page.
            page.get_by_test_id("next-berry").click(no_wait_after=True)
            nxt = until(
                lambda: (p := api.get("/api/state").json()["current_plan"]) and p["status"] == "proposed" and p,
                60,
                "a plan",
            )
            assert nxt["berry_id"] != done["berry_id"]
            until(
                lambda: f"for berry {nxt['berry_id']}" in page.get_by_test_id("plan").inner_text(), 10, "the plan shown"
            )
            # Next again passes over the plan the page shows (it names that plan, so another operator's would not be)
            page.get_by_test_id("next-berry").click(no_wait_after=True)
            until(
                lambda: f"passed over {nxt['berry_id']} (rejected)" in page.locator("#status").inner_text(),
                60,
                "the plan passed over",
            )
            assert api.get("/api/state").json()["current_plan"]["berry_id"] != nxt["berry_id"]
            with page.expect_request(lambda r: r.url.endswith("/api/stop") and r.method == "POST", timeout=30_000):
                page.keyboard.press("Escape")  # outside the tag form Esc is STOP
            page.mouse.click(box["x"] + box["width"] - 30, box["y"] + 30)  # the 3D view takes the focus
            with page.expect_request(lambda r: r.url.endswith("/api/stop") and r.method == "POST", timeout=30_000):
                page.keyboard.press("Escape")
            # The STOP button sends as the press begins, before the button is let go, and once for the whole press;
            # from the keyboard (Enter on the focused button) it sends too.
            button = page.get_by_test_id("stop").bounding_box()
            assert button is not None
            n = len(stops)
            page.mouse.move(button["x"] + button["width"] / 2, button["y"] + button["height"] / 2)
            page.mouse.down()
            until(lambda: page.wait_for_timeout(50) or len(stops) > n, 10, "STOP as the press begins")
            page.mouse.up()
            page.wait_for_timeout(1500)
            assert len(stops) == n + 1, stops[n:]
            page.get_by_test_id("stop").focus()
            with page.expect_request(lambda r: r.url.endswith("/api/stop") and r.method == "POST", timeout=30_000):
                page.keyboard.press("Enter")
            # The network drops (the page's requests fail): the page says the robot is not answering, then clears.
            offline = page.get_by_test_id("offline")
            until(offline.is_hidden, 10, "no note that the robot is not answering")
            page.route("**/api/**", lambda route: route.abort("internetdisconnected"))
            until(lambda: "No answer from the robot" in offline.inner_text(), 10, "the note that the robot is silent")
            page.unroute("**/api/**")
            offline.wait_for(state="hidden", timeout=10_000)
            page.close()
        # Restart: the tag is still there, on the page too.
        with live_server(settings) as url:
            page = open_page(browser, errors)
            page.goto(f"{url}/?token={TOKEN}")
            row = page.locator(f'#trials tr[data-trial="{done["id"]}"]')
            row.wait_for(timeout=30_000)
            assert "obstruction_in_gripper" in row.inner_text()
            # A new console has no berries yet: the plan panel says what comes first, not that a plan is to come.
            plan_text = page.get_by_test_id("plan")
            until(lambda: plan_text.inner_text().startswith("No plan waiting: Scan"), 10, "the empty plan's note")
            # On a phone the page stacks: nothing runs off to the side, STOP stays on screen as the panels scroll
            # by, and the 3D view keeps the page's width.
            page.set_viewport_size({"width": 390, "height": 844})
            time.sleep(1.0)
            assert page.evaluate("document.documentElement.scrollWidth") <= 390
            for button in ("stop", "overview", "approve"):  # targets a finger can hit
                b = page.get_by_test_id(button).bounding_box()
                assert b is not None and b["height"] >= 40, (button, b)
            scene = page.get_by_test_id("scene").bounding_box()
            assert scene is not None and scene["width"] >= 380 and scene["height"] >= 280
            for y in (0, 2000):
                page.evaluate(f"window.scrollTo(0, {y})")
                time.sleep(0.3)
                stop = page.get_by_test_id("stop").bounding_box()
                assert stop is not None and stop["x"] >= 0 and stop["x"] + stop["width"] <= 390, stop
                assert stop["y"] >= 0 and stop["y"] + stop["height"] <= 844, (y, stop)
            page.screenshot(path=str(ARTIFACTS / "console-phone.png"))
            # The calibration's dialog opens below the header: STOP is not covered and still takes a tap.
            page.evaluate("window.scrollTo(0, 0)")
            page.get_by_test_id("calibrate").click(no_wait_after=True)
            dialog = page.get_by_test_id("calibrate-dialog")
            dialog.wait_for(state="visible", timeout=10_000)
            box, stop = dialog.bounding_box(), page.get_by_test_id("stop").bounding_box()
            assert box is not None and stop is not None and box["y"] >= stop["y"] + stop["height"], (box, stop)
            assert box["y"] + box["height"] <= 844 and page.get_by_test_id("calibrate-start").is_visible()
            page.get_by_test_id("stop").click(trial=True, timeout=30_000)  # nothing lies over it
            page.get_by_test_id("calibrate-cancel").click(no_wait_after=True)
            dialog.wait_for(state="hidden", timeout=10_000)
            page.close()


@pytest.mark.browser
@pytest.mark.slow
def test_the_base_camera_is_calibrated_from_the_page(tmp_path: Path) -> None:
    """Calibrate camera, the whole run: the dialog says what will happen (cancelling it starts nothing), the header
    follows the ball's poses and at the end says how well the camera is calibrated. Judged by the simulator's truth;
    the file replaces the one in the data folder (kept beside it), the berries of the old pose are gone, the arm is
    back. Saves tests/artifacts/console-calibration-dialog.png, console-calibration.png and
    console-calibration-panel.png."""
    from robot.base_calibration import BaseCameraCalibration

    settings = Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN)
    BaseCameraCalibration().save(tmp_path / "base_camera.json")  # an earlier one, of no named robot: not applied
    with (
        chromium() as (browser, errors),
        live_server(settings) as url,
        httpx.Client(base_url=url, headers=AUTH, timeout=60) as api,
    ):
        page = open_page(browser, errors)
        native: list[str] = []  # the browser's own confirm() blocks the page, STOP included: none may open

        def on_dialog(dialog) -> None:  # type: ignore[no-untyped-def]
            native.append(dialog.message)
            dialog.dismiss()

        page.on("dialog", on_dialog)
        posted: list[str] = []
        page.on("request", lambda r: posted.append(r.url) if r.method == "POST" else None)
        page.goto(f"{url}/?token={TOKEN}")
        page.get_by_test_id("scan").click(no_wait_after=True)
        page.wait_for_selector("#berries tbody tr", timeout=60_000)
        q_scan = arm_joints(api.get("/api/state").json())
        status = page.locator("#status")
        # The earlier file does not say which robot it was made on: the panel says why it was not applied.
        note = page.get_by_test_id("calibration").inner_text()
        assert note.startswith("Not calibrated") and "does not say which robot it was made on" in note, note

        def seen(what: str) -> str | None:
            page.wait_for_timeout(100)  # lets playwright hand over the page's events
            text = status.inner_text()
            return text if what in text else None

        dialog = page.get_by_test_id("calibrate-dialog")
        page.get_by_test_id("calibrate").click(no_wait_after=True)
        dialog.wait_for(state="visible", timeout=10_000)
        said = dialog.inner_text()
        assert "red ball" in said and "unless the plants are kept" in said and "forgotten" in said, said
        keep = page.get_by_test_id("keep-plants")
        assert keep.is_visible() and not keep.is_checked()  # the simulator offers to keep them; not by default
        assert not page.get_by_test_id("calibrate-ready").is_visible()  # it holds the ball itself: Start is ready
        assert page.get_by_test_id("calibrate-start").is_enabled()
        page.screenshot(path=str(ARTIFACTS / "console-calibration-dialog.png"))
        page.keyboard.press("Escape")  # inside the dialog: cancel, not STOP
        dialog.wait_for(state="hidden", timeout=10_000)
        page.wait_for_timeout(500)
        assert api.get("/api/state").json()["calibration"] is None  # cancelled: nothing started
        assert not [u for u in posted if u.endswith("/api/stop")], posted
        page.get_by_test_id("calibrate").click(no_wait_after=True)
        page.get_by_test_id("calibrate-start").click(no_wait_after=True)
        until(lambda: seen("calibrating the base camera: pose"), 30, "the header to follow the ball's poses")
        assert api.get("/api/state").json()["calibration"]["plants"] == "taken away"
        # (a state poll sent just before the start may still land and show the old state for a moment)
        until(lambda: page.get_by_test_id("state").inner_text() == "calibrating", 10, "the pill to say so")
        assert page.get_by_test_id("calibrate").is_disabled()
        done = until(lambda: seen("Base camera calibrated:"), 180, "the calibration's outcome", every_s=0.5)
        assert "mm (ball seen at" in done and "In the simulator, points 40 cm ahead were" in done, done
        assert page.locator("#berries tbody tr").count() == 0  # placed with the old pose: scan again
        page.screenshot(path=str(ARTIFACTS / "console-calibration.png"))
        until(lambda: seen("base camera calibrated (residual"), 20, "the header's calibration note")
        assert not page.get_by_test_id("calibrate").is_disabled()
        state = api.get("/api/state").json()
        run, applied = state["calibration"], state["base_calibration"]
        assert run["status"] == "done" and run["poses_done"] == 30 and run["ball_seen"] >= 6 and not run["arm_away"]
        # Judged by the simulator's truth: points 40 cm in front of the camera, before and after.
        assert run["sim_pose_error_m"]["before"] > 0.005 and run["sim_pose_error_m"]["after"] < 0.003
        assert applied["file"] == str(tmp_path / "base_camera.json") and applied["rms_m"] < 0.002
        written = BaseCameraCalibration.load(tmp_path / "base_camera.json")
        assert written.rms_m == pytest.approx(applied["rms_m"]) and written.made_at == applied["made_at"]
        assert written.made_for == {"robot": "simulator", "scene": "base", "seed": 1}  # a restart starts with it
        assert BaseCameraCalibration.load(tmp_path / "base_camera.previous.json").rms_m is None
        assert api.get("/api/berries").json() == []
        assert np.abs(arm_joints(state) - q_scan).max() < 0.01  # back where it started
        # The side panel keeps it: the residual and, per pose the ball was seen at, its error before and after.
        before_m, after_m = np.array([[p["before_m"], p["after_m"]] for p in run["poses"]]).T
        assert np.median(after_m) < 0.2 * np.median(before_m)
        panel = page.get_by_test_id("calibration-panel")
        made = applied["made_at"].replace("T", " ").replace("+00:00", " UTC")
        assert panel.is_visible() and f"Calibrated {made}: residual" in page.get_by_test_id("calibration").inner_text()
        bars = page.locator("#residuals rect")
        assert bars.count() == 2 * run["ball_seen"] == 2 * len(run["poses"])
        after = [p["after_m"] for p in run["poses"]]
        heights = [float(bars.nth(2 * i + 1).get_attribute("height") or 0) for i in range(len(after))]
        assert heights.index(max(heights)) == after.index(max(after))  # the worst pose's bar is the tallest
        # Where the ball was taken: marked in the 3D view, counted by outcome under the panel's text.
        outcomes = [t["outcome"] for t in run["targets"]]
        legend = page.get_by_test_id("ball-legend").inner_text()
        assert len(outcomes) == 30 and f"{outcomes.count('seen')} seen" in legend, legend
        assert f"{outcomes.count('unreachable')} out of reach" in legend and "0 refused for the plants" in legend
        panel.scroll_into_view_if_needed()
        panel.screenshot(path=str(ARTIFACTS / "console-calibration-panel.png"))
        # Undo: back to the uncorrected pose and the earlier file, the undone one kept beside it.
        assert api.post("/api/scan").json()["berries"]
        page.get_by_test_id("undo-calibration").click(no_wait_after=True)
        asked = page.get_by_test_id("ask-dialog")
        asked.wait_for(state="visible", timeout=10_000)
        assert "Undo the last calibration?" in asked.inner_text()
        # Not modal: STOP stays within reach. (30 s: after a scan software WebGL takes 4-6 s a frame, and Playwright
        # waits for the page between its checks; 5 s failed here.)
        page.get_by_test_id("stop").click(trial=True, timeout=30_000)
        page.get_by_test_id("ask-yes").click(no_wait_after=True)
        until(lambda: seen("Calibration undone:"), 30, "the undo's outcome")
        state = api.get("/api/state").json()
        assert state["calibration"]["status"] == "undone" and state["base_calibration"] is None
        assert "does not say which robot" in state["base_calibration_note"]  # what the start said, again
        assert BaseCameraCalibration.load(tmp_path / "base_camera.json").rms_m is None
        assert BaseCameraCalibration.load(tmp_path / "base_camera.undone.json").made_at == applied["made_at"]
        assert not (tmp_path / "base_camera.previous.json").exists()
        assert api.get("/api/berries").json() == []  # placed with the undone pose
        until(lambda: not page.get_by_test_id("undo-calibration").is_visible(), 10, "the Undo button to go")
        assert "The last calibration was undone" in page.get_by_test_id("calibration").inner_text()
        again = api.post("/api/calibration/base-camera/undo")
        assert again.status_code == 409 and "the last run is undone" in again.json()["detail"]
        assert native == [], native
        page.close()


TIP_SIGNATURE = """() => { const i = document.getElementById("tip"); if (!i.naturalWidth) return null;
  const c = document.createElement("canvas"); c.width = 32; c.height = 24; const g = c.getContext("2d");
  g.drawImage(i, 0, 0, 32, 24); const d = g.getImageData(0, 0, 32, 24).data; let h = 0;
  for (let k = 0; k < d.length; k += 3) h = (h * 31 + d[k]) >>> 0; return h; }"""
"""A hash of the tip view's picture as the page shows it now (the camera's noise changes it from frame to frame)."""


def tip_view_moves(page: Any) -> bool:
    seen = set()
    for _ in range(6):
        seen.add(page.evaluate(TIP_SIGNATURE))
        time.sleep(0.3)
    return len(seen - {None}) > 1


@pytest.mark.browser
@pytest.mark.slow
def test_the_live_views_come_back_after_the_connection_breaks(tmp_path: Path) -> None:
    """A server restart, or the tunnel's wifi dropping the connection, ended the tip view's MJPEG response (the page
    read one then), and the <img> kept its last frame as if it were live; viser's 3D client retries only while its
    frame has the keyboard's focus, so it stayed "Inactive". Both come back once the page's event stream connects
    again; the tip view's pulls start again from the new server's frames."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = Settings(seed=1, realtime=True, data_dir=tmp_path, token=TOKEN)

    def viewers(url: str) -> int:
        return int(httpx.get(f"{url}/api/state", headers=AUTH, timeout=10).json()["viewers"])

    with chromium() as (browser, errors):
        page = open_page(browser, errors)
        with live_server(settings, port=port) as url:
            # The API's docs draw every operation with nothing from the internet (this machine has none).
            page.goto(f"{url}/docs?token={TOKEN}")
            until(lambda: page.locator(".opblock").count() >= 27, 20, "Swagger UI to draw the operations")
            page.goto(f"{url}/?token={TOKEN}")
            until(lambda: viewers(url) >= 1, 60, "the 3D client to connect")
            until(lambda: tip_view_moves(page), 30, "the live tip view")
            # A page held up by its own work (a slow phone drawing the 3D view) runs its timers late: that is not the
            # robot's silence, and the page must not say "No answer from the robot" for it.
            page.evaluate("""() => { window.silentSaid = 0; const note = document.getElementById("offline");
              new MutationObserver(() => {
                if (!note.hidden && note.textContent.includes("No answer")) window.silentSaid += 1;
              })
                .observe(note, {attributes: true, childList: true, characterData: true, subtree: true}); }""")
            for _ in range(2):
                page.evaluate("() => { const t = Date.now(); while (Date.now() - t < 5000); }")  # the page is stuck 5 s
                time.sleep(2.0)
            assert page.evaluate("window.silentSaid") == 0, "the page took its own stall for the robot's silence"
            # A page no one looks at (a phone in a pocket, another tab) pulls no frames; back in view, it does again.
            hide = """h => { Object.defineProperty(document, "hidden", {value: h, configurable: true});
              document.dispatchEvent(new Event("visibilitychange")); }"""
            frame = lambda: page.get_by_test_id("tip").get_attribute("data-frame")  # noqa: E731
            page.evaluate(hide, True)
            time.sleep(2.0)  # a pull under way ends, and the page shows its frame
            hidden_at = frame()
            time.sleep(1.5)
            assert frame() == hidden_at, "a hidden page went on pulling tip frames"
            page.evaluate(hide, False)
            until(lambda: frame() != hidden_at, 10, "the tip view to move once the page is seen again")
        time.sleep(2.0)  # the server is gone: the page says so
        until(lambda: page.get_by_test_id("offline").is_visible(), 10, "the page to say it has no answer")
        with live_server(settings, port=port) as url:
            until(lambda: viewers(url) >= 1, 60, "the 3D client to connect again")
            until(lambda: tip_view_moves(page), 30, "the tip view to move again")
            until(lambda: page.get_by_test_id("offline").is_hidden(), 10, "the red bar to go")
        # Started again with another token, the console answers 401: the bar says so, not that the robot is silent.
        with live_server(replace(settings, token="another-token"), port=port):
            offline = page.get_by_test_id("offline")
            until(lambda: "refuses this page's access token" in offline.inner_text(), 10, "the note on the token")


SHEETS = """() => [...document.querySelectorAll('div[style*="position: fixed"][style*="bottom: 0px"]')]
  .map((sheet) => sheet.offsetHeight)"""


@pytest.mark.browser
@pytest.mark.slow
def test_on_a_phone_viser_s_control_sheet_leaves_the_3d_view_free_until_tapped(tmp_path: Path) -> None:
    """On a phone viser shows its own controls as a sheet over the lower 60% of the 3D view, open at first. The page
    closes it as it appears; a tap on its handle opens it, and it stays open. On a desktop there is no such sheet."""
    settings = Settings(seed=1, realtime=False, data_dir=tmp_path, token=TOKEN)
    with chromium() as (browser, errors), live_server(settings) as url:
        phone = browser.new_context(viewport={"width": 390, "height": 844}, has_touch=True, is_mobile=True)
        page = phone.new_page()
        page.set_default_timeout(90_000)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{url}/?token={TOKEN}")
        page.frame_locator("#scene").locator("canvas").first.wait_for(state="visible", timeout=60_000)
        scene = next(f for f in page.frames if "/viser/" in f.url)
        handle = scene.get_by_text("Connected").first
        handle.wait_for(state="visible", timeout=60_000)
        view = scene.evaluate("() => innerHeight")  # 464 px; the sheet open 278, shut 46 (its handle, 3.5 em)
        until(lambda: (sheets := scene.evaluate(SHEETS)) and sheets[0] < view / 6, 20, "the sheet to close")
        handle.dispatch_event("click")  # as a tap on the handle does
        until(lambda: scene.evaluate(SHEETS)[0] > view / 3, 10, "the sheet to open on a tap")
        time.sleep(4.0)  # past the page's first look at the sheet: it is left as the operator set it
        assert scene.evaluate(SHEETS)[0] > view / 3
        phone.close()
        desktop = open_page(browser, errors)
        desktop.goto(f"{url}/?token={TOKEN}")
        desktop.frame_locator("#scene").locator("canvas").first.wait_for(state="visible", timeout=60_000)
        assert next(f for f in desktop.frames if "/viser/" in f.url).evaluate(SHEETS) == []
