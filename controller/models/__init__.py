"""Models: tissue fracture law (eq 1-2), device and arm plant (eq 3-4, 33-37), virtual tool, tracking model."""

from sinusim.controller.models.plant import (
    ARM_FIELDS,
    ArmParams,
    DeviceParams,
    ModelSet,
    StateSpace,
    derived_model_set,
    model_set,
    paper_model_set,
    zoh,
)
from sinusim.controller.models.tissue import (
    TissueModel,
    TissueParams,
    TissuePhase,
    fracture_displacement_mm,
    fracture_force_gf,
    static_force_gf,
)
from sinusim.controller.models.tracking import TrackingModel, build_tracking_model
from sinusim.controller.models.virtual_env import VirtualEnvironment, VirtualToolParams

__all__ = [
    "ARM_FIELDS", "ArmParams", "DeviceParams", "ModelSet", "StateSpace", "derived_model_set", "model_set",
    "paper_model_set", "zoh", "TissueModel", "TissueParams", "TissuePhase", "fracture_displacement_mm",
    "fracture_force_gf", "static_force_gf", "TrackingModel", "build_tracking_model", "VirtualEnvironment",
    "VirtualToolParams",
]
