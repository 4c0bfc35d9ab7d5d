"""The instructor token: where it comes from and how a request is checked.

The token is ``SINUSIM_INSTRUCTOR_TOKEN`` when set, else the content of
``<data-dir>/instructor_token``, generated on first start with
``secrets.token_urlsafe`` and written with mode 0600 (printed once to the log
by the caller). Comparison is constant-time.

Refused at start-up (:class:`TokenError`, one line saying what to do): a
given token that is empty, only whitespace or holds whitespace (it could
never be sent as a bearer token, so the instructor would be locked out),
and a token file that other users may read or write (as PostgreSQL refuses
a private key file with group or world access).
"""

from __future__ import annotations

import hmac
import logging
import os
import secrets
import stat
from pathlib import Path

log = logging.getLogger(__name__)

TOKEN_ENV = "SINUSIM_INSTRUCTOR_TOKEN"
TOKEN_FILE = "instructor_token"
#: Shorter tokens are accepted with a warning.
MIN_TOKEN_CHARS = 16


class TokenError(ValueError):
    """An unusable instructor token; the message says which and what to do."""


def _checked(token: str, where: str) -> str:
    token = token.strip()
    if not token:
        raise TokenError(f"the instructor token from {where} is empty or only whitespace; set a real token or unset "
                         f"it to use the generated <data-dir>/{TOKEN_FILE}")
    if any(c.isspace() for c in token):
        raise TokenError(f"the instructor token from {where} contains whitespace, which a bearer token cannot carry; "
                         "choose one without spaces")
    if len(token) < MIN_TOKEN_CHARS:
        log.warning("the instructor token from %s is shorter than %d characters: easy to guess", where, MIN_TOKEN_CHARS)
    return token


def load_or_create_token(data_dir: Path, *, explicit: str | None = None) -> tuple[str, bool]:
    """The instructor token and whether it was just generated.

    Parameters
    ----------
    data_dir : Path
        Holds ``instructor_token``.
    explicit : str, optional
        A token given in the settings; wins over the environment and the file.

    Raises
    ------
    TokenError
        The given token is empty or holds whitespace, or the file is open to other users.
    """
    if explicit is not None:
        return _checked(explicit, "the settings"), False
    if TOKEN_ENV in os.environ:
        return _checked(os.environ[TOKEN_ENV], TOKEN_ENV), False
    path = Path(data_dir) / TOKEN_FILE
    if path.exists():
        mode = stat.S_IMODE(path.stat().st_mode)
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise TokenError(f"{path} is readable or writable by other users (mode {mode:04o}); run "
                             f"'chmod 600 {path}' (and consider a new token: delete the file to get one)")
        stored = path.read_text().strip()
        if stored:
            return _checked(stored, str(path)), False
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
