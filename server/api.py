"""The REST API: thin routes over the service layer (server/service.py). Documented at /docs."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse, Response, StreamingResponse
from pydantic import BaseModel, Field, StrictBool

from robot.outcomes import CAUSES
from server.service import REPLAN_OFFSET_M, ConsoleService, NotFoundError
from server.tip import placeholder_jpeg


class Problem(BaseModel):
    """A refusal or a failure, in words for the operator (422s instead carry FastAPI's list of field errors)."""

    detail: str = Field(description="What went wrong, and what to do about it where there is something to do.")


PROBLEM_WHEN = {
    400: "The body could not be read as JSON text (a body that is text but not JSON is a 422).",
    401: "No access token, or a wrong one: send `Authorization: Bearer TOKEN`.",
    404: "No such berry, plan, trial, run or kept frame, or no ripe berry left to plan: the detail says which.",
    409: "Not now: the robot is busy, or the plan or the pipeline is not in a state that allows it; the detail says "
    "why and what to do first.",
    503: "The robot behind the console failed (the simulator's process gone, a device not answering): GET /api/state "
    "carries it as `robot_error` until an action goes through again.",
    507: "The data directory's disk takes no writes (full or read-only): what was asked is not kept, and nothing "
    "recorded before is lost.",
}


def problems(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The refusals and failures a route may answer, for its OpenAPI entry: each a ``Problem``."""
    return {code: {"model": Problem, "description": PROBLEM_WHEN[code]} for code in codes}


def links(status: int, description: str, **to: dict[str, Any]) -> dict[int | str, dict[str, Any]]:
    """OpenAPI links from a route's answer to the operations that take what it gives (``to``: operationId ->
    parameters or a request body, as runtime expressions): a generated client, or schemathesis' stateful phase,
    learns that a plan's id goes to approve_plan, a trial's to get_trial."""
    return {status: {"description": description, "links": {op: {"operationId": op, **how} for op, how in to.items()}}}


def plan_links(status: int, plan_id: str) -> dict[int | str, dict[str, Any]]:
    """Links from an answer holding a plan (``plan_id``: the expression of its id)."""
    ops = ("get_plan", "approve_plan", "reject_plan", "replan_plan")
    return links(status, "The plan.", **{op: {"parameters": {"plan_id": plan_id}} for op in ops})


def trial_links(status: int, trial_id: str) -> dict[int | str, dict[str, Any]]:
    """Links from an answer naming a trial (``trial_id``: the expression of its id)."""
    ops = ("get_trial", "put_trial_failure", "get_keyframes")
    return links(status, "The trial.", **{op: {"parameters": {"trial_id": trial_id}} for op in ops})


# Every route here needs the token (the health check is the app's own).
router = APIRouter(prefix="/api", responses=problems(401))


class TargetIn(BaseModel):
    berry_id: str = Field(description="A berry id from GET /api/berries, e.g. 'b3'.")


NOTE_MAX_CHARS = 2000
"""A tag's note is a sentence or a few: longer is refused (422), since every trial listing carries its notes."""


class FailureIn(BaseModel):
    cause: str | None = Field(
        description=f"One of: {', '.join(CAUSES)}; or null: the trial did not fail. The operator's verdict decides "
        "the trial's outcome and the summary, even against the robot's own judgement, which is kept.",
        json_schema_extra={"enum": [*CAUSES, None]},  # the service checks it (422 naming the causes)
    )
    note: str = Field("", max_length=NOTE_MAX_CHARS, description="Free text: what the operator saw.")


class ReplanIn(BaseModel):
    offset_m: float | None = Field(
        None, ge=REPLAN_OFFSET_M[0], le=REPLAN_OFFSET_M[1], description="Initial tip distance from the berry (m)."
    )


class CalibrationIn(BaseModel):
    keep_plants: StrictBool = Field(  # true or false only: 0 or "no" is refused, not read as false
        False,
        description="Simulator only: calibrate in front of the row as it stands, the arm kept off the leaves and "
        "fruit the camera sees (it may refuse many poses), instead of taking the plants away while it runs. The real "
        "robot calibrates wherever it stands.",
    )


class NextIn(BaseModel):
    passing_over: str | None = Field(
        description="The plan the caller sees awaiting approval, which Next passes over; null when it sees none. "
        "Given, Next answers 409 instead when another plan waits (someone else planned it meanwhile), so that two "
        "operators pressing Next at once do not pass over a plan one of them has not seen. Without a body, Next "
        "passes over whatever plan waits."
    )


class FocusIn(BaseModel):
    berry_id: str


def service(request: Request) -> ConsoleService:
    svc: ConsoleService = request.app.state.console.service
    return svc


@router.get(
    "/state",
    summary="Pipeline state, joints, current plan and trial; busy: whether the arm is working (wait for false "
    "before the next action)",
)
async def get_state(request: Request) -> dict[str, Any]:
    # On the event loop: state() only reads (no lock, no I/O), and pollers call it most.
    return service(request).state()


@router.post(
    "/scan",
    summary="Sweep the base camera; answers when the scan is done, with the berries",
    description="`berries`: every berry known (this scan's merged with earlier ones). `views` of `views_total`: the "
    "views looked at; `stopped`: true when a stop cut the sweep short (the berries of the views it saw are kept).",
    responses=problems(409, 503),
)
def post_scan(request: Request) -> dict[str, Any]:
    svc = service(request)
    berries = svc.scan()
    return {"berries": berries, **svc.last_scan}


@router.get(
    "/berries",
    summary="Berries found so far: id, position in the base frame, confidence, state",
    responses=links(
        200,
        "The berries.",
        post_target={"requestBody": {"berry_id": "$response.body#/0/id"}},
        post_view_focus={"requestBody": {"berry_id": "$response.body#/0/id"}},
    ),
)
def get_berries(request: Request) -> list[dict[str, Any]]:
    return service(request).berries()


@router.post(
    "/targets",
    status_code=201,
    summary="Select a target berry: plans its approach",
    responses=plan_links(201, "$response.body#/id") | problems(400, 404, 409, 503),
)
def post_target(body: TargetIn, request: Request) -> dict[str, Any]:
    return service(request).select_target(body.berry_id)


@router.post(
    "/targets/next",
    status_code=201,
    summary="Plan the next ripe berry, nearest the robot first",
    description="Skips berries tried already (reached or failed) and those passed over since the last scan (their "
    "plan unreachable, or rejected); a plan awaiting approval is rejected and passed over. Answers `plan` (as "
    "`POST /api/targets` does) and `passed_over` (`berry_id`, `plan_id`, `why`); 404 with the counts when no ripe "
    "berry is left to plan. With `passing_over`, 409 when a plan other than that one waits.",
    responses=plan_links(201, "$response.body#/plan/id") | problems(400, 404, 409, 503),
)
def post_next_target(request: Request, body: NextIn | None = None) -> dict[str, Any]:
    if body is None:
        return service(request).select_next()
    return service(request).select_next(passing_over=body.passing_over)


@router.get(
    "/plans/{plan_id}", summary="One plan: plane polygon, approach line, tip pose, joints", responses=problems(404)
)
def get_plan(plan_id: str, request: Request) -> dict[str, Any]:
    return service(request).plan(plan_id)


@router.post(
    "/plans/{plan_id}/approve",
    status_code=202,
    summary="Execute a proposed plan as a new trial",
    responses=trial_links(202, "$response.body#/trial_id") | problems(404, 409, 503, 507),
)
def approve_plan(plan_id: str, request: Request) -> dict[str, Any]:
    return {"trial_id": service(request).approve(plan_id)}


@router.post(
    "/plans/{plan_id}/reject", summary="Reject a proposed plan (back to choosing a berry)", responses=problems(404, 409)
)
def reject_plan(plan_id: str, request: Request) -> dict[str, Any]:
    return service(request).reject(plan_id)


@router.post(
    "/plans/{plan_id}/replan",
    status_code=201,
    summary="Plan the same berry again",
    responses=plan_links(201, "$response.body#/id") | problems(400, 404, 409, 503),
)
def replan_plan(plan_id: str, body: ReplanIn, request: Request) -> dict[str, Any]:
    return service(request).replan(plan_id, body.offset_m)


@router.post("/stop", summary="Halt the arm now, from any state", responses=problems(503))
def post_stop(request: Request) -> dict[str, Any]:
    return service(request).stop()


@router.post(
    "/retreat",
    status_code=202,
    summary="After a trial: back out of the plant, then to the scan pose (after a stopped calibration: to its start)",
    responses=problems(409, 503),
)
def post_retreat(request: Request) -> dict[str, Any]:
    return service(request).retreat()


@router.get(
    "/calibration/base-camera",
    summary="The base camera's calibration: the one applied, the last run's progress or outcome, the instructions",
)
def get_calibration(request: Request) -> dict[str, Any]:
    return service(request).calibration()


@router.post(
    "/calibration/base-camera",
    status_code=202,
    summary="Calibrate the base camera with a red ball between the fingers (answers at once; poll GET or the events)",
    description=(
        "On the real robot, put a red ball of about 25 mm (or a ripe cherry tomato) between the open fingers first, "
        "and face the robot to open space: the arm's paths are kept clear of the robot and of what the base camera "
        "sees, not of what it cannot. The simulator places the ball itself and takes the plants away while the "
        "calibration runs (unless keep_plants). The camera first looks at the scan's views with the arm still "
        "(views_looked of views_total); the arm then holds the ball at up to 30 poses across them (poses_done of "
        "poses_total; targets: where each was, base frame, and what became of it) and comes back the way it "
        "went; on success every later base frame carries the corrected pose, the file is written to the data "
        "folder (a restart on the same robot applies it again), and the berries found so far are forgotten: scan "
        "again. POST /api/stop halts it where the arm is; POST /api/retreat then brings it back."
    ),
    responses=problems(400, 409, 503),
)
def post_calibration(request: Request, body: CalibrationIn | None = None) -> dict[str, Any]:
    return service(request).calibrate_base_camera(keep_plants=body is not None and body.keep_plants)


@router.post(
    "/calibration/base-camera/undo",
    summary="Undo the last finished calibration: the pose and the data folder's file as they were before it",
    description=(
        "The undone file is kept as base_camera.undone.json. The berries found so far are forgotten: scan again. "
        "409 when there is nothing to undo (no run has finished since the console started, or it was undone), when "
        "the data folder's calibration files changed since the run (nothing is moved then), or while the robot is busy."
    ),
    responses=problems(409, 503),
)
def post_calibration_undo(request: Request) -> dict[str, Any]:
    return service(request).undo_calibration()


SQLITE_MAX_INT = 2**63 - 1
"""The largest id SQLite stores: a larger one in a path or query is refused (422), not passed down to overflow."""
TrialId = Annotated[int, Path(ge=1, le=SQLITE_MAX_INT)]
RowIdQuery = Query(ge=1, le=SQLITE_MAX_INT)


@router.get(
    "/trials",
    summary="Trials, newest last: every one, or a page of them",
    description="Without parameters every trial. `limit`: only the newest N (of those under `before`, a trial id, "
    "to page back through older ones). `review=true`: only the failures to review (failed or aborted by the robot's "
    "judgement, with no operator's verdict yet). `run`: one console run's only (`GET /api/runs`). The header "
    "`X-Total-Count` gives how many there are in all (of every trial, or of those `review` and `run` pick), however "
    "many `limit` and `before` leave.",
    responses=problems(404),
)
def get_trials(
    request: Request,
    response: Response,
    limit: Annotated[int | None, Query(ge=1, le=100_000)] = None,
    before: Annotated[int | None, RowIdQuery] = None,
    review: bool = False,
    run: Annotated[int | None, RowIdQuery] = None,
) -> list[dict[str, Any]]:
    svc = service(request)
    found = svc.trials(limit=limit, before=before, to_review=review, run_id=run)
    response.headers["X-Total-Count"] = str(svc.count_trials(run_id=run, to_review=review))
    return found


@router.get(
    "/trials.csv",
    summary="Every trial as CSV",
    description="`run`: one console run's trials only (`GET /api/runs`).",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}, "description": "One row per trial, with a header row."}}
    | problems(404),
)
def get_trials_csv(request: Request, run: Annotated[int | None, RowIdQuery] = None) -> Response:
    return Response(service(request).trials_csv(run), media_type="text/csv")


