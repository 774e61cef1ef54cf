"""Pydantic models of the service's config sections: policy, events, api and recording.

Units: forces in N (or a dimensionless residual-to-threshold ratio when `unit` is "ratio"),
times in s, rates in Hz. Nothing here is instantiated at import; the config loader builds these
from the YAML file and each validator refuses an unsafe or inconsistent value with a message that
says the fix.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator

from crguard.configs import Strict, StrictFrozen

Reaction = Literal["stop", "compliance"]
MIN_TOKEN_LENGTH = 16


class Thresholds(StrictFrozen):
    """Contact thresholds of one segment on the estimated force level (Franka-style pair)."""

    low: float = Field(gt=0.0, allow_inf_nan=False, description="CONTACT above this (N or ratio)")
    high: float = Field(gt=0.0, allow_inf_nan=False, description="STOP/COMPLIANCE above this")

    @model_validator(mode="after")
    def _low_below_high(self) -> Thresholds:
        if not self.low < self.high:
            raise ValueError(
                f"low threshold ({self.low}) must be below the high threshold ({self.high})"
            )
        return self


def threshold_over_max(th: Thresholds, cap: Thresholds) -> str | None:
    """Why `th` exceeds the operator's maximum `cap`, or None when it does not."""
    if th.high > cap.high:
        return f"high {th.high:g} is above the maximum {cap.high:g} (policy.max_thresholds.high)"
    if th.low > cap.low:
        return f"low {th.low:g} is above the maximum {cap.low:g} (policy.max_thresholds.low)"
    return None


class PolicySettings(Strict):
    """Event policy: thresholds, debounce, hysteresis, reaction and fault limits."""

    unit: Literal["N", "ratio"] = "N"
    default_thresholds: Thresholds = Thresholds(low=5.0, high=15.0)
    thresholds: dict[str, Thresholds] = Field(
        default_factory=dict, description="per-segment overrides of default_thresholds"
    )
    reaction: Reaction = "stop"
    debounce_cycles: int = Field(default=3, ge=1, description="consecutive cycles over a threshold")
    release_cycles: int = Field(
        default=20, ge=1, description="consecutive cycles below the release level"
    )
    hysteresis_factor: float = Field(
        default=0.8, gt=0.0, le=1.0, description="release below low · hysteresis_factor"
    )
    stale_limit_s: float = Field(
        default=0.005, gt=0.0, description="sensor age that counts as stale"
    )
    overrun_streak: int = Field(default=5, ge=1, description="consecutive overruns that fault")
    max_thresholds: Thresholds = Field(
        default=Thresholds(low=40.0, high=60.0),
        description="the largest low and high an operator may set, in `unit` (config and PUT "
        "/v1/thresholds): a high threshold above every force the robot can feel turns STOP off",
    )

    @model_validator(mode="after")
    def _within_max(self) -> PolicySettings:
        cap = self.max_thresholds
        pairs = {"default_thresholds": self.default_thresholds}
        pairs.update({f"thresholds.{n}": th for n, th in self.thresholds.items()})
        for where, th in pairs.items():
            problem = threshold_over_max(th, cap)
            if problem:
                raise ValueError(
                    f"policy.{where}: {problem}; lower it or raise policy.max_thresholds"
                )
        return self

    def thresholds_for(self, segment: str) -> Thresholds:
        return self.thresholds.get(segment, self.default_thresholds)


class EventLogSettings(Strict):
    """Where the durable event log lives."""

    path: Path | None = Field(
        default=None,
        description="the SQLite file; None: a log of this run's own beside its recording "
        "(`<recording>.events.sqlite3`, or `<recording.directory>/crguard-<UTC time>"
        ".events.sqlite3`), so runs never share a log. A fixed path keeps every run's events "
        "in one file; an acknowledgement then only reaches this run's events",
    )


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ApiSettings(Strict):
    """REST/WebSocket server: bind address, bearer token source, stream rate."""

    host: str = "127.0.0.1"
    port: int = Field(default=8080, ge=0, le=65535, description="0 picks a free port")
    allow_non_loopback: bool = False
    token: SecretStr | None = None
    token_file: Path | None = None
    dev: bool = False
    stream_rate_hz: float = Field(default=50.0, gt=0.0, le=200.0)
    max_body_bytes: int = Field(
        default=65_536,
        ge=1024,
        le=16 * 1024 * 1024,
        description="largest request body accepted, bytes (413 above): the API's bodies are "
        "a few hundred bytes",
    )
    graceful_shutdown_s: float = Field(default=2.0, gt=0.0)
    process: bool = Field(
        default=True,
        description="serve REST from a process of its own (crguard.supervisor.api.process), "
        "calling the service over a socket: the HTTP, routing and JSON work of a request "
        "(a large share of a 1 kHz cycle's budget) then never holds the real-time loop's GIL. "
        "false: a thread of the service's process",
    )

    @model_validator(mode="after")
    def _safe(self) -> ApiSettings:
        if not self.allow_non_loopback and not _is_loopback(self.host):
            raise ValueError(
                f"api.host {self.host!r} is not a loopback address; the supervisor's API binds "
                "to loopback unless you set api.allow_non_loopback: true (and put it behind a "
                "firewall)"
            )
        if self.token is not None and not self.dev:
            value = self.token.get_secret_value().strip()
            if not value:
                raise ValueError("api.token is empty; set a token or use dev mode (--dev)")
            if len(value) < MIN_TOKEN_LENGTH:
                raise ValueError(
                    f"api.token is shorter than {MIN_TOKEN_LENGTH} characters; use a random "
                    "token, e.g. `python -c 'import secrets; print(secrets.token_urlsafe())'`"
                )
        return self


class RecordingSettings(Strict):
    """rerun recording: sinks (file by default, spawn/connect optional) and decimation."""

    enabled: bool = True
    path: Path | None = Field(
        default=None, description="the .rrd file; None: a timestamped file in dir"
    )
    directory: Path = Path("recordings")
    save: bool = True
    spawn: bool = False
    spawn_port: int = Field(default=9876, ge=1, le=65535, description="port of a spawned viewer")
    connect: str | None = Field(default=None, description="gRPC URL of a running viewer")
    application_id: str = "crguard"
    decimation: int = Field(default=10, ge=1, description="log every n-th loop cycle")
    raw: bool = Field(
        default=True,
        description="also record the loop's raw inputs every cycle (readings, torques, skin, "
        "sample times, source ages: 25 float64 a cycle for two segments without a skin, about "
        "a tenth of the file): what `crguard replay RUN.rrd` runs other estimator settings "
        "on. false: a smaller file that cannot be replayed",
    )
    block_samples: int = Field(default=50, ge=1, description="decimated samples per batched send")
    drop_when_behind: bool = Field(
        default=True,
        description="drop a block when the sender is behind (live loop); False waits "
        "for it (replay, tests)",
    )
    part_s: float | None = Field(
        default=60.0, ge=2.0,
        description="wall seconds per part of a saved recording: each part is a file of its "
        "own (<name>.rrd, <name>.part2.rrd, …; one recording id: the viewer opens them "
        "together) written by a writer process of its own, which bounds the writer's memory "
        "(rerun-sdk's grows ~6.5 MB a minute while it writes: a minute's part keeps it within "
        "~7 MB); each part's start costs a Python "
        "process importing rerun (~1-2 s of a core). null: one file, one process",
    )

    @model_validator(mode="after")
    def _some_sink(self) -> RecordingSettings:
        if self.enabled and not (self.save or self.spawn or self.connect):
            raise ValueError("recording is enabled with no sink: set save, spawn or connect")
        return self
