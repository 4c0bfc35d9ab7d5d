"""Operator force profiles the server may replay: the shipped ones and those uploaded by an instructor.

``operator.profile`` names a profile, never a path: a shipped name
(``slow``, ``medium``, ``fast``) or one uploaded through
``PUT /api/profiles/{name}`` into ``<data-dir>/profiles/NAME.csv`` (mode
0600). Anything else is refused, so a client cannot make the server read an
arbitrary file. Error messages say what is wrong and on which line, never
what the file contains.
"""

from __future__ import annotations

import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from sinusim.controller.simulation.profiles import (
    FORCE_COLUMNS,
    MAX_FORCE_N,
    SHIPPED_PROFILES,
    TIME_COLUMNS,
    Profile,
    ProfileError,
    load_profile,
    read_force_csv,
)

PROFILE_DIR = "profiles"
#: An uploaded profile's name: it becomes a file name, so no dot first, no separators.
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_\-]{0,63}$"
#: Longest uploaded profile [s].
MAX_DURATION_S = 3600.0
#: Shortest uploaded profile [s]: two ticks at 200 Hz (a shorter one is a step, not a recording).
MIN_DURATION_S = 0.01

_LINE_PROBLEMS = (
    ("expected numbers", "expected two numbers t,force"),
    ("non-finite", "a value is not finite"),
    ("is not after", "the time does not increase"),
    ("is beyond", f"a force beyond +-{MAX_FORCE_N:g} N"),
    ("header must name", f"the header must name a time column ({', '.join(TIME_COLUMNS)}) and a force column "
                         f"({', '.join(FORCE_COLUMNS)})"),
)


class ProfileUnavailable(ValueError):
    """A profile that cannot be used; the message names it and says why, without its contents."""


@dataclass(frozen=True)
class ProfileInfo:
    name: str
    source: Literal["shipped", "uploaded"]
    samples: int
    duration_s: float


def _dir(data_dir: Path) -> Path:
    return Path(data_dir) / PROFILE_DIR


def _valid_name(name: str) -> bool:
    return re.fullmatch(NAME_PATTERN, name) is not None


def uploaded_path(name: str, data_dir: Path) -> Path:
    """Where the uploaded profile ``name`` lives (``ProfileUnavailable`` for a name that is no file name)."""
    if not _valid_name(name):
        raise ProfileUnavailable(f"profile name {name[:100]!r}: use 1-64 letters, digits, _ or -, a letter or "
                                 "digit first")
    return _dir(data_dir) / f"{name}.csv"


def available(name: str, data_dir: Path) -> bool:
    """Whether ``name`` is a shipped profile or an uploaded one."""
    return name in SHIPPED_PROFILES or (_valid_name(name) and uploaded_path(name, data_dir).is_file())


def unavailable_message(name: str) -> str:
    return (f"no profile {name[:100]!r}: use a shipped one ({', '.join(SHIPPED_PROFILES)}) or one uploaded with "
            "PUT /api/profiles/{name} (GET /api/profiles lists them)")


def _describe(exc: ProfileError) -> str:
    """What is wrong with a profile file, and where, without any of its contents."""
    text = str(exc)
    line = re.search(r"line (\d+):", text)
    for key, problem in _LINE_PROBLEMS:
        if key in text:
            return f"line {line.group(1)}: {problem}" if line else problem
    for key, problem in (("empty file", "the file is empty"), ("no data rows", "no data rows after the header"),
                         ("cannot read", "the file cannot be read"), ("fewer than 2", "fewer than 2 samples")):
        if key in text:
            return problem
    return "not a t,force CSV"


def load_operator_profile(name: str, data_dir: Path) -> Profile:
    """The profile ``name`` (shipped or uploaded); ``ProfileUnavailable`` otherwise."""
    if name in SHIPPED_PROFILES:
        return load_profile(name)
    if not available(name, data_dir):
        raise ProfileUnavailable(unavailable_message(name))
    try:
        profile = load_profile(uploaded_path(name, data_dir))
    except ProfileError as exc:
        raise ProfileUnavailable(f"uploaded profile {name!r}: {_describe(exc)}") from None
    return Profile(name, profile.t, profile.force_n)


def _info(name: str, source: Literal["shipped", "uploaded"], profile: Profile) -> ProfileInfo:
    return ProfileInfo(name, source, int(profile.t.size), profile.duration_s)


def list_profiles(data_dir: Path) -> list[ProfileInfo]:
    """The shipped profiles, then the uploaded ones by name (unreadable uploads are left out)."""
    out = [_info(name, "shipped", load_profile(name)) for name in SHIPPED_PROFILES]
    folder = _dir(data_dir)
    for path in sorted(folder.glob("*.csv")) if folder.is_dir() else []:
        if _valid_name(path.stem) and path.stem not in SHIPPED_PROFILES:
            try:
                out.append(_info(path.stem, "uploaded", load_operator_profile(path.stem, data_dir)))
            except ProfileUnavailable:
                continue
    return out


def save_uploaded(name: str, content: bytes, data_dir: Path) -> ProfileInfo:
    """Validate ``content`` as a ``t,force`` CSV and store it as ``name`` (replacing an upload of that name)."""
    if name in SHIPPED_PROFILES:
        raise ProfileUnavailable(f"{name!r} is a shipped profile; choose another name")
    target = uploaded_path(name, data_dir)
    target.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".upload-", suffix=".csv")  # mode 0600
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(content)
        try:
            t, force = read_force_csv(Path(tmp))
        except ProfileError as exc:
            raise ProfileUnavailable(f"profile {name!r}: {_describe(exc)}") from None
        if t.size < 2:
            raise ProfileUnavailable(f"profile {name!r}: fewer than 2 samples")
        duration_s = float(t[-1] - t[0])
        if not MIN_DURATION_S <= duration_s <= MAX_DURATION_S:  # the forces are checked by the reader
            raise ProfileUnavailable(f"profile {name!r}: the duration must be within "
                                     f"{MIN_DURATION_S:g}-{MAX_DURATION_S:g} s (it lasts {duration_s:.3g} s)")
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return _info(name, "uploaded", Profile(name, t, force))


def delete_uploaded(name: str, data_dir: Path) -> None:
    """Remove an uploaded profile (``ProfileUnavailable`` if there is none of that name)."""
    path = uploaded_path(name, data_dir)
    if name in SHIPPED_PROFILES or not path.is_file():
        raise ProfileUnavailable(f"no uploaded profile {name!r}")
    path.unlink()
