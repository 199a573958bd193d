"""Service settings: every knob has an environment variable FOREWARN_<NAME> (lists as JSON, e.g.
FOREWARN_ZENOH_LISTEN='["tcp/0.0.0.0:7447"]'); `forewarn serve` flags override them."""

from __future__ import annotations

import math
import os
import re
import secrets
import socket
import uuid
from pathlib import Path
from typing import Literal

from pydantic import Field, PrivateAttr, SecretStr, field_validator
from pydantic_settings import SettingsConfigDict

from models.options import DEFAULT_K, DEFAULT_OPTIONS, SteerOptions
from models.settings import ModelSettings
from models.verifiers import CALIBRATIONS, MAX_OPTIONS

REPO_ROOT = Path(__file__).resolve().parents[1]
_KEY_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")  # a zenoh key-expression chunk without wildcards


def usable_cores(cgroup: Path = Path("/sys/fs/cgroup")) -> int:
    """The cores this process may use: its CPU affinity, capped by a cgroup v2 CPU quota (a container's
    CPU limit, e.g. a Kubernetes pod's)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    try:
        quota, period = (cgroup / "cpu.max").read_text().split()[:2]
        if quota != "max":
            cores = min(cores, max(1, math.ceil(int(quota) / int(period))))
    except (OSError, ValueError):
        pass
    return cores


def default_server_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname()) or "host"
    return f"{host}-{uuid.uuid4().hex[:6]}"


class Settings(ModelSettings):
    """Every FOREWARN_* variable the service reads (the backbone cache is ModelSettings')."""

    model_config = SettingsConfigDict(env_prefix="FOREWARN_", extra="ignore")

    # model
    bundle: Path = Field(REPO_ROOT / "bundles" / "cup", description="model bundle directory")
    device: str | None = Field(None, description="torch device (cpu, cuda, cuda:1); default: cuda if present")
    torch_threads: int | None = Field(None, ge=1, description="intra-op threads for torch on CPU; default: "
                                      "the usable cores (affinity, container CPU limit) / replicas_per_host")
    replicas_per_host: int = Field(1, ge=1, description="replicas sharing this machine's cores (the default "
                                   "torch_threads divides the cores among them, so that none oversubscribes)")
    cpu_priority: int | None = Field(None, ge=-20, le=19, description="the server's nice value, set on every "
                                     "thread at start: below 0 keeps decisions fast beside other work on the robot's "
                                     "computer, and needs root or CAP_SYS_NICE (docker run --cap-add SYS_NICE); "
                                     "default: the one it was started with")

    # HTTP
    host: str = "0.0.0.0"
    port: int = Field(8000, ge=0, le=65535)
    api_key: SecretStr | None = Field(None, description="when set, requests need 'Authorization: Bearer <key>'")
    read_timeout_s: float = Field(30.0, gt=0, description="a client must send its request head, then its body, "
                                  "within this many seconds each (stalled clients get 408 or are disconnected)")

    # request limits (reported by /info; over them -> 413)
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024)
    max_plans: int = Field(256, ge=1, description="most plans per request (N, and M for narrate/verify)")
    max_k: int = Field(16, ge=1, le=MAX_OPTIONS, description="most candidate modes per steer request")
    max_task_chars: int = Field(2000, ge=1)
    max_narrations: int = Field(MAX_OPTIONS, ge=1, le=MAX_OPTIONS,
                                description="most narrations per text-only verify request")
    max_abs_value: float = Field(1e6, gt=0, description="plans and proprio values beyond +-this are refused "
                                 "(422): far outside any robot's units, they overflow the models in float32")
    max_deadline_ms: float = Field(60_000, gt=0)
    default_deadline_ms: float = Field(30_000, gt=0)
    max_episode_steps: int = Field(64, ge=1, description="most executed steps a steer request's episode carries "
                                   "(422 beyond; an answer keeps the most recent ones)")

    # episodes (service/episode.py)
    episode_key: SecretStr | None = Field(None, description="signs the episodes /steer returns: give every replica "
                                          "the same key so that any of them continues an episode (default: a "
                                          "random key of this process, so only it continues its episodes)")
    _random_episode_key: bytes = PrivateAttr(default_factory=lambda: secrets.token_bytes(32))

    # engine
    default_k: int = Field(DEFAULT_K, ge=1, le=MAX_OPTIONS)
    queue_size: int = Field(64, ge=1, description="requests waiting beyond this get 429")
    batch_window_ms: float = Field(5.0, ge=0, description="how long a batch waits for more requests")
    max_batch: int = Field(16, ge=1, description="most requests in one batch")
    max_batch_candidates: int = Field(DEFAULT_OPTIONS.chunk, ge=1,
                                      description="most plans imagined and narrated per batch")
    retry_after_s: int = Field(1, ge=1)
    abstain_threshold: float = Field(DEFAULT_OPTIONS.abstain_threshold, ge=0, le=1,
                                     description="no candidate with p_success >= this: abstain")
    aggregation_seed: int = DEFAULT_OPTIONS.aggregation_seed
    plan_representative: Literal["medoid", "mean"] = Field(
        DEFAULT_OPTIONS.representative, description="each mode's plan: the member nearest its cluster's DTW "
                                                     "barycenter (a plan the policy sampled), or the members' "
                                                     "average (the paper's)")
    warmup: bool = True
    drain_timeout_s: float = Field(30.0, ge=0)
    narration_tokens: int = Field(DEFAULT_OPTIONS.narration_tokens, ge=1, le=256)
    weigh_outcomes: bool = Field(DEFAULT_OPTIONS.weigh_outcomes,
                                 description="with a readout narrator, choose by each mode's expected "
                                             "fulfilment over the outcomes the readout foresees")
    choice_calibration: Literal[CALIBRATIONS] | None = Field(
        DEFAULT_OPTIONS.calibration,
        description="position-bias calibration of the choice (default: the bundle's); 'cyclic' asks K orders, "
                    "'prior' asks once and subtracts a measured prior (K times cheaper)")

    # zenoh
    zenoh: bool = Field(True, description="start the zenoh bridge")
    zenoh_mode: Literal["peer", "client", "router"] = "peer"
    zenoh_listen: list[str] = Field(default_factory=lambda: ["tcp/0.0.0.0:7447"])
    zenoh_connect: list[str] = Field(default_factory=list)
    zenoh_multicast_scouting: bool = True
    zenoh_config: Path | None = Field(None, description="a zenoh JSON5 configuration file for the service's "
                                      "session (TLS, mutual TLS, access control, ...); the FOREWARN_ZENOH_MODE, "
                                      "_LISTEN, _CONNECT and _MULTICAST_SCOUTING settings given explicitly "
                                      "override its keys")
    zenoh_prefix: str = "forewarn"
    server_id: str = Field(default_factory=default_server_id)
    stats_interval_s: float = Field(2.0, gt=0)
    takeover_margin_s: float = Field(0.5, gt=0, le=10, description="a pub/sub request that its owner has not "
                                     "answered by its deadline + this is answered by the next replica")
    zenoh_retry_s: float = Field(5.0, gt=0, description="a zenoh session that failed to open is retried this "
                                 "often (readiness waits for it)")

    @field_validator("zenoh_config")
    @classmethod
    def _config_file(cls, v: Path | None) -> Path | None:
        if v is not None and not v.is_file():
            raise ValueError(f"zenoh_config: no file at {v}")
        return v

    @field_validator("zenoh_prefix")
    @classmethod
    def _prefix(cls, v: str) -> str:
        v = v.strip("/")
        if not v or not all(_KEY_CHUNK.match(c) for c in v.split("/")):
            raise ValueError("zenoh_prefix must be '/'-separated chunks of letters, digits, '_', '-', '.'")
        return v

    @field_validator("server_id")
    @classmethod
    def _server_id(cls, v: str) -> str:
        if not _KEY_CHUNK.match(v) or v == "any":
            raise ValueError("server_id must be one chunk of letters, digits, '_', '-', '.' and not 'any'")
        return v

    def episode_signing_key(self) -> bytes:
        return self.episode_key.get_secret_value().encode() if self.episode_key else self._random_episode_key

    def cpu_threads(self) -> int:
        return self.torch_threads or max(1, usable_cores() // self.replicas_per_host)

    def steer_options(self) -> SteerOptions:
        return SteerOptions(abstain_threshold=self.abstain_threshold, aggregation_seed=self.aggregation_seed,
                            representative=self.plan_representative, narration_tokens=self.narration_tokens,
                            weigh_outcomes=self.weigh_outcomes,
                            calibration=self.choice_calibration, chunk=self.max_batch_candidates)

    def limits(self) -> dict:
        return {
            "max_body_bytes": self.max_body_bytes,
            "max_plans": self.max_plans,
            "max_k": self.max_k,
            "max_task_chars": self.max_task_chars,
            "max_narrations": self.max_narrations,
            "max_abs_value": self.max_abs_value,
            "max_deadline_ms": self.max_deadline_ms,
            "default_deadline_ms": self.default_deadline_ms,
            "max_episode_steps": self.max_episode_steps,
        }
