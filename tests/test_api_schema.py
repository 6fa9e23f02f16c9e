"""The API answers as its OpenAPI schema says, under requests schemathesis generates from that schema."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from server.app import create_app
from server.settings import Settings

TOKEN = "schema-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

# The schema alone: building the app starts nothing (the console starts with the client below).
schema = schemathesis.openapi.from_dict(create_app(Settings(token=TOKEN)).openapi())


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    data = tmp_path_factory.mktemp("data")
    with TestClient(create_app(Settings(seed=3, realtime=False, data_dir=data, token=TOKEN))) as c:
        assert c.post("/api/scan", headers=AUTH).status_code == 200  # berries to plan, so that plans and trials exist
        yield c


@schema.exclude(path="/api/tip.mjpg").parametrize()
@settings(max_examples=12, derandomize=True, deadline=None, suppress_health_check=list(HealthCheck))
def test_the_api_answers_as_its_schema_says(case: schemathesis.Case, client: TestClient) -> None:
    kwargs = case.as_transport_kwargs(base_url="http://testserver")
    kwargs["headers"] = {**(kwargs.get("headers") or {}), **AUTH}
    assert not kwargs.pop("cookies", None)  # the API takes none (the page's token cookie aside)
    if isinstance(kwargs.get("data"), (bytes, str)):  # a raw body, which httpx takes as content
        kwargs["content"] = kwargs.pop("data")
    response = client.request(**kwargs)
    # A 503 is the console's documented answer while the robot has failed or no tip frame came yet: the status code
    # check still refuses any status the schema does not list, a 500 included.
    case.validate_response(response, excluded_checks=[not_a_server_error])
    if case.path == "/api/calibration/base-camera" and response.status_code == 202:
        # A calibration started: stop it, rather than let it run on under the later requests (it costs a core).
        assert client.post("/api/stop", headers=AUTH).status_code == 200


def _follow(expression: str, body: Any) -> Any:
    """The value an OpenAPI runtime expression ``$response.body#/a/0/b`` picks from a response's body."""
    prefix = "$response.body#"
    assert expression.startswith(prefix), expression
    for part in filter(None, expression[len(prefix) :].split("/")):
        body = body[int(part)] if isinstance(body, list) else body[part]
    return body


def test_the_schemas_links_lead_from_a_berry_to_its_plan_and_its_trial(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    """The links a generated client follows: the berries' list to planning one, the plan's answer to approving it,
    the approval's answer to its trial. Each is followed here as the schema states it, on a fresh console."""
    paths = schema.raw_schema["paths"]

    def link(path: str, method: str, status: int, operation: str) -> dict[str, Any]:
        found: dict[str, Any] = paths[path][method]["responses"][str(status)]["links"][operation]
        assert found["operationId"] == operation
        return found

    data = tmp_path_factory.mktemp("links")
    with TestClient(create_app(Settings(seed=3, realtime=False, data_dir=data, token=TOKEN))) as c:
        assert c.post("/api/scan", headers=AUTH).status_code == 200
        berries = c.get("/api/berries", headers=AUTH).json()
        ripe = next(i for i, b in enumerate(berries) if b["ripe"])
        body = link("/api/berries", "get", 200, "post_target")["requestBody"]
        body = {k: _follow(v.replace("#/0/", f"#/{ripe}/"), berries) for k, v in body.items()}
        planned = c.post("/api/targets", json=body, headers=AUTH)
        assert planned.status_code == 201, planned.text
        plan_id = _follow(link("/api/targets", "post", 201, "get_plan")["parameters"]["plan_id"], planned.json())
        assert c.get(f"/api/plans/{plan_id}", headers=AUTH).json()["berry_id"] == berries[ripe]["id"]
        nxt = c.post("/api/targets/next", headers=AUTH)  # a proposed plan (it passes over the one above)
        assert nxt.status_code == 201, nxt.text
        plan_id = _follow(link("/api/targets/next", "post", 201, "approve_plan")["parameters"]["plan_id"], nxt.json())
        approved = c.post(f"/api/plans/{plan_id}/approve", headers=AUTH)
        assert approved.status_code == 202, approved.text
        expression = link("/api/plans/{plan_id}/approve", "post", 202, "get_trial")["parameters"]["trial_id"]
        trial = c.get(f"/api/trials/{_follow(expression, approved.json())}", headers=AUTH)
        assert trial.status_code == 200 and trial.json()["plan_id"] == plan_id
