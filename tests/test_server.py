"""The console app serves its page, the viser client and the relay, all on one port, behind a token."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import viser
from fastapi.testclient import TestClient

from server.api import NOTE_MAX_CHARS
from server.app import create_app
from server.auth import COOKIE, load_or_create_token
from server.session import RobotSession
from server.settings import Settings

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(seed=2, realtime=False, data_dir=tmp_path_factory.mktemp("data"), token=TOKEN)
    with TestClient(create_app(settings)) as c:
        yield c


def test_health_is_open_and_state_needs_the_token(client: TestClient) -> None:
    assert client.get("/api/health").json() == {"status": "ok"}
    client.cookies.clear()
    r = client.get("/api/state")
    assert r.status_code == 401 and "token" in r.json()["detail"]
    state = client.get("/api/state", headers=AUTH).json()
    assert state["backend"].startswith("sim:base") and state["detector"] == "berrynet.pt"
    assert set(state["joints_rad"]) >= {"joint1", "joint6", "camera_pan", "camera_tilt"}
    assert state["state"] == "idle"


def test_ids_beyond_sqlites_range_are_refused_not_a_server_error(client: TestClient) -> None:
    """Found by schemathesis: a trial id past SQLite's 64-bit integers overflowed in the store (500). Now such ids,
    in the path or the query, are refused with the limit named; the largest valid one is simply not found."""
    big = 2**63
    for path in (
        f"/api/trials/{big}",
        f"/api/trials/{big}/keyframes",
        f"/api/trials/1/keyframes/{big}.jpg",
        "/api/trials/-3/keyframes/0.jpg",
        f"/api/trials?run={big}",
        f"/api/trials?before={big}",
        f"/api/trials.csv?run={big}",
        f"/api/summary?run={big}",
    ):
        r = client.get(path, headers=AUTH)
        assert r.status_code == 422, (path, r.status_code, r.text)
        assert "less than or equal to 9223372036854775807" in r.text or "greater than or equal to" in r.text, path
    r = client.put(f"/api/trials/{big}/failure", json={"cause": "occlusion"}, headers=AUTH)
    assert r.status_code == 422
    r = client.get(f"/api/trials/{big - 1}", headers=AUTH)
    assert r.status_code == 404 and r.json()["detail"] == f"no trial {big - 1}"


def test_the_refusals_are_the_ones_the_api_documents(client: TestClient) -> None:
    """Found by schemathesis: the OpenAPI schema named only 200 and 422, so an API client generated from it did not
    know the 404s, 409s and 400s the console answers, and the cause check's own 422 did not have the shape the
    schema gives every 422; a flag given as 0 was read as false, and an empty cause, valid by the schema, was
    refused; a 405's Allow named one of a path's two methods. Each refusal below is listed for its operation, with
    its body's shape."""
    schema = client.app.openapi()  # type: ignore[attr-defined]
    refused = [
        ("GET", "/api/plans/{plan_id}", "/api/plans/nope", None, 404),
        ("POST", "/api/plans/{plan_id}/approve", "/api/plans/nope/approve", None, 404),
        ("POST", "/api/plans/{plan_id}/reject", "/api/plans/nope/reject", None, 404),
        ("POST", "/api/plans/{plan_id}/replan", "/api/plans/nope/replan", {}, 404),
        ("POST", "/api/plans/{plan_id}/replan", "/api/plans/nope/replan", {"offset_m": 0.3}, 422),  # 0.04-0.25 m
        ("POST", "/api/calibration/base-camera", "/api/calibration/base-camera", {"keep_plants": 0}, 422),  # no 0
        ("POST", "/api/targets", "/api/targets", {"berry_id": "zz"}, 404),
        ("POST", "/api/targets", "/api/targets", b"\x15\xff{\xfe", 400),  # not even text
        ("POST", "/api/view/focus", "/api/view/focus", {"berry_id": "zz"}, 404),
        ("GET", "/api/trials/{trial_id}", "/api/trials/999999", None, 404),
        ("GET", "/api/trials/{trial_id}/keyframes", "/api/trials/999999/keyframes", None, 404),
        ("GET", "/api/trials/{trial_id}/keyframes/{idx}.jpg", "/api/trials/999999/keyframes/0.jpg", None, 404),
        ("PUT", "/api/trials/{trial_id}/failure", "/api/trials/999999/failure", {"cause": "occlusion"}, 404),
        ("PUT", "/api/trials/{trial_id}/failure", "/api/trials/1/failure", {"cause": "gremlins"}, 422),
        ("PUT", "/api/trials/{trial_id}/failure", "/api/trials/1/failure", {"note": 3}, 422),
        ("GET", "/api/trials", "/api/trials?run=99999", None, 404),
        ("GET", "/api/trials.csv", "/api/trials.csv?run=99999", None, 404),
        ("GET", "/api/summary", "/api/summary?run=99999", None, 404),
        ("POST", "/api/calibration/base-camera/undo", "/api/calibration/base-camera/undo", None, 409),
        ("POST", "/api/retreat", "/api/retreat", None, 409),
    ]
    for method, operation, url, body, status in refused:
        if isinstance(body, bytes):  # a body that is not JSON
            r = client.request(method, url, content=body, headers={**AUTH, "Content-Type": "application/json"})
        else:
            r = client.request(method, url, json=body, headers=AUTH)
        assert r.status_code == status, (method, url, r.status_code, r.text)
        documented = schema["paths"][operation][method.lower()]["responses"]
        assert str(status) in documented, (method, operation, status, sorted(documented))
        content = documented[str(status)]["content"]["application/json"]["schema"]["$ref"]
        if status == 422:  # FastAPI's shape: a list of the fields at fault
            assert content.endswith("/HTTPValidationError")
            assert all({"loc", "msg", "type"} <= set(e) for e in r.json()["detail"]), r.text
        else:
            assert content.endswith("/Problem") and set(r.json()) == {"detail"} and isinstance(r.json()["detail"], str)
    client.cookies.clear()
    assert client.get("/api/state").status_code == 401
    # Every operation of the API lists the token's 401 (the health check needs none), as a Problem, and has an
    # operationId a generated client can call it by (its function's name, none twice).
    ids = []
    for path, ops in schema["paths"].items():
        for method, op in ops.items():
            assert ("401" in op["responses"]) == (path != "/api/health"), (method, path)
            ids.append(op["operationId"])
    assert len(set(ids)) == len(ids) and "get_trials" in ids and "approve_plan" in ids, ids
    # A method the path does not take: 405 with every method it does take (two routes here, one of each).
    wrong = client.delete("/api/calibration/base-camera", headers=AUTH)
    assert wrong.status_code == 405 and wrong.headers["allow"] == "GET, POST", wrong.headers
    csv = client.get("/api/trials.csv", headers=AUTH)
    assert csv.headers["content-type"].startswith("text/csv")
    assert "text/csv" in schema["paths"]["/api/trials.csv"]["get"]["responses"]["200"]["content"]


