"""A bounded schemathesis run against edge-serve's own OpenAPI schema (in-process ASGI, no network)."""
from __future__ import annotations

import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from edgebc.serve.app import create_app

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


def test_no_server_error_and_responses_match_schema(toy_bundle, tmp_path):
    app = create_app(toy_bundle, token="tok", record_dir=tmp_path / "rec", max_body_bytes=200_000)
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    # Schema-valid and schema-violating requests, with and without the token, over every operation.
    cases = st.one_of(schema.as_strategy(GenerationMode.POSITIVE), schema.as_strategy(GenerationMode.NEGATIVE))
    seen = set()

    @given(case=cases, authed=st.booleans())
    @settings(max_examples=120, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True, database=None)
    def run(case, authed):
        response = case.call_and_validate(headers={"authorization": "Bearer tok"} if authed else None, checks=CHECKS)
        seen.add((case.operation.path, response.status_code))

    run()
    assert {p for p, _ in seen} >= {"/act", "/demonstrations", "/healthz", "/model", "/metrics"}