@router.get("/trials/{trial_id}", summary="One trial with its failure tag and tag history", responses=problems(404))
def get_trial(trial_id: TrialId, request: Request) -> dict[str, Any]:
    return service(request).trial(trial_id)


@router.put(
    "/trials/{trial_id}/failure",
    summary="Tag why a finished trial failed, or that it did not (the automatic cause is kept)",
    responses=problems(400, 404, 409, 507),
)
def put_trial_failure(trial_id: TrialId, body: FailureIn, request: Request) -> dict[str, Any]:
    return service(request).tag_failure(trial_id, body.cause, body.note)


@router.get(
    "/trials/{trial_id}/keyframes",
    summary="A trial's kept tip-camera frames, with the servo's boxes",
    responses=problems(404),
)
def get_keyframes(trial_id: TrialId, request: Request) -> list[dict[str, Any]]:
    return service(request).keyframes(trial_id)


@router.get(
    "/trials/{trial_id}/keyframes/{idx}.jpg",
    summary="One kept tip-camera frame as JPEG, with the servo's boxes drawn (boxes=false: the image as stored)",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}, "description": "The frame."}} | problems(404),
)
def get_keyframe(
    trial_id: TrialId, idx: Annotated[int, Path(ge=0, le=SQLITE_MAX_INT)], request: Request, boxes: bool = True
) -> Response:
    jpeg = service(request).keyframe_jpeg(trial_id, idx, boxes)
    # A kept frame never changes, but a console started on another data directory reuses trial ids: keep it short.
    return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=60"})


