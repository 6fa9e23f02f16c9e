"""The console's FastAPI app: one port for the page, the API and the relay to the private viser server.

Everything but ``/api/health`` needs the access token (server/auth.py), the websockets included.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import io
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import fastapi_offline
import numpy as np
import uvicorn
import viser
from fastapi import FastAPI, Request, WebSocket
from fastapi.exception_handlers import http_exception_handler
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.gzip import GZipMiddleware
from starlette.responses import PlainTextResponse
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from perception.learned import DEFAULT_WEIGHTS, LearnedDetector
from robot.errors import RobotError
from robot.interfaces import TipFrame
from robot.model import ARM_JOINTS
from server import auth
from server.api import events_socket, router
from server.calibrate_base import choose_base_calibration
from server.relay import relay
from server.scene import ConsoleScene
from server.service import ConflictError, ConsoleService, InvalidInput, NotFoundError
from server.session import RobotSession
from server.settings import Settings
from server.store import StorageError, Store

log = logging.getLogger(__name__)
VISER_CLIENT = Path(viser.__file__).parent / "client" / "build" / "index.html"
GZIP_EXCLUDED = ("image/jpeg", "image/png", "image/svg+xml", "multipart/x-mixed-replace")
"""Responses left uncompressed: the images (JPEG and PNG are compressed already; the favicon is tiny) and the live
MJPEG stream."""

FRUSTUM_PERIOD_S = 0.2
"""The tip image on the 3D frustum is refreshed at 5 Hz while the arm moves (the 2D panel gets every frame) ..."""
FRUSTUM_STILL_PERIOD_S = 2.0
"""... and every 2 s while it stands still. Each change to the scene makes the 3D client draw for a quarter of a
second (viser renders on demand), so at 5 Hz it never stopped drawing a scene in which nothing moved: on a weak or
software-rendered GPU that is every frame, and the page's buttons wait for them."""
FRUSTUM_STILL_RAD = 1e-4
"""Joints within this of where the frustum was last drawn count as standing still."""


def frontend_file(name: str) -> Path:
    return Path(str(resources.files("frontend_assets") / name))


Judge = Callable[[str, list[float], float, str | None], tuple[str | None, float | None, str]]


def sim_judge(session: RobotSession) -> Judge | None:
    """In simulation the scorer decides a trial's automatic cause from ground truth."""
    simulator = session.simulator
    if simulator is None:
        return None
    berries = simulator.layout().berries

    def judge(
        berry_id: str, p_base: list[float], since_s: float, cause: str | None
    ) -> tuple[str | None, float | None, str]:
        p = np.asarray(p_base)
        truth = min(berries, key=lambda b: float(np.linalg.norm(b.center_m - p)))
        if np.linalg.norm(truth.center_m - p) > 0.02:
            return cause or "detection_failure", None, "no real berry within 2 cm of the selected estimate"
        s = simulator.score(truth.id, since_s, cause)  # called while the trial still holds the clock
        return s.cause, s.final_error_m, s.detail

    return judge


