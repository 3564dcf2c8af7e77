"""Property-based requests generated from the app's own OpenAPI spec: never a 500.

Runs schemathesis' strategies under hypothesis directly (one test, every operation), which
keeps clear of schemathesis' pytest plug-in and its ties to pytest internals.
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable


@pytest.mark.slow
def test_no_server_errors(make_service):
    # imported here, not at collection: schemathesis is slow to import and this test is in the slow tier
    import schemathesis
    from schemathesis import GenerationMode
    from schemathesis.checks import not_a_server_error

    from affcorrs.serve.app import LOOPBACK_HOSTS

    # schemathesis' ASGI client sends 'Host: testserver': that name is allowed here explicitly
    app, _ = make_service(allowed_hosts=(*LOOPBACK_HOSTS, "testserver"))
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    operations = [r.ok() for r in schema.get_all_operations()]
    labels = {op.label for op in operations}
    assert {"POST /v1/transfer", "POST /v1/supports", "DELETE /v1/supports/{name}", "GET /healthz"} <= labels
    statuses: dict[str, set[int]] = {}
    for op, mode in [(op, mode) for op in operations for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)]:

        @given(case=op.as_strategy(generation_mode=mode))
        @settings(
            max_examples=20, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck)
        )
        def run(case):  # run at once, below: the loop's op is the one meant
            response = case.call_and_validate(checks=[not_a_server_error])
            statuses.setdefault(op.label, set()).add(response.status_code)  # noqa: B023

        try:
            run()
        except Unsatisfiable:  # no negative case exists for operations with only string path parameters
            assert mode is GenerationMode.NEGATIVE and op.method.upper() in ("GET", "DELETE")
    assert all(s and max(s) < 500 for s in statuses.values()), statuses
    assert set(statuses) == labels
    assert 422 in statuses["POST /v1/transfer"] and 422 in statuses["POST /v1/supports"]  # negative cases ran
