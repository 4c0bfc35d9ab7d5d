"""Instructor token: generated once with mode 0600, environment and settings win."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

from sinusim.server.auth import TOKEN_ENV, bearer_token, load_or_create_token, token_matches


def test_token_generated_once_with_mode_0600(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    token, created = load_or_create_token(tmp_path)
    assert created and len(token) >= 32
    assert stat.S_IMODE((tmp_path / "instructor_token").stat().st_mode) == 0o600
    assert load_or_create_token(tmp_path) == (token, False)
    monkeypatch.setenv(TOKEN_ENV, "from-env")
    assert load_or_create_token(tmp_path) == ("from-env", False)
    assert load_or_create_token(tmp_path, explicit="given") == ("given", False)


def test_bearer_parsing_and_compare() -> None:
    assert bearer_token("Bearer abc") == "abc" and bearer_token("bearer  abc ") == "abc"
    assert bearer_token(None) is None and bearer_token("Basic abc") is None and bearer_token("Bearer ") is None
    assert token_matches("abc", "abc") and not token_matches("abc", "abd")
