"""The app against its own OpenAPI schema: schemathesis generates requests from it (bounded and
seeded); no answer may be a 5xx, and every answer must conform to the schema."""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis import checks
from server_process import ServerProcess


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory):
    server = ServerProcess(tmp_path_factory.mktemp("openapi") / "tcsm.db")
    # A map with labels and a few voxels, so that generated queries also reach real answers.
    with httpx.Client(base_url=server.url, timeout=30) as http:
        assert http.post("/v1/maps", json={"id": "home", "voxel_size_m": 0.1}).status_code == 201
        http.post("/v1/maps/home/labels", json={"names": ["chair", "wall"]})
    yield schemathesis.openapi.from_url(f"{server.url}/openapi.json")
    server.stop()


schema = schemathesis.pytest.from_fixture("api_schema")
CHECKS = [checks.not_a_server_error, checks.status_code_conformance, checks.content_type_conformance,
          checks.response_schema_conformance, checks.response_headers_conformance, checks.allow_header_conformance]


@schema.exclude(path_regex="/events$").parametrize()  # a stream: tested in test_dashboard
@settings(max_examples=30, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
def test_no_5xx_and_answers_conform_to_the_schema(case):
    # Not positive_data_acceptance: a schema-valid request can still be refused for what the schema
    # cannot say (a box whose minimum exceeds its maximum, an unknown label), with a 4xx.
    case.call_and_validate(checks=CHECKS)