def test_the_api_docs_load_nothing_from_the_internet(client: TestClient) -> None:
    """FastAPI's /docs loads Swagger UI from a CDN, so in a tunnel without internet it was blank. Every file it
    names now comes from the console itself (a browser test checks it draws every operation)."""
    html = client.get("/docs", headers=AUTH)
    assert html.status_code == 200 and "text/html" in html.headers["content-type"]
    files = re.findall(r'(?:src|href)="([^"]+)"', html.text) + re.findall(r"url: '([^']+)'", html.text)
    assert files and all(f.startswith("/") for f in files), files  # no other host
    for f in files:
        assert client.get(f, headers=AUTH).status_code == 200, f
    assert client.get("/assets/core.py", headers=AUTH).status_code == 404  # of fastapi-offline, only the page's files


def test_the_console_runs_the_weights_it_is_given(tmp_path: Path) -> None:
    from perception.learned import DEFAULT_WEIGHTS

    small = DEFAULT_WEIGHTS.with_name("berrynet_small.pt")
    settings = Settings(seed=2, realtime=False, data_dir=tmp_path, token=TOKEN, weights=small)
    with TestClient(create_app(settings)) as c:
        assert c.get("/api/state", headers=AUTH).json()["detector"] == "berrynet_small.pt"


def test_every_route_but_health_answers_401_without_the_token(client: TestClient) -> None:
    client.cookies.clear()
    checked = 0
    paths = client.app.openapi()["paths"]  # type: ignore[attr-defined]
    routes = [(m.upper(), p) for p, ops in paths.items() for m in ops]
    routes += [("GET", "/"), ("GET", "/viser/"), ("GET", "/assets/{name}"), ("GET", "/openapi.json"), ("GET", "/docs")]
    for method, path in routes:
        if path == "/api/health":
            continue
        url = path.replace("{plan_id}", "p1").replace("{trial_id}", "1").replace("{name}", "app.js")
        r = client.request(method, url)
        assert r.status_code == 401, (method, path, r.status_code)
        checked += 1
    assert checked >= 20
    for ws_path in ("/viser/ws", "/api/events"):
        with pytest.raises(Exception) as err, client.websocket_connect(ws_path):
            pass
        assert "401" in repr(err.value) or getattr(err.value, "status_code", None) == 401