@router.get("/causes", summary="The failure taxonomy a tag may use")
def get_causes() -> list[str]:
    return list(CAUSES)


@router.get(
    "/summary",
    summary="Table I of the paper for the trials in the store, with failure causes",
    description="`run`: of one console run's trials only (`GET /api/runs`; 404 for a run the store does not hold).",
    responses=problems(404),
)
def get_summary(request: Request, run: Annotated[int | None, RowIdQuery] = None) -> dict[str, Any]:
    return service(request).summary(run)


@router.get(
    "/runs",
    summary="Every console start, oldest first: id, start time, backend, scene, seed, the detector's weights file, "
    "trials; the last is this console's (`run_id` in GET /api/state)",
)
def get_runs(request: Request) -> list[dict[str, Any]]:
    return service(request).runs()


@router.post("/view/focus", summary="Point the 3D view at a berry", responses=problems(400, 404))
def post_view_focus(body: FocusIn, request: Request) -> dict[str, str]:
    svc = service(request)
    berry = next((b for b in svc.berries() if b["id"] == body.berry_id), None)
    if berry is None:
        raise NotFoundError(f"no berry {body.berry_id!r}")
    request.app.state.console.scene.focus(berry["p_base_m"])
    return {"focused": body.berry_id}


@router.post("/view/overview", summary="Put the 3D view back to the overview of robot and row")
def post_view_overview(request: Request) -> dict[str, str]:
    request.app.state.console.scene.overview()
    return {"view": "overview"}


