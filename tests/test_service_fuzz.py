"""Property-based fuzzing of the whole API from its OpenAPI schema (schemathesis): positive and
negative cases for every operation; no response may be a 5xx or break the documented schema."""
import tempfile
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance

from learner_doubles import double_learner
from service.app import create_app
from service.settings import Settings

# Examples per operation and mode: enough to reach every route's validation, bounded so the
# whole fuzz stays within seconds.
MAX_EXAMPLES = 25

_data_dir = Path(tempfile.mkdtemp(prefix="hybrid-impulse-fuzz-"))
app = create_app(Settings(data_dir=_data_dir, max_steps=200, max_bodies=200, max_worlds=64),
                 open_learner=lambda _settings: double_learner())
schema = schemathesis.openapi.from_asgi("/openapi.json", app)
schema.config.generation.update(modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE],
                                max_examples=MAX_EXAMPLES, deterministic=True)


@schema.parametrize()
@settings(suppress_health_check=list(HealthCheck), deadline=None)
def test_api_never_answers_5xx_or_off_schema(case):
    case.call_and_validate(checks=[not_a_server_error, response_schema_conformance])
