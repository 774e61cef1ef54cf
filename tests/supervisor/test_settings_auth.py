"""Settings validators (loopback, token, thresholds) and bearer-token sources."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from pydantic import SecretStr, ValidationError

from crguard.supervisor.auth import (
    TOKEN_ENV,
    TOKEN_FILE_ENV,
    AuthConfigError,
    TokenChecker,
    generate_token,
    load_token,
)
from crguard.supervisor.settings import ApiSettings, PolicySettings, RecordingSettings, Thresholds

TOKEN = "t" * 32


def test_non_loopback_needs_explicit_allow() -> None:
    for host in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        ApiSettings(host=host)
    with pytest.raises(ValidationError, match="not a loopback address"):
        ApiSettings(host="0.0.0.0")
    with pytest.raises(ValidationError, match="allow_non_loopback"):
        ApiSettings(host="192.168.1.10")
    assert ApiSettings(host="0.0.0.0", allow_non_loopback=True).host == "0.0.0.0"


def test_empty_or_short_token_refused_unless_dev() -> None:
    with pytest.raises(ValidationError, match="empty"):
        ApiSettings(token=SecretStr("  "))
    with pytest.raises(ValidationError, match="shorter"):
        ApiSettings(token=SecretStr("abc"))
    assert ApiSettings(token=SecretStr(""), dev=True).dev
    ApiSettings(token=SecretStr(TOKEN))


def test_thresholds_validation() -> None:
    with pytest.raises(ValidationError, match="must be below"):
        Thresholds(low=10.0, high=10.0)
    with pytest.raises(ValidationError):
        Thresholds(low=-1.0, high=10.0)
    with pytest.raises(ValidationError):
        Thresholds(low=1.0, high=float("inf"))
    with pytest.raises(ValidationError):
        PolicySettings(hysteresis_factor=1.5)
    assert PolicySettings().stale_limit_s == 0.005
    with pytest.raises(ValidationError, match="no sink"):
        RecordingSettings(save=False)


def test_token_sources_in_order(tmp_path: Path) -> None:
    file = tmp_path / "token"
    file.write_text("f" * 20 + "\n")
    os.chmod(file, 0o600)
    assert load_token(ApiSettings(token=SecretStr(TOKEN)), {TOKEN_ENV: "e" * 20}) == TOKEN
    assert load_token(ApiSettings(), {TOKEN_ENV: "e" * 20}) == "e" * 20
    assert load_token(ApiSettings(token_file=file), {}) == "f" * 20
    assert load_token(ApiSettings(), {TOKEN_FILE_ENV: str(file)}) == "f" * 20
    with pytest.raises(AuthConfigError, match="--dev"):
        load_token(ApiSettings(), {})
    with pytest.raises(AuthConfigError, match="empty"):
        load_token(ApiSettings(), {TOKEN_ENV: ""})
    with pytest.raises(AuthConfigError, match="shorter"):
        load_token(ApiSettings(), {TOKEN_ENV: "short"})
    with pytest.raises(AuthConfigError, match="cannot read"):
        load_token(ApiSettings(token_file=tmp_path / "missing"), {})
    assert load_token(ApiSettings(dev=True), {}) is None


def test_token_checker() -> None:
    token = generate_token()
    assert len(token) >= 32
    check = TokenChecker(token)
    assert check.required and check.check(token)
    assert not check.check(None) and not check.check(token + "x") and not check.check("")
    assert TokenChecker(None).check(None)