@dataclass
class Console:
    """Everything the running app holds, built in the lifespan and closed with it."""

    settings: Settings
    token: str
    session: RobotSession
    store: Store
    service: ConsoleService
    viser_server: viser.ViserServer
    scene: ConsoleScene
    _last_frustum: float = 0.0
    _frustum_checked: float = 0.0
    _frustum_q: np.ndarray | None = None

    @classmethod
    def start(cls, settings: Settings) -> Console:
        token = auth.load_or_create_token(settings.data_dir, settings.token)
        calibration, calibration_note = choose_base_calibration(settings, settings.saved_base_calibration)
        settings = replace(settings, base_calibration=calibration)
        store = Store(settings.data_dir)
        session = RobotSession.create(settings)
        weights = settings.weights or DEFAULT_WEIGHTS
        try:
            service = ConsoleService(
                settings,
                session,
                store,
                LearnedDetector(weights),
                LearnedDetector.for_tip_camera(weights),
                judge=sim_judge(session),
                calibration_note=calibration_note,
            )
        except BaseException:  # the store full, the weights unreadable: the robot (the simulator's process) is let go
            session.close()
            raise
        # Private to loopback on a free port; its banner would advertise that port, so it is silenced.
        with contextlib.redirect_stdout(io.StringIO()):
            server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        scene = ConsoleScene(server, settings.cloud_voxel_m)
        console = cls(settings, token, session, store, service, server, scene)
        scene.on_berry_click = console._clicked
        service.viewer_count = lambda: len(server.get_clients())
        service.cloud_point_count = lambda: scene.cloud_points
        service.add_listener(console._on_event)
        session.on_idle_tip_frame = console._idle_tip_frame
        # Between actions too, the page hears of a robot gone, and of it back.
        session.on_robot_error = lambda exc: service.robot_unreadable(exc, "idle")
        session.on_robot_answers = lambda: service.robot_readable("idle")
        service.publisher.on_image = console._update_frustum
        scene.update_joints(session.joint_positions())
        scene.show_point_cloud(session.scan())
        if session.simulator is not None:
            scene.show_plants(session.simulator.layout(), visible=False)
        session.start()
        return console

    def _clicked(self, berry_id: str) -> None:
        """A click on a berry sphere: the same service call as POST /api/targets. What refuses it (the arm busy, a
        berry forgotten) goes to the page as a notice, since a click in the 3D view has no answer of its own."""
        try:
            self.service.select_target(berry_id)
        except (ConflictError, NotFoundError) as exc:
            self.service.notify(f"berry {berry_id}: {exc}")

    def _on_event(self, message: dict[str, Any]) -> None:
        kind, data = message["kind"], message["data"]
        if kind == "berries":
            self.scene.show_berries(data["berries"])
            state = self.service.pipeline.state.value
            stopped_scan = state == "failed" and self.service.last_scan["stopped"]  # the views it took, drawn
            if self.service.scan_frames and (state == "select" or stopped_scan):
                self.scene.show_point_cloud(self.service.scan_frames)
        elif kind == "plan":
            q = None
            if data.get("q_rad") is not None:
                q = self.session.joint_positions()
                q.update(zip(ARM_JOINTS, data["q_rad"], strict=True))
            self.scene.show_plan(data, q)
        elif kind == "calibration":
            if "targets" in data:  # where the ball went, as it goes; a run undone keeps its markers
                self.scene.show_calibration_targets(data["targets"])
            if data["status"] in ("done", "undone") and self.service.scan_frames:
                self.scene.show_point_cloud(self.service.scan_frames)  # the old cloud was placed with the old pose
        elif kind == "state" and (
            data["state"] == "scan" or (data["state"], data["previous"]) == ("select", "retreat")
        ):
            self.scene.clear_plan()  # a new scan, or back from a trial: no plan is pending
            if data["state"] == "scan":
                self.scene.show_calibration_targets([])  # the calibration's markers go with the old scene

    def _idle_tip_frame(self, frame: TipFrame) -> None:
        """The live view between trials (boxes are added by the publisher, from every third frame)."""
        self.service.publisher.submit(frame.image, None, frame.index)

    def _update_frustum(self, image: np.ndarray) -> None:
        """The tip camera's frustum in the 3D scene with its newest image (called by the tip publisher)."""
        now = time.monotonic()
        if now - self._frustum_checked < FRUSTUM_PERIOD_S:
            return
        self._frustum_checked = now
        q = self.session.backend.arm.joint_state().positions_rad
        still = self._frustum_q is not None and np.abs(q - self._frustum_q).max() < FRUSTUM_STILL_RAD
        if still and now - self._last_frustum < FRUSTUM_STILL_PERIOD_S:
            return
        self._last_frustum, self._frustum_q = now, q.copy()
        kin = self.service.pipeline.planner.kinematics
        T = kin.fk(q)
        K = self.session.backend.tip_camera.intrinsics
        self.scene.show_tip_frustum(T, image[::2, ::2], 2 * float(np.arctan(K.width_px / (2 * K.fx_px))))

    def stream_joints(self, stop: threading.Event) -> None:
        """Joint states to the 3D scene at ``joint_update_hz`` until ``stop``, on a thread of its own (not the
        event loop, which must stay free for requests); only joints that moved are sent."""
        period = 1.0 / self.settings.joint_update_hz
        due = time.monotonic()
        silent = False  # a robot that does not answer is logged once (the page shows why), not at 30 Hz
        while True:
            due += period
            late = time.monotonic() - due
            if late > 0:
                due += late  # fell behind (a busy CPU): carry on from now rather than burst to catch up
            if stop.wait(max(0.0, -late)):
                return
            try:
                self.scene.update_joints(self.session.joint_positions())
                silent = False
            except RobotError as exc:
                if not silent:
                    log.error("the 3D scene's joints: %s", exc)
                silent = True
            except Exception:  # a broken viewer must not end the stream for good
                log.exception("updating the robot in the 3D scene failed")

    def close(self) -> None:
        """Halt the arm, then close the rest. A robot that no longer answers cannot be halted and is said so in one
        line, and the rest closes all the same: a service manager (systemd, or ``timeout``) stops the console and
        the simulator's process at once, so at shutdown the simulator may be gone already."""
        try:
            self.service.stop()
        except RobotError as exc:
            log.warning("shutting down, the robot could not be told to stop: %s", exc)
        finally:
            self.service.publisher.close()
            try:
                self.session.close()
            finally:
                self.viser_server.stop()


