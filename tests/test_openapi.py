"""The app against its own OpenAPI schema: schemathesis generates requests from it (bounded and
seeded); no answer may be a 5xx, and every answer must conform to the schema.

Schemathesis is driven through Hypothesis (`APIOperation.as_strategy`), not through its pytest
plugin: the plugin's lazy fixtures reach into pytest's private `Node._nodeid`, which pytest 9.2
removed (`AttributeError: 'Function' object has no attribute '_nodeid'`). This way the test depends
only on the two libraries' public APIs."""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, note, settings
from schemathesis import checks
from server_process import ServerProcess

CHECKS = [
    checks.not_a_server_error,
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_schema_conformance,
    checks.response_headers_conformance,
    checks.allow_header_conformance,
]
EXAMPLES_PER_OPERATION = 30


@pytest.fixture(scope="module")
def server_url(tmp_path_factory):
    server = ServerProcess(tmp_path_factory.mktemp("openapi") / "tcsm.db")
    # A map with labels and a few voxels, so that generated queries also reach real answers.
    with httpx.Client(base_url=server.url, timeout=30) as http:
        assert http.post("/v1/maps", json={"id": "home", "voxel_size_m": 0.1}).status_code == 201
        http.post("/v1/maps/home/labels", json={"names": ["chair", "wall"]})
    yield server.url
    server.stop()


def test_no_5xx_and_answers_conform_to_the_schema(server_url):
    schema = schemathesis.openapi.from_url(f"{server_url}/openapi.json")
    operations = [
        result.ok() for result in schema.exclude(path_regex="/events$").get_all_operations()
    ]
    # Every documented route but the event stream (tested in test_dashboard) is exercised.
    assert len(operations) >= 20, [operation.label for operation in operations]
    for operation in operations:
        # Not positive_data_acceptance: a schema-valid request can still be refused for what the
        # schema cannot say (a box whose minimum exceeds its maximum, an unknown label), with a 4xx.
        @given(case=operation.as_strategy())
        @settings(
            max_examples=EXAMPLES_PER_OPERATION,
            derandomize=True,
            deadline=None,
            database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
        )
        def conforms(case):
            note(f"operation: {case.operation.label}")
            case.call_and_validate(checks=CHECKS)

        conforms()


def test_the_description_types_the_observation_body_names_the_bearer_scheme_and_msgpack_answers(
    server_url,
):
    import store_child

    from tcsm.schemas import api
    from tcsm.schemas.codec import dumps_json
    from tcsm.schemas.voxels import VoxelObservation

    described = httpx.get(f"{server_url}/openapi.json").json()
    body = described["paths"]["/v1/maps/{map_id}/observations"]["post"]["requestBody"]["content"]
    for media in ("application/json", "application/msgpack"):
        assert [r["$ref"] for r in body[media]["schema"]["oneOf"]] == [
            "#/components/schemas/FrameObservation",
            "#/components/schemas/VoxelsObservation",
        ]
    schemas = described["components"]["schemas"]
    assert {
        "depth",
        "labels",
        "confidences",
        "intrinsics",
        "T_W_S",
        "agent_id",
        "agent_seq",
    } <= set(schemas["FrameObservation"]["required"])
    assert described["components"]["securitySchemes"]["bearer"] == {
        "type": "http",
        "scheme": "bearer",
        "description": described["components"]["securitySchemes"]["bearer"]["description"],
    }
    assert {"bearer": []} in described["security"] and {} in described["security"]
    voxels_answer = described["paths"]["/v1/maps/{map_id}/voxels"]["get"]["responses"]["200"][
        "content"
    ]
    assert {"application/json", "application/msgpack"} <= set(voxels_answer)
    # The models are the wire: a real frame and a real voxel observation, as JSON, validate.
    frame = store_child.stream_frame(0)
    api.FrameObservation.model_validate_json(dumps_json(frame.to_wire(binary=False)))
    voxels = VoxelObservation.from_frame(frame, voxel_size_m=0.1)
    api.VoxelsObservation.model_validate_json(dumps_json(voxels.to_wire(binary=False)))
    # And the server takes what the description says: the JSON frame is ingested.
    with httpx.Client(base_url=server_url, timeout=30) as http:
        assert http.post("/v1/maps", json={"id": "typed", "voxel_size_m": 0.1}).status_code == 201
        http.post("/v1/maps/typed/labels", json={"names": store_child.NAMES})
        for observation in (frame, voxels):
            answer = http.post(
                "/v1/maps/typed/observations",
                content=dumps_json(observation.to_wire(binary=False)),
                headers={"content-type": "application/json"},
            )
            assert answer.status_code == 200, answer.text
