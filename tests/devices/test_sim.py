"""The simulated rig behind the device interfaces, in lockstep with the loop."""

import numpy as np
import pytest

from sinusim.controller.params import ControllerParams, OperatorParams, RigParams
from sinusim.controller.stack import ControlStack, design_stack
from sinusim.devices.base import DeviceState, ForceSensor, HapticDevice
from sinusim.devices.sim import SimRig


def test_implements_the_interfaces_and_advances_one_period_per_command():
    rig = SimRig(OperatorParams(), step_s=0.005)
    assert isinstance(rig.haptic, HapticDevice) and isinstance(rig.sensor, ForceSensor)
    assert rig.haptic.state.state is DeviceState.DISCONNECTED
    rig.haptic.open()
    rig.sensor.open()
    t0 = rig.haptic.read().t
    for _ in range(10):
        rig.haptic.command_force(0.0)
    assert rig.haptic.read().t == pytest.approx(t0 + 0.05)
    assert rig.haptic.read().position_m == pytest.approx(OperatorParams().start_position_m)


def test_interactive_push_moves_the_tool_and_is_measured():
    rig = SimRig(OperatorParams(mode="interactive", sensor_noise_n=0.0, sensor_quantum_n=0.0), step_s=0.005)
    rig.haptic.open()
    rig.set_push(2.0)
    for _ in range(200):  # 1 s: the hand reaches 2 N at 4 N/s
        rig.haptic.command_force(0.0)
    assert rig.sensor.latest().force_n == pytest.approx(2.0, abs=1e-9)
    assert rig.haptic.read().position_m > OperatorParams().start_position_m + 0.01
    rig.set_push(float("nan"))
    assert rig._push_target_n == 0.0


def test_a_reset_leaves_no_reading_of_the_push_before_it():
    """A trial starts from rest with the operator idle: the held sample of the push before it is gone at once
    (it kicked the first tick of a trial started right after a plunge)."""
    rig = SimRig(OperatorParams(mode="interactive", sensor_noise_n=0.0, sensor_quantum_n=0.0), step_s=0.005)
    rig.haptic.open()
    rig.set_push(8.0)
    for _ in range(400):  # read every tick, as the loop does: the cell samples at its own 125 Hz
        rig.haptic.command_force(0.0)
        rig.sensor.latest()
    rig.set_push(0.0)  # the push still ramps down at 4 N/s
    rig.haptic.command_force(0.0)
    held = rig.sensor.latest()
    assert held.force_n > 7.0
    rig.reset()
    assert rig.sensor.latest().t_measured == held.t_measured  # no new sample yet: what it holds is read
    assert rig.sensor.latest().force_n == 0.0
    assert rig.haptic.read().position_m == OperatorParams().start_position_m


def test_force_is_clamped_and_ramped_in():
    rig = SimRig(OperatorParams(), step_s=0.005, force_limit_n=10.0, ramp_s=0.3)
    rig.haptic.open()
    rig.haptic.command_force(50.0)
    assert rig.haptic.output_force_n == 0.0  # the ramp starts at engagement
    rig.haptic.command_force(50.0)
    assert rig.haptic.output_force_n == pytest.approx(10.0 * 0.005 / 0.3)  # 5 ms into a 300 ms ramp
    for _ in range(100):
        rig.haptic.command_force(50.0)
    assert rig.haptic.output_force_n == 10.0
    rig.haptic.command_force(float("nan"))
    assert rig.haptic.output_force_n == 0.0
    rig.haptic.close()
    rig.haptic.command_force(5.0)
    assert rig.haptic.output_force_n == 0.0


def test_profile_replay_starts_at_start_operator():
    rig = SimRig(OperatorParams(mode="profile", sensor_noise_n=0.0), step_s=0.005)
    rig.haptic.open()
    assert rig.operator_force_n(rig.clock()) == 0.0
    rig.start_operator("fast")
    for _ in range(400):
        rig.haptic.command_force(0.0)
    assert rig.operator_force_n(rig.clock()) > 0.3
    assert not rig.profile_finished


@pytest.mark.parametrize("controller", ["pd", "qmm-du-rt"])
def test_closed_loop_on_the_rig_at_rest_commands_no_force(controller):
    params = RigParams(controller=ControllerParams(name=controller))
    rig = SimRig(params.operator, step_s=0.005)
    rig.haptic.open()
    stack = ControlStack(design_stack(params, rate_hz=200.0), start_m=params.operator.start_position_m)
    u = []
    for _ in range(400):
        out = stack.step(rig.haptic.read().position_m, rig.sensor.latest().force_n)
        rig.haptic.command_force(out.u_n)
        u.append(out.u_n)
    # Nothing touches the tool: the force only follows the load-cell noise (0.01 N), no limit cycle.
    assert np.max(np.abs(u[100:])) < 1.0 and np.sqrt(np.mean(np.square(u[100:]))) < 0.3


def test_calibration_mode_measures_the_hand_holding_the_handle():
    # While calibrating, the simulated hand holds the handle through its grip: a steady motor
    # force is resisted by the arm's springs in series and the load cell reads the reaction,
    # whatever push the operator had set; a reset returns to the normal operator.
    op = OperatorParams(mode="interactive", push_n=3.0, sensor_noise_n=0.0, sensor_quantum_n=0.0)
    rig = SimRig(op, step_s=0.005, ramp_s=0.01)
    rig.haptic.open()
    start = rig.haptic.read().position_m
    rig.start_calibration()
    for _ in range(4000):  # 20 s: the slow arm mode settles
        rig.haptic.command_force(1.0)
    arm = op.arm
    k_series = arm.k1_n_per_m * arm.k2_n_per_m / (arm.k1_n_per_m + arm.k2_n_per_m)
    assert rig.haptic.read().position_m - start == pytest.approx(1.0 / k_series, rel=0.01)
    assert rig.sensor.latest().force_n == pytest.approx(-1.0, abs=0.01)
    rig.reset()
    for _ in range(400):
        rig.haptic.command_force(0.0)
    assert rig.sensor.latest().force_n == pytest.approx(3.0, abs=1e-9)  # the push is back (4 N/s for 2 s)
