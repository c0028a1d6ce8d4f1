"""The service's settings in one place, so an operator can see and tune every limit together:
defaults, overridden by `HYBRID_IMPULSE_<NAME>` variables (pydantic-settings; empty values are
ignored), then by flags. A bad value is a ValueError naming the setting, its variable and its flag.

    HYBRID_IMPULSE_MAX_WORLDS=64 hybrid-impulse serve --max-steps 500
"""
import os
from pathlib import Path
from typing import Annotated

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, EnvSettingsSource, NoDecode, SettingsConfigDict

ENV_PREFIX = "HYBRID_IMPULSE_"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")

def default_data_dir():
    """$XDG_DATA_HOME/hybrid-impulse, else ~/.local/share/hybrid-impulse: per user, outside the checkout."""
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "hybrid-impulse"


def models_dir(data_dir):
    """Where the model registry of a data directory lives."""
    return Path(data_dir) / "models"


class _MappingEnv(EnvSettingsSource):
    """The environment source reading a given mapping instead of os.environ (tests, from_env)."""

    def __init__(self, settings_cls, environ):
        self._mapping = environ
        super().__init__(settings_cls)

    def _load_env_vars(self):
        # Names compare case-insensitively and empty values count as unset, as for os.environ.
        return {name.lower(): value for name, value in self._mapping.items() if value != ""}


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, env_ignore_empty=True, frozen=True, extra="forbid",
                                      validate_default=True)

    # Each field's description is its flag's help text.
    host: str = Field("127.0.0.1", description="address to listen on (default 127.0.0.1: loopback only)")
    port: int = Field(8000, ge=0, le=65535, description="port (default 8000; 0 picks a free one)")
    data_dir: Path = Field(default_factory=default_data_dir, description=(
        "buffer and models live here (default $XDG_DATA_HOME/hybrid-impulse)"))
    max_worlds: int = Field(256, ge=1, description="live worlds at most (default 256)")
    # pyramid_40 has 821 bodies and settles at about 1400 candidate pairs.
    max_bodies: int = Field(2000, ge=1, description="bodies per world at most (default 2000)")
    max_pairs: int = Field(10_000, ge=1, description=(
        "candidate body pairs (overlapping bounds) per world at most (default 10000)"))
    max_step_work: int = Field(500_000, ge=1, description=(  # bounds how long one step holds a worker
        "pairs x solver passes in one step of a world at most (default 500000)"))
    max_request_work: int = Field(50_000_000, ge=1, description=(
        "pair-passes one step request may spend before it stops, truncated (default 50000000)"))
    max_steps: int = Field(10_000, ge=1, description="steps per request at most (default 10000)")
    max_batch_items: int = Field(256, ge=1, le=4096, description=(  # a batch is one request: max_request_work in all
        "worlds one batch step request may name at most (default 256)"))
    max_body_bytes: int = Field(1_048_576, ge=1, description="request body size at most (default 1 MiB)")
    max_drain_bytes: int = Field(64 * 1_048_576, ge=0, description=(
        "an oversized body is read and dropped up to this size so the client sees its 413 (default 64 MiB)"))
    world_ttl_s: float = Field(3600.0, gt=0, description="seconds before an untouched world is deleted (default 3600)")
    step_workers: int = Field(2, ge=1, description="threads that step worlds (default 2)")  # a small run: the loop
    cheap_workers: int = Field(4, ge=1, description=(  # the routes that must never wait behind steps
        "threads for scene lookups, world creation, models and buffer (default 4)"))
    torch_threads: int = Field(1, ge=1, description="torch and BLAS threads (default 1)")  # and OMP_NUM_THREADS
    buffer_max_cases: int = Field(200_000, ge=1, description="deferral buffer capacity (default 200000)")
    buffer_cases_per_second: int = Field(64, ge=0, description=(  # the most informative first
        "deferred cases each hybrid world may add to the buffer per simulated second (default 64; 0: none)"))
    max_jobs: int = Field(100, ge=1, description="finished training jobs kept in memory (default 100)")
    max_rejected_models: int = Field(10, ge=0, description="rejected challengers kept in the registry (default 10)")
    buffer_url: str | None = Field(None, description=(  # several shards or machines share one buffer
        "postgresql://... : the deferral buffer in PostgreSQL (default: buffer.sqlite3 in the data directory)"))
    shards: int = Field(0, ge=0, le=64, description=(  # 0: today's single process, which imports no Ray
        "serve from this many shard processes on Ray behind one ingress (default 0: one process)"))
    ray_address: str | None = Field(None, description=(
        "join this running Ray cluster (`ray start --head`) for the shards (default: start one on this machine)"))
    allowed_hosts: Annotated[tuple[str, ...], NoDecode] = Field(LOOPBACK_HOSTS, description=(
        "comma-separated Host names the server answers (default loopback names; * for any)"))
    # No flag: when set, the learner's mutating routes need `Authorization: Bearer ...`.
    learner_token: str | None = None

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _hosts(cls, value):
        if isinstance(value, str):  # HYBRID_IMPULSE_ALLOWED_HOSTS or --allowed-hosts: comma-separated
            value = [part.strip() for part in value.split(",") if part.strip()]
        hosts = [str(h).strip().lower().strip("[]") for h in value]
        if not hosts:
            raise ValueError("must name at least one host (or *)")
        return tuple(hosts)

    @field_validator("buffer_url", mode="after")
    @classmethod
    def _buffer_url(cls, value):
        if value is not None and not value.startswith(("postgresql://", "postgres://")):
            raise ValueError("must be a postgresql:// URL (leave it unset for the SQLite buffer)")
        return value or None

    @field_validator("ray_address", mode="after")
    @classmethod
    def _ray_address(cls, value):
        if value is None:
            return None
        return value.strip() or None

    @field_validator("learner_token", mode="after")
    @classmethod
    def _token(cls, value):
        return value or None

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        return init_settings, env_settings  # no .env files or secrets directories

    @property
    def models_dir(self):
        return models_dir(self.data_dir)

    @property
    def buffer_path(self):
        return self.data_dir / "buffer.sqlite3"

    @property
    def buffer_location(self):
        """The deferral buffer's URL, or else its SQLite file (learner.buffer_location.open_buffer)."""
        return self.buffer_url or str(self.buffer_path)

    @property
    def sharded(self):
        """Whether `serve` runs shards on Ray (--shards or --ray-address) rather than one process."""
        return self.shards > 0 or self.ray_address is not None

    @classmethod
    def from_env(cls, environ=None, **overrides):
        """Defaults, then HYBRID_IMPULSE_<NAME> variables (of `environ`, default os.environ), then
        `overrides` that are not None; ValueError naming the setting otherwise."""
        given = {k: v for k, v in overrides.items() if v is not None}
        try:
            if environ is None:
                return cls(**given)
            return cls.model_validate({**_MappingEnv(cls, environ)(), **given})
        except ValidationError as exc:
            raise ValueError(describe_errors(exc)) from None


