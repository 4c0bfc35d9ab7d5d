"""Sub-commands of ``sinusim``: one module each, discovered by ``sinusim.cli.main``.

A module here exposes ``register(subparsers)``, which adds its parser and sets
``func`` to a callable taking the parsed namespace and returning an exit code.
"""

import math


class CliError(Exception):
    """A user error: ``sinusim`` prints it as one line and exits with code 2."""


#: The control rates a run may ask for [Hz]: a design may still be infeasible near the ends (its own error).
RATE_RANGE_HZ = (1.0, 5000.0)


def checked_rate(rate_hz: float) -> float:
    """``--rate`` if finite and within ``RATE_RANGE_HZ``, else CliError."""
    lo, hi = RATE_RANGE_HZ
    if not (math.isfinite(rate_hz) and lo <= rate_hz <= hi):
        raise CliError(f"--rate must be within {lo:g}-{hi:g} Hz, got {rate_hz}")
    return rate_hz
