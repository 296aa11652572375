"""schemathesis against the live server's OpenAPI schema (read-only routes, bounded, derandomised examples)."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from service_helpers import Server


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A fresh server."""
    srv = Server(tmp_path_factory.mktemp("schema") / "data", "--workers", "1").start()
    yield srv
    srv.stop()


def test_openapi_conformance(live):
    """Every route answers within its documented statuses and schemas, never with a 5xx.

    Event streams are left out (they follow until the client leaves). Schema-valid requests may still be a 400
    (a path that does not exist, a frame without a plate), so the positive-data check is off.
    """
    schema = schemathesis.openapi.from_url(f"{live.url}/openapi.json")
    schema = schema.exclude(path_regex=r"events")
    ops = [r.ok() for r in schema.get_all_operations()]
    assert len(ops) >= 8
    for op in ops:

        @given(case=op.as_strategy())
        @settings(max_examples=6, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        def check(case: schemathesis.Case) -> None:
            case.call_and_validate(timeout=10, excluded_checks=[positive_data_acceptance])

        check()