def test_text_goes_compressed_and_pictures_and_the_live_stream_as_they_are(client: TestClient) -> None:
    """For a tunnel's slow wifi the page, its script, the 3D client and the API's JSON go gzip-compressed; the JPEGs
    are compressed already, and a compressor would hold back the live MJPEG stream's frames."""
    gz = {**AUTH, "Accept-Encoding": "gzip"}
    assert client.post("/api/scan", headers=AUTH).json()["berries"]
    for path in ("/viser/", "/assets/app.js", "/api/berries", "/openapi.json"):
        r = client.get(path, headers=gz)
        assert r.status_code == 200 and r.headers.get("content-encoding") == "gzip", path
    tip = client.get("/api/tip.jpg", params={"after": -1}, headers=gz)
    assert tip.headers["content-type"] == "image/jpeg" and "content-encoding" not in tip.headers
    # The MJPEG stream: test_an_open_mjpeg_view_does_not_hold_up_shutdown reads it from a real server.


def test_token_in_the_url_becomes_a_cookie(client: TestClient) -> None:
    client.cookies.clear()
    r = client.get(f"/?token={TOKEN}", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].endswith("/")
    assert COOKIE in r.cookies
    client.cookies.set(COOKIE, TOKEN)
    page = client.get("/")
    assert page.status_code == 200 and "/assets/app.js" in page.text
    assert client.get("/api/state").status_code == 200
    client.cookies.clear()


def test_page_and_viser_client(client: TestClient) -> None:
    viser_page = client.get("/viser/", headers=AUTH)
    assert viser_page.status_code == 200 and "<html" in viser_page.text.lower()
    assert "viser/ws" in client.get("/assets/app.js", headers=AUTH).text
    page = client.get("/", headers=AUTH).text
    linked = re.findall(r'(?:href|src)="(/assets/[^"]+)"', page)
    assert {"/assets/app.js", "/assets/style.css", "/assets/favicon.svg"} <= set(linked)
    for path in linked:  # every file the page links is served (the browser asks for its icon too)
        assert client.get(path, headers=AUTH).status_code == 200, path
    assert client.get("/assets/favicon.svg", headers=AUTH).headers["content-type"].startswith("image/svg+xml")
    # The tag form's note stops where the API would refuse it, so nothing typed there is lost to a 422.
    assert re.search(rf'id="tag-note"[^>]*maxlength="{NOTE_MAX_CHARS}"', page)


def test_relay_speaks_to_the_private_viser_server(client: TestClient) -> None:
    client.cookies.set(COOKIE, TOKEN)
    with client.websocket_connect("/viser/ws", subprotocols=[f"viser-v{viser.__version__}"]) as ws:
        message = ws.receive_bytes()  # the scene's first messages arrive through the relay
        assert len(message) > 0
    client.cookies.clear()


def test_generated_token_is_kept(tmp_path: Path) -> None:
    a = load_or_create_token(tmp_path, None)
    assert len(a) >= 24 and load_or_create_token(tmp_path, None) == a
    assert load_or_create_token(tmp_path, "given") == "given"


@pytest.mark.parametrize("backend", ["sim", "sim-inprocess"])
def test_both_simulated_backends_drive_the_same_session(backend: str, tmp_path: Path) -> None:
    """The default (simulator in its own process) and the in-process one: same readings, same plants, same
    judge, and closing the session ends the simulator."""
    session = RobotSession.create(Settings(backend=backend, seed=2, realtime=False, data_dir=tmp_path))
    try:
        assert session.simulator is not None
        layout = session.simulator.layout()
        assert len(layout.berries) > 5
        assert set(session.joint_positions()) >= {"joint1", "joint6", "camera_pan", "camera_tilt"}
        frame = session.scan()
        assert frame.color.shape == (480, 640, 3)
        verdict = session.simulator.score(layout.berries[0].id, 0.0, None)
        assert not verdict.success and verdict.cause is not None  # the arm is at home, far from any berry
    finally:
        session.close()
    if backend == "sim":
        assert session.backend.arm.fault() is not None  # its process is gone, and the arm says so


