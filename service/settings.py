"""The service's settings in one place: defaults, overridden by environment variables, then by flags.

Every limit the service enforces lives here, so an operator can see and tune them together:

    HYBRID_IMPULSE_MAX_WORLDS=64 hybrid-impulse serve --max-steps 500
"""
import os
from dataclasses import dataclass, fields
from pathlib import Path

ENV_PREFIX = "HYBRID_IMPULSE_"


def default_data_dir():
    """$XDG_DATA_HOME/hybrid-impulse, else ~/.local/share/hybrid-impulse: per user, outside the checkout."""
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "hybrid-impulse"


@dataclass(frozen=True)
class Settings:
    host: str = "127.0.0.1"  # loopback unless the operator opens it up
    port: int = 8000
    data_dir: Path = None  # None: default_data_dir()
    max_worlds: int = 256
    max_bodies: int = 2000  # per world; pyramid_40 has 821
    max_steps: int = 10_000  # per step request
    max_body_bytes: int = 1_048_576  # request body; larger gets 413
    world_ttl_s: float = 3600.0  # a world nobody touched for this long is deleted
    step_workers: int = 8  # threads stepping worlds (the event loop never steps); more overlap the buffer's fsyncs
    torch_threads: int = 1  # intra-op threads for torch (and BLAS through OMP_NUM_THREADS)
    buffer_max_cases: int = 200_000
    learner_token: str = None  # when set, the learner's mutating routes need `Authorization: Bearer ...`

    def __post_init__(self):
        object.__setattr__(self, "data_dir", Path(self.data_dir) if self.data_dir else default_data_dir())
        for name in ("max_worlds", "max_bodies", "max_steps", "max_body_bytes", "step_workers",
                     "torch_threads", "buffer_max_cases"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be at least 1, got {getattr(self, name)}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port: must be within 0..65535, got {self.port}")
        if not self.world_ttl_s > 0:
            raise ValueError(f"world_ttl_s: must be positive, got {self.world_ttl_s}")
        if self.learner_token == "":
            object.__setattr__(self, "learner_token", None)

    @property
    def models_dir(self):
        return self.data_dir / "models"

    @property
    def buffer_path(self):
        return self.data_dir / "buffer.sqlite3"

    @classmethod
    def from_env(cls, environ=None, **overrides):
        """Defaults, then HYBRID_IMPULSE_<NAME> variables, then `overrides` that are not None."""
        environ = os.environ if environ is None else environ
        values = {}
        for f in fields(cls):
            raw = environ.get(ENV_PREFIX + f.name.upper())
            if raw is None or raw == "":
                continue
            values[f.name] = _parse(f.name, raw, f.type)
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)


def _parse(name, raw, kind):
    try:
        if kind is int:
            return int(raw)
        if kind is float:
            return float(raw)
    except ValueError:
        raise ValueError(f"{ENV_PREFIX}{name.upper()}: expected a number, got {raw!r}") from None
    return raw


def add_arguments(parser):
    """Flags for every setting; each defaults to None so the environment (or default) applies."""
    parser.add_argument("--host", help="address to listen on (default 127.0.0.1: loopback only)")
    parser.add_argument("--port", type=int, help="port (default 8000; 0 picks a free one)")
    parser.add_argument("--data-dir", type=Path, help=f"buffer and models live here (default {default_data_dir()})")
    parser.add_argument("--max-worlds", type=int, help="live worlds at most (default 256)")
    parser.add_argument("--max-bodies", type=int, help="bodies per world at most (default 2000)")
    parser.add_argument("--max-steps", type=int, help="steps per request at most (default 10000)")
    parser.add_argument("--max-body-bytes", type=int, help="request body size at most (default 1 MiB)")
    parser.add_argument("--world-ttl", dest="world_ttl_s", type=float,
                        help="seconds before an untouched world is deleted (default 3600)")
    parser.add_argument("--step-workers", type=int, help="threads that step worlds (default 8)")
    parser.add_argument("--torch-threads", type=int, help="torch and BLAS threads (default 1)")
    parser.add_argument("--buffer-max-cases", type=int, help="deferral buffer capacity (default 200000)")


def from_args(args, environ=None):
    names = {f.name for f in fields(Settings)} - {"learner_token"}  # the token only by environment
    return Settings.from_env(environ, **{n: getattr(args, n, None) for n in names})