class TokenGate:
    """Every HTTP route but the health check needs the token (websockets check it in their handlers, where a
    denial can be answered with a proper 401). A plain ASGI middleware: starlette's ``BaseHTTPMiddleware``
    runs each request through extra tasks and streams, which costs latency under load."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in auth.OPEN_PATHS:
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        console: Console | None = getattr(request.app.state, "console", None)
        token, from_query = auth.presented_token(request)
        if console is None or not auth.valid(token, console.token):
            denial = JSONResponse(
                {"detail": "missing or wrong access token: send 'Authorization: Bearer TOKEN' or open the URL "
                 "printed at start (it carries ?token=)"},
                status_code=401,
            )  # fmt: skip
            await denial(scope, receive, send)
            return
        if not from_query:
            await self.app(scope, receive, send)
            return
        cookie = Response()
        cookie.set_cookie(auth.COOKIE, console.token, httponly=True, samesite="strict")
        set_cookie = [(k, v) for k, v in cookie.raw_headers if k == b"set-cookie"]
        if request.method == "GET" and not scope["path"].startswith("/api/"):
            # Drop the token from the address bar; the cookie carries it from now on.
            redirect = RedirectResponse(request.url.remove_query_params("token"), status_code=303)
            redirect.raw_headers.extend(set_cookie)
            await redirect(scope, receive, send)
            return

        async def send_with_cookie(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), *set_cookie]}
            await send(message)

        await self.app(scope, receive, send_with_cookie)


class ConsoleServer(uvicorn.Server):
    """uvicorn's server, which first tells the console's open streams to end when it shuts down. uvicorn waits for
    open responses to finish before the app's own shutdown runs, and an MJPEG view never finishes by itself: it
    held every shutdown for the whole grace period, then was cancelled with a traceback."""

    def __init__(self, config: uvicorn.Config, app: FastAPI) -> None:
        super().__init__(config)
        self.console_app = app

    async def shutdown(self, sockets: list[Any] | None = None) -> None:
        console: Console | None = getattr(self.console_app.state, "console", None)
        if console is not None:
            console.service.tip.close()
        await super().shutdown(sockets)


def serve(settings: Settings, **uvicorn_options: Any) -> ConsoleServer:
    """A server for the console on ``settings.host``/``settings.port`` (call ``run()`` on it)."""
    app = create_app(settings)
    options = {"log_level": "warning", "timeout_graceful_shutdown": 3, **uvicorn_options}
    return ConsoleServer(uvicorn.Config(app, host=settings.host, port=settings.port, **options), app)


FRONTEND_ASSETS = ("app.js", "tip_worker.js", "style.css", "favicon.svg")
"""The page's files (frontend_assets/), served at /assets/NAME."""
DOCS_ASSET_DIR = Path(fastapi_offline.__file__).parent / "static"
DOCS_ASSETS = ("swagger-ui-bundle.js", "swagger-ui.css")
"""Swagger UI's script and style for /docs, from the fastapi-offline package, served at /assets/NAME too."""