def test_idle_time_flows_at_the_wall_clock_pace_when_trials_run_fast(tmp_path: Path) -> None:
    """With ``realtime=False`` trials run as fast as the CPU allows, but a waiting robot is not fast-forwarded:
    the idle clock once spun flat out (rendering live tip frames nobody needed that often) and starved the
    browser. Only an upper bound is checked: a busy machine may let idle time lag, never race ahead."""
    session = RobotSession.create(Settings(backend="sim-inprocess", seed=2, realtime=False, data_dir=tmp_path))
    try:
        clock = session.backend.clock
        session.start()
        time.sleep(0.3)
        t0_sim, t0_wall = clock.now(), time.monotonic()
        time.sleep(1.5)
        advanced_sim, advanced_wall = clock.now() - t0_sim, time.monotonic() - t0_wall
        assert 0.0 < advanced_sim <= 1.2 * advanced_wall + 0.1, (advanced_sim, advanced_wall)
    finally:
        session.close()


def test_an_open_event_socket_does_not_hold_up_shutdown(tmp_path: Path) -> None:
    """The handler listens for the close, so an idle event stream ends when the server closes the socket at
    shutdown (before, it waited on its queue until uvicorn gave up after its grace period and cancelled it,
    printing a traceback)."""
    from websockets.sync.client import connect

    from tests.live_server import live_server

    settings = Settings(seed=2, realtime=False, data_dir=tmp_path, token=TOKEN)
    with live_server(settings) as url:
        ws = connect(url.replace("http", "ws") + "/api/events", additional_headers={"Authorization": f"Bearer {TOKEN}"})
        assert '"hello"' in str(ws.recv(timeout=10))
        t0 = time.monotonic()
    shutdown_s = time.monotonic() - t0
    ws.close()
    assert shutdown_s < 2.5, shutdown_s  # the server's grace period is 3 s


@pytest.mark.slow
def test_an_open_mjpeg_view_does_not_hold_up_shutdown(tmp_path: Path) -> None:
    """The server tells the tip stream to end before it waits for open responses (before, the MJPEG view held
    every shutdown for the 3 s grace period and was then cancelled with a traceback)."""
    import threading

    import httpx

    from tests.live_server import live_server

    settings = Settings(seed=2, realtime=False, data_dir=tmp_path, token=TOKEN)
    got: list[int] = []
    encodings: list[str | None] = []
    ended = threading.Event()

    def watch(url: str) -> None:
        headers = {"Authorization": f"Bearer {TOKEN}", "Accept-Encoding": "gzip"}
        with httpx.stream("GET", url + "/api/tip.mjpg", headers=headers, timeout=30) as r:
            encodings.append(r.headers.get("content-encoding"))  # none: a compressor would hold frames back
            for chunk in r.iter_bytes():
                got.append(len(chunk))
        ended.set()

    with live_server(settings) as url:
        viewer = threading.Thread(target=watch, args=(url,), daemon=True)
        viewer.start()
        t_wait = time.monotonic()
        while sum(got) < 10_000 and time.monotonic() - t_wait < 20:
            time.sleep(0.05)
        assert sum(got) >= 10_000, "no frames came"
        t0 = time.monotonic()
    shutdown_s = time.monotonic() - t0
    assert shutdown_s < 2.5, shutdown_s  # the server's grace period is 3 s
    assert ended.wait(5), "the stream did not end"
    assert encodings == [None]


def test_a_tip_camera_that_sends_nothing_shows_a_picture_that_says_so() -> None:
    """No tip frame yet (the camera unplugged, the simulator gone before a page watched): the live view's stream
    sends a picture saying so after a second, so the page's <img> does not wait for ever (it held the page's load
    event), and the single-frame route answers 503 instead of an empty image; the first real frame replaces it."""
    import threading
    from types import SimpleNamespace

    import cv2
    import numpy as np
    from fastapi import FastAPI

    from server.api import router
    from server.tip import TipStream, placeholder_jpeg

    tip = TipStream()
    app = FastAPI()
    session = SimpleNamespace(watchers=0, pulled=lambda: None)
    app.state.console = SimpleNamespace(service=SimpleNamespace(tip=tip), session=session)
    app.include_router(router)
    client = TestClient(app)
    single = client.get("/api/tip.jpg")
    assert single.status_code == 503 and "no tip-camera frame yet" in single.json()["detail"]
    frame = cv2.imencode(".jpg", np.full((240, 320, 3), (0, 0, 200), np.uint8))[1].tobytes()
    threading.Timer(1.5, tip.put, args=(frame,)).start()  # the camera comes back
    threading.Timer(3.0, tip.close).start()  # then the server goes down, which ends the stream
    with client.stream("GET", "/api/tip.mjpg") as r:
        body = b"".join(r.iter_bytes())
    parts = [p.split(b"\r\n\r\n", 1)[1].rstrip(b"\r\n") for p in body.split(b"--frame\r\n") if p]
    assert parts[0] == placeholder_jpeg() and parts[1:] == [frame]
    picture = cv2.imdecode(np.frombuffer(parts[0], np.uint8), cv2.IMREAD_COLOR)
    assert picture.shape == (240, 320, 3) and picture.max() > 150 and np.median(picture) < 40  # light words on dark


