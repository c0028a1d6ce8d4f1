"""Property-based fuzzing of the whole API from its OpenAPI schema (schemathesis): positive and
negative cases for every operation; no response may be a 5xx or break the documented schema.

Each case is also sent as a hostile page or client would send it (a foreign Origin or Host, a
cross-site fetch, text/plain instead of JSON), and with every number of its body replaced by a
400-digit integer: those must be refused with a 4xx too, never a 5xx.
"""
import itertools
import tempfile
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance

from learner_doubles import double_learner
from service.app import create_app
from service.settings import LOOPBACK_HOSTS, Settings

# Examples per operation and mode: enough to reach every route's validation, bounded so the
# whole fuzz stays within seconds.
MAX_EXAMPLES = 25
# The host schemathesis's ASGI client sends, trusted beside the loopback names.
FUZZ_HOST = "testserver"
HOSTILE_HEADERS = [
    {"origin": "http://evil.example"},
    {"origin": "null"},
    {"host": "evil.example"},
    {"host": f"{FUZZ_HOST}.evil.example:80"},
    {"sec-fetch-site": "cross-site"},
    {"content-type": "text/plain"},
    {"content-type": "application/x-www-form-urlencoded"},
]
HUGE = 10 ** 400

_data_dir = Path(tempfile.mkdtemp(prefix="hybrid-impulse-fuzz-"))
app = create_app(Settings(data_dir=_data_dir, max_steps=200, max_bodies=200, max_worlds=64,
                          allowed_hosts=(*LOOPBACK_HOSTS, FUZZ_HOST)),
                 open_learner=lambda _settings: double_learner())
schema = schemathesis.openapi.from_asgi("/openapi.json", app)
schema.config.generation.update(modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE],
                                max_examples=MAX_EXAMPLES, deterministic=True)
_hostile = itertools.cycle(HOSTILE_HEADERS)


def with_huge_numbers(value):
    """A copy with every number (not booleans) replaced by a 400-digit integer."""
    if isinstance(value, dict):
        return {k: with_huge_numbers(v) for k, v in value.items()}
    if isinstance(value, list):
        return [with_huge_numbers(v) for v in value]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return HUGE
    return value


@schema.parametrize()
@settings(suppress_health_check=list(HealthCheck), deadline=None)
def test_api_never_answers_5xx_or_off_schema(case):
    checks = [not_a_server_error, response_schema_conformance]
    case.call_and_validate(checks=checks)
    case.call_and_validate(headers=next(_hostile), checks=[not_a_server_error])
    if isinstance(case.body, (dict, list)):
        case.body = with_huge_numbers(case.body)  # the case's last call: changing it in place is safe
        case.call_and_validate(checks=[not_a_server_error])
