"""Schemathesis against the live server's /openapi.json: generated requests (valid and not)
never give a 5xx, and every response matches its documented schema."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance

from server.api.app import ServerSettings
from server.runtime.host import HostSettings
from server.testing import free_port, serve_in_background

STREAMING = ("/api/v1/video.mjpeg",)
"""Endpoints that never end (the video): fuzzing them would wait forever."""


@pytest.fixture(scope="module")
def live_server(tmp_path_factory):
    settings = ServerSettings(
        port=free_port(),
        data_dir=tmp_path_factory.mktemp("fuzz"),
        engine=HostSettings(scenario="indoor", view3d=False),
    )
    with serve_in_background(settings) as (base, tokens, _):
        yield base, tokens


def test_no_server_errors_and_responses_match_their_schemas(live_server):
    base, tokens = live_server
    schema = schemathesis.openapi.from_url(f"{base}/openapi.json")
    headers = {"Authorization": f"Bearer {tokens['admin']}"}
    tested = []
    for result in schema.get_all_operations():
        operation = result.ok()
        if operation.path in (p.removeprefix("/api/v1") for p in STREAMING) or (
            operation.full_path in STREAMING
        ):
            continue

        @given(case=operation.as_strategy())
        @settings(
            max_examples=8,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            derandomize=True,
            database=None,
        )
        def check(case):
            case.call_and_validate(
                base_url=base,
                headers=headers,
                checks=[not_a_server_error, response_schema_conformance],
                timeout=10,
            )

        check()
        tested.append(f"{operation.method.upper()} {operation.full_path}")
    assert len(tested) >= 20, tested