# Setting -> (flag, help); every setting but the token has a flag.
FLAGS = {name: ("--" + name.removesuffix("_s").replace("_", "-"), field.description)
         for name, field in Settings.model_fields.items() if name != "learner_token"}


def describe_errors(exc):
    """'max_steps (HYBRID_IMPULSE_MAX_STEPS, --max-steps): must be >= 1, got 0; ...'"""
    parts = []
    for err in exc.errors():
        name = str(err["loc"][0]) if err.get("loc") else "settings"
        where = [f"{ENV_PREFIX}{name.upper()}"] + ([FLAGS[name][0]] if name in FLAGS else [])
        message = err.get("msg", "invalid").removeprefix("Value error, ")
        parts.append(f"{name} ({', '.join(where)}): {message}, got {err.get('input')!r}")
    return "; ".join(parts)


def add_arguments(parser):
    """Flags for every setting; each defaults to None so the environment (or default) applies."""
    kinds = {"port": int, "data_dir": Path, "world_ttl_s": float, "host": str, "allowed_hosts": str,
             "buffer_url": str, "ray_address": str}
    for name, (flag, text) in FLAGS.items():
        parser.add_argument(flag, dest=name, type=kinds.get(name, int), help=text)


def from_args(args, environ=None):
    return Settings.from_env(environ, **{n: getattr(args, n, None) for n in FLAGS})  # the token only by environment
