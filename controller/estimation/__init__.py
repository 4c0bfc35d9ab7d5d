"""Estimation: the robust switched observer (eq 5-7, 38) and the operator-arm identification."""

from sinusim.controller.estimation.identification import (
    ArmEstimate,
    CalibrationData,
    ExcitationError,
    identify_arm,
    multisine,
    simulate_calibration,
)
from sinusim.controller.estimation.observer import (
    Observer,
    ObserverDesign,
    certify,
    design_observer,
    paper_observer_gains,
    smallest_certified_rho,
    spectral_radii,
)

__all__ = [
    "ArmEstimate", "CalibrationData", "ExcitationError", "identify_arm", "multisine", "simulate_calibration",
    "Observer", "ObserverDesign", "certify", "design_observer", "paper_observer_gains", "smallest_certified_rho",
    "spectral_radii",
]
