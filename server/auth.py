"""Token access to the console: a bearer header, ``?token=`` once (then a cookie), or the cookie itself.

Without ``--token`` a random token is made on first start and kept in the data directory, so the URL
printed at start keeps working across restarts (as Jupyter does). Only the health check is open.
"""

from __future__ import annotations

import hmac
import secrets
from pathlib import Path

from starlette.requests import HTTPConnection

COOKIE = "d2g_token"
OPEN_PATHS = frozenset({"/api/health"})


def load_or_create_token(data_dir: Path, given: str | None) -> str:
    if given:
        return given
    path = Path(data_dir) / "token"
    if path.is_file() and path.read_text().strip():
        return path.read_text().strip()
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(24)
    path.write_text(token + "\n")
    path.chmod(0o600)
    return token


def presented_token(conn: HTTPConnection) -> tuple[str | None, bool]:
    """The token a request carries, and whether it came in the query string (then a cookie should be set)."""
    auth = conn.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip(), False
    if "token" in conn.query_params:
        return conn.query_params["token"], True
    return conn.cookies.get(COOKIE), False


def valid(token: str | None, expected: str) -> bool:
    return token is not None and hmac.compare_digest(token.encode(), expected.encode())
