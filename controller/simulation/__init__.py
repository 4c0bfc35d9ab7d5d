"""Simulation: the closed loop against the true plant, operator profiles, and the reproduction's computations."""

from sinusim.controller.simulation.closed_loop import LoadCell, SimResult, TruePlant, metrics_of, simulate
from sinusim.controller.simulation.profiles import (
    SHIPPED_PROFILES,
    Profile,
    ProfileError,
    generate_profile,
    load_profile,
)

__all__ = [
    "LoadCell", "SimResult", "TruePlant", "metrics_of", "simulate", "SHIPPED_PROFILES", "Profile", "ProfileError",
    "generate_profile", "load_profile",
]
