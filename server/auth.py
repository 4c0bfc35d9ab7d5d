"""The instructor token: where it comes from and how a request is checked.

The token is ``SINUSIM_INSTRUCTOR_TOKEN`` when set, else the content of
``<data-dir>/instructor_token``, generated on first start with
``secrets.token_urlsafe`` and written with mode 0600 (printed once to the log
by the caller). Comparison is constant-time.
"""

from __future__ import annotations

import hmac
import os
import secrets
from pathlib import Path

TOKEN_ENV = "SINUSIM_INSTRUCTOR_TOKEN"
TOKEN_FILE = "instructor_token"


def load_or_create_token(data_dir: Path, *, explicit: str | None = None) -> tuple[str, bool]:
    """The instructor token and whether it was just generated.

    Parameters
    ----------
    data_dir : Path
        Holds ``instructor_token``.
    explicit : str, optional
        A token given in the settings; wins over the environment and the file.
    """
    token = explicit or os.environ.get(TOKEN_ENV, "")
    if token:
        return token, False
    path = Path(data_dir) / TOKEN_FILE
    if path.exists():
        stored = path.read_text().strip()
        if stored:
            return stored, False
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    os.chmod(path, 0o600)  # the umask may have been stricter, never looser than this
    return token, True


def bearer_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header, ``None`` if absent or malformed."""
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return None
    return value.strip()


def token_matches(given: str, expected: str) -> bool:
    """Constant-time comparison."""
    return hmac.compare_digest(given.encode(), expected.encode())