TIP_WAIT_S = 2.0
"""How long GET /api/tip.jpg?after=N waits for a frame newer than N before it answers 204."""


@router.get(
    "/tip.jpg",
    summary="The newest tip-camera frame with its detections; with ?after=N, the next one after frame N",
    response_class=Response,
    responses={
        200: {"content": {"image/jpeg": {}}, "description": "The frame; its number is in X-Frame-Index."},
        204: {"description": f"No frame newer than N came within {TIP_WAIT_S:.0f} s (the camera sends nothing)."},
        503: {"model": Problem, "description": "No tip-camera frame yet, or the console is shutting down."},
    },
)
def get_tip_jpeg(
    request: Request,
    after: Annotated[
        int | None,
        Query(
            ge=-1,
            description="The number (X-Frame-Index) of the last frame the caller has: wait for a newer one. A page "
            "that pulls frames this way, one at a time, sees the camera as it is now however slow its link, where "
            "an MJPEG stream falls behind by what the network buffers (seconds on a slow wifi). A number from "
            "before a restart of the console gives the newest frame.",
        ),
    ] = None,
) -> Response:
    svc = service(request)
    request.app.state.console.session.pulled()  # the idle tip view renders while someone pulls it
    since = -1 if after is None or after > svc.tip.index else after
    index, jpeg = svc.tip.wait_newer(since, timeout_s=TIP_WAIT_S)
    if not jpeg:  # nothing from the tip camera yet: say so rather than answer an empty image
        return JSONResponse({"detail": "no tip-camera frame yet (it comes while a page watches, and in trials)"}, 503)
    if svc.tip.closed:  # it would answer at once, again and again, until the server is gone
        return JSONResponse({"detail": "the console is shutting down"}, 503)
    headers = {"Cache-Control": "no-store", "X-Frame-Index": str(index)}
    if index <= since:
        return Response(status_code=204, headers=headers)
    return Response(jpeg, media_type="image/jpeg", headers=headers)