def allowed_methods(routes: list[Any], scope: Scope) -> list[str]:
    """Every method some route takes at the request's path (a path with GET and POST has two routes), looking into
    included routers (newer FastAPI keeps them as routers, where older ones copied their routes)."""
    methods: set[str] = set()
    for route in routes:
        inner = getattr(route, "routes", None) or getattr(getattr(route, "original_router", None), "routes", None)
        if inner is not None:
            methods.update(allowed_methods(inner, scope))
        elif route.matches(scope)[0] != Match.NONE:
            methods.update(getattr(route, "methods", None) or ())
    return sorted(methods)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            console = await asyncio.to_thread(Console.start, settings)
        except (RobotError, StorageError) as exc:
            # A device that does not open, a full disk: `serve` ends with its message (startup_error).
            app.state.startup_error = exc
            raise
        app.state.console = console
        stop = threading.Event()
        joints = threading.Thread(target=console.stream_joints, args=(stop,), name="scene-joints", daemon=True)
        joints.start()
        try:
            yield
        finally:
            stop.set()
            joints.join(timeout=2.0)
            await asyncio.to_thread(console.close)

    app = FastAPI(
        title="Detect2Grasp console",
        description=(
            "Supervised harvesting of cherry tomatoes: scan, pick a berry, approve its plan, watch the tip camera, "
            "tag failures. Send the token as `Authorization: Bearer TOKEN` (or `?token=` once; a cookie keeps it)."
        ),
        lifespan=lifespan,
        generate_unique_id_function=lambda route: route.name,  # operationIds a generated client can use: get_trials
        docs_url=None,  # FastAPI's own pages load their scripts from a CDN: served from here instead (below)
        redoc_url=None,  # ReDoc's script fetches its logo from the internet even when served here: /docs only
    )

    app.add_middleware(TokenGate)
    # Compressed JSON, CSV and the page's files for a tunnel's slow wifi (the page reads a hundred trials after each
    # trial). Not the live MJPEG view, which starlette before 1.5 cannot be told to leave alone: there, none.
    if "exclude_content_types" in inspect.signature(GZipMiddleware).parameters:
        app.add_middleware(GZipMiddleware, minimum_size=1000, exclude_content_types=GZIP_EXCLUDED)

    async def ws_authorized(ws: WebSocket) -> bool:
        console: Console = ws.app.state.console
        token, _ = auth.presented_token(ws)
        if auth.valid(token, console.token):
            return True
        await ws.send_denial_response(PlainTextResponse("missing or wrong access token", status_code=401))
        return False

    @app.exception_handler(NotFoundError)
    async def not_found(_: Request, exc: NotFoundError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=404)

    @app.exception_handler(ConflictError)
    async def conflict(_: Request, exc: ConflictError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(RobotError)
    async def robot_failed(request: Request, exc: RobotError) -> JSONResponse:
        # The simulator's process exited, a device stopped answering: the operator needs the words, not a 500.
        return JSONResponse({"detail": request.app.state.console.service.robot_failed(exc)}, status_code=503)

    @app.exception_handler(StorageError)
    async def store_failed(_: Request, exc: StorageError) -> JSONResponse:
        # The data directory's disk full (or read-only): what was asked is not kept, and nothing before it is lost.
        return JSONResponse({"detail": f"{exc}; free space on its disk (or make it writable)"}, status_code=507)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 405:  # starlette names the methods of the first route on the path only
            exc.headers = {
                **(exc.headers or {}),
                "Allow": ", ".join(allowed_methods(request.app.routes, request.scope)),
            }
        return await http_exception_handler(request, exc)

    @app.exception_handler(InvalidInput)
    async def invalid(_: Request, exc: InvalidInput) -> JSONResponse:
        # The shape of FastAPI's own 422s (a list of {loc, msg, type}), so that a client reads every 422 one way.
        error = {"loc": ["body", exc.field], "msg": str(exc), "type": "value_error"}
        return JSONResponse({"detail": [error]}, status_code=422)

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(frontend_file("index.html"))

    @app.get("/assets/{name}", include_in_schema=False)
    def asset(name: str) -> FileResponse:
        if name in FRONTEND_ASSETS:
            return FileResponse(frontend_file(name))
        if name in DOCS_ASSETS:
            return FileResponse(DOCS_ASSET_DIR / name)
        raise NotFoundError(f"no asset {name!r}")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url="/openapi.json", title=f"{app.title}: API", swagger_js_url="/assets/swagger-ui-bundle.js",
            swagger_css_url="/assets/swagger-ui.css", swagger_favicon_url="/assets/favicon.svg",
        )  # fmt: skip

    @app.get("/viser/", include_in_schema=False)
    def viser_client() -> FileResponse:
        return FileResponse(VISER_CLIENT)

    @app.websocket("/viser/ws")
    async def viser_relay(ws: WebSocket) -> None:
        if not await ws_authorized(ws):
            return
        console: Console = ws.app.state.console
        await relay(ws, f"ws://127.0.0.1:{console.viser_server.get_port()}")

    @app.websocket("/api/events")
    async def events(ws: WebSocket) -> None:
        if not await ws_authorized(ws):
            return
        await events_socket(ws, ws.app.state.console.service)

    @app.get("/api/health")
    def health() -> dict[str, str]:
        return {"status": "ok"}

    app.include_router(router)
    return app
