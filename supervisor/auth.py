"""Bearer-token authentication of mutating API calls: token sources and constant-time check.

Sources, first found wins: `api.token` in the config, the `CRGUARD_TOKEN` environment variable,
the file named by `api.token_file` or `CRGUARD_TOKEN_FILE` (first line, whitespace stripped).
Without a token the service refuses to start unless in dev mode.
"""

from __future__ import annotations

import hmac
import logging
import os
import secrets
import stat
from collections.abc import Mapping
from pathlib import Path

from crguard.supervisor.settings import MIN_TOKEN_LENGTH, ApiSettings

log = logging.getLogger(__name__)

TOKEN_ENV = "CRGUARD_TOKEN"
TOKEN_FILE_ENV = "CRGUARD_TOKEN_FILE"


class AuthConfigError(ValueError):
    """No usable token was configured (and dev mode is off)."""


def generate_token() -> str:
    """A fresh random token (256 bits, URL-safe), as `crguard sim` prints."""
    return secrets.token_urlsafe(32)


def read_token_file(path: Path) -> str:
    """The token stored in `path`; warns when the file is readable by group or others."""
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise AuthConfigError(f"cannot read the token file {path}: {exc}") from exc
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        log.warning("token file %s is readable by group/others; chmod 600 it", path)
    lines = text.strip().splitlines()
    return lines[0].strip() if lines else ""


def load_token(settings: ApiSettings, env: Mapping[str, str] | None = None) -> str | None:
    """The bearer token for mutating calls; None only in dev mode with no token anywhere.

    Raises AuthConfigError when no token is found, or it is empty or too short, outside dev.
    """
    env = os.environ if env is None else env
    source = ""
    token: str | None = None
    if settings.token is not None:
        token, source = settings.token.get_secret_value().strip(), "api.token"
    elif env.get(TOKEN_ENV) is not None:
        token, source = env[TOKEN_ENV].strip(), TOKEN_ENV
    else:
        file = settings.token_file or (
            Path(env[TOKEN_FILE_ENV]) if env.get(TOKEN_FILE_ENV) else None
        )
        if file is not None:
            token, source = read_token_file(file), str(file)
    if not token:
        if settings.dev:
            log.warning("dev mode: mutating API calls need no token")
            return None
        where = f" ({source} is empty)" if source else ""
        raise AuthConfigError(
            f"no API token{where}: set {TOKEN_ENV}, api.token_file or {TOKEN_FILE_ENV}, "
            "or start with --dev"
        )
    if len(token) < MIN_TOKEN_LENGTH and not settings.dev:
        raise AuthConfigError(
            f"the API token from {source} is shorter than {MIN_TOKEN_LENGTH} characters"
        )
    return token


class TokenChecker:
    """Constant-time comparison of a presented bearer token with the configured one."""

    __slots__ = ("_expected",)

    def __init__(self, token: str | None) -> None:
        self._expected = token.encode("utf-8") if token is not None else None

    @property
    def required(self) -> bool:
        return self._expected is not None

    def check(self, presented: str | None) -> bool:
        """True when `presented` matches (always True when no token is required)."""
        if self._expected is None:
            return True
        if presented is None:
            return False
        return hmac.compare_digest(presented.encode("utf-8"), self._expected)