def test_the_page_pulls_the_newest_tip_frame_one_at_a_time(monkeypatch: pytest.MonkeyPatch) -> None:
    """GET /api/tip.jpg?after=N waits for a frame newer than N and gives the newest, not the next in a queue: a
    viewer on a slow link that takes frames this way sees the camera as it is now (an MJPEG stream fell 6 s behind
    in 8 s at 150 kB/s, bench/console.py). No frame within the wait is a 204; a number from before a restart gives
    the newest frame at once; each pull keeps the idle tip view live."""
    import threading
    from types import SimpleNamespace

    from fastapi import FastAPI

    import server.api
    from server.api import router
    from server.tip import TipStream

    monkeypatch.setattr(server.api, "TIP_WAIT_S", 0.5)
    tip, pulls = TipStream(), []
    app = FastAPI()
    session = SimpleNamespace(watchers=0, pulled=lambda: pulls.append(time.monotonic()))
    app.state.console = SimpleNamespace(service=SimpleNamespace(tip=tip), session=session)
    app.include_router(router)
    client = TestClient(app)
    for k in range(3):
        tip.put(b"frame %d" % k)
    first = client.get("/api/tip.jpg", params={"after": -1})
    assert first.status_code == 200 and first.headers["X-Frame-Index"] == "2" and first.content == b"frame 2"
    threading.Timer(0.2, lambda: [tip.put(b"frame %d" % k) for k in (3, 4)]).start()
    t0 = time.monotonic()
    later = client.get("/api/tip.jpg", params={"after": 2})  # waits for the camera, then takes the newest
    assert time.monotonic() - t0 >= 0.15 and later.headers["X-Frame-Index"] in ("3", "4")
    newest = client.get("/api/tip.jpg", params={"after": 3})
    assert newest.headers["X-Frame-Index"] == "4" and newest.content == b"frame 4"
    t0 = time.monotonic()
    none = client.get("/api/tip.jpg", params={"after": 4})  # the camera sends nothing
    assert none.status_code == 204 and none.headers["X-Frame-Index"] == "4" and time.monotonic() - t0 >= 0.45
    restarted = client.get("/api/tip.jpg", params={"after": 5000})  # numbered by a console before a restart
    assert restarted.status_code == 200 and restarted.content == b"frame 4"
    assert client.get("/api/tip.jpg", params={"after": -2}).status_code == 422
    tip.close()  # the server going down: no frame will come, and the page should not ask again at once
    closing = client.get("/api/tip.jpg", params={"after": 4})
    assert closing.status_code == 503 and "shutting down" in closing.json()["detail"]
    assert len(pulls) == 6


def test_a_pulled_tip_frame_keeps_the_idle_view_live_a_while(monkeypatch: pytest.MonkeyPatch) -> None:
    import server.session
    from server.session import RobotSession

    monkeypatch.setattr(server.session, "PULL_HOLD_S", 0.3)
    session = RobotSession(backend=None, simulator=None)  # type: ignore[arg-type]
    assert not session.watching
    session.pulled()
    assert session.watching
    time.sleep(0.4)
    assert not session.watching
    session.watchers += 1  # an MJPEG stream open
    assert session.watching


def test_the_3d_views_cloud_draws_overlapping_views_once_unless_asked_for_every_point() -> None:
    """``Settings.cloud_voxel_m``: a wall seen twice from the same pose draws once; None draws both views."""
    import numpy as np

    from perception.camera import Intrinsics
    from robot.interfaces import RGBDFrame
    from server.scene import ConsoleScene

    K = Intrinsics.from_vertical_fov(64, 48, np.radians(42.0))
    wall = np.full((48, 64), 0.8, np.float32)
    color = np.zeros((48, 64, 3), np.uint8)
    views = [RGBDFrame(color, wall, K, np.eye(4), t_s) for t_s in (0.0, 1.0)]
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        every = ConsoleScene(server, None).show_point_cloud(views)
        scene = ConsoleScene(server, 0.005)
        thinned = scene.show_point_cloud(views)
    finally:
        server.stop()
    assert every == 2 * 32 * 24  # every second pixel of each view, both views
    assert thinned == every // 2  # the points lie 2.5 cm apart, each in a 5 mm cube of its own with its repeat
    assert scene.cloud_points == thinned  # what GET /api/state reports
