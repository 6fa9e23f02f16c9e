"""The API answers as its OpenAPI schema says, under requests schemathesis generates from that schema."""

from __future__ import annotations

from collections.abc import Iterator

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