@router.get(
    "/tip.mjpg",
    summary="The tip camera as a live MJPEG stream (for an <img>, or a video player)",
    response_class=StreamingResponse,
    responses={200: {"content": {"multipart/x-mixed-replace": {}}, "description": "A JPEG part per new frame."}},
)
def get_tip_stream(request: Request) -> StreamingResponse:
    """Every new frame, pushed. Over a slow link it falls behind by what the network buffers between the console and
    the viewer (at 150 kB/s, 6 s behind after 8 s in bench/console.py, 20 s after 30 s); the page pulls frames one
    at a time from GET /api/tip.jpg?after=N instead."""
    svc = service(request)
    session = request.app.state.console.session

    def frames() -> Iterator[bytes]:
        session.watchers += 1
        try:
            index, waiting = -1, False
            while not svc.tip.closed:  # closed at shutdown (server.app.ConsoleServer): the response then ends
                new, jpeg = svc.tip.wait_newer(index, timeout_s=1.0)
                if not jpeg and not waiting:  # none yet after a second: a picture that says so, until one comes
                    new, jpeg, waiting = index, placeholder_jpeg(), True
                elif new == index or not jpeg:
                    continue
                index = new
                yield b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpeg) + jpeg + b"\r\n"
        finally:
            session.watchers -= 1

    return StreamingResponse(frames(), media_type="multipart/x-mixed-replace; boundary=frame")


async def events_socket(ws: WebSocket, svc: ConsoleService) -> None:
    """Events out until the client leaves or the server shuts down. A second task listens for the close, so the
    handler ends at once then rather than at its next send (or, at shutdown, when the server cancels it)."""
    await ws.accept()
    q = svc.subscribe_async(asyncio.get_running_loop())

    async def send_events() -> None:
        await ws.send_json({"kind": "hello", "time_s": 0.0, "data": svc.state()})
        while True:
            await ws.send_json(await q.get())

    async def until_closed() -> None:
        while (await ws.receive())["type"] != "websocket.disconnect":
            pass  # clients have nothing to say on this socket

    tasks = [asyncio.create_task(send_events()), asyncio.create_task(until_closed())]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            error = task.exception()
            if error is not None and not isinstance(error, (WebSocketDisconnect, RuntimeError)):
                raise error
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)  # let the cancelled one finish before we go
        svc.unsubscribe_async(q)
