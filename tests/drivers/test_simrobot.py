"""The simulated robot: scenarios, its packets through the real drivers, commands, faults.

The full nonlinear model steps slowly on a small CPU (tens of milliseconds per step), so the
test that checks decoded shape against the truth uses it and compares with the state each
packet was stamped with; command and stream tests use the linearized plant, which keeps real
time, because they check timing and closed-loop behaviour rather than the model.
"""

from __future__ import annotations

import json
import math
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from crguard.drivers.base import Driver
from crguard.drivers.can_bus import CanBusConfig
from crguard.drivers.can_motor import CanMotorConfig, CanMotorDriver
from crguard.drivers.can_skin import CanSkinConfig, CanSkinDriver
from crguard.drivers.command_types import ComplianceMode, StopReason
from crguard.drivers.commands import (
    CanCommandConfig,
    CanCommandOutput,
    UdpCommandConfig,
    UdpCommandOutput,
)
from crguard.drivers.protocol_can import MotorStatus
from crguard.drivers.sim.cli import main
from crguard.drivers.sim.plant import CoupledPlant, EvaluatorForward, ModelPlant
from crguard.drivers.sim.robot import SimRobot, SimWiring
from crguard.drivers.sim.scenario import (
    ChirpProfile,
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
)
from crguard.drivers.testing import (
    JsonLinesProcess,
    multicast_bus_config_or_skip,
    wait_for,
)
from crguard.drivers.udp_io import UdpTarget
from crguard.drivers.udp_strings import UdpStringEncoderConfig, UdpStringEncoderDriver
from crguard.segments import Contacts, Robot, load_robot
from crguard.segments.evaluator import Evaluator
from crguard.segments.simulate import rk4_step

ROOT = Path(__file__).resolve().parents[2]
ROBOT_FILE = ROOT / "configs" / "robots" / "reference.yaml"
SCENARIOS = ROOT / "configs" / "scenarios"
SWITCH_INTERVAL_S = 2e-4
MULTICAST_GROUP = "239.74.163.3"


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot(ROBOT_FILE)


def _scenario(base: str | None = None, **changes: Any) -> Scenario:
    """A shipped scenario (or the defaults) with top-level sections replaced."""
    data: dict[str, Any] = {}
    if base is not None:
        data = load_scenario(SCENARIOS / f"{base}.yaml").model_dump(mode="json")
    data.update(changes)
    return parse_scenario(data, "test")


class Rig:
    """A SimRobot on loopback UDP + a private virtual CAN bus, with the production drivers."""

    def __init__(self, robot: Robot, scenario: Scenario, plant: str = "linearized") -> None:
        self.robot = robot
        self.bus = CanBusConfig(interface="virtual", channel=f"simrobot-{uuid.uuid4().hex}")
        self.strings = {
            name: UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0))
            for name in robot.segments
        }
        self.motor = CanMotorDriver(CanMotorConfig(bus=self.bus))
        self.skin = CanSkinDriver(CanSkinConfig(bus=self.bus))
        self.scenario = scenario
        self.plant = plant
        self.sim: SimRobot | None = None
        self.drivers: list[Driver[Any]] = [*self.strings.values(), self.motor, self.skin]

    def __enter__(self) -> Rig:
        opened: list[Any] = []
        try:
            for d in self.drivers:
                d.open()
                opened.append(d)
            wiring = SimWiring.default_for(self.robot, None, self.bus, command_bind_port=0)
            wiring = wiring.model_copy(update={"strings": {
                n: UdpTarget(port=d.bound_address[1]) for n, d in self.strings.items()}})
            self.sim = SimRobot(self.robot, self.scenario, wiring, plant=self.plant,
                                gil_switch_interval_s=SWITCH_INTERVAL_S)
            self.sim.start()
        except BaseException:
            for d in opened:
                d.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.sim is not None:
            self.sim.stop()
        for d in self.drivers:
            d.close()

    def poll(self) -> None:
        for d in self.drivers:
            d.poll()

    def poll_until(self, condition: Any, timeout_s: float) -> bool:
        def check() -> bool:
            self.poll()
            return bool(condition())

        return wait_for(check, timeout_s, interval_s=0.002)

    @property
    def robot_sim(self) -> SimRobot:
        assert self.sim is not None
        return self.sim


# -- scenarios -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["default", "chirp", "dropout", "skin_disagree"])
def test_shipped_scenarios_validate_and_build(robot: Robot, name: str) -> None:
    scenario = load_scenario(SCENARIOS / f"{name}.yaml")
    scenario.check_against(robot)
    assert scenario.name == name
    sim = SimRobot(robot, scenario, SimWiring())  # build phase: start pose found
    theta = np.einsum("pij,pj->pi", sim._capstan_jac, sim.q0.numpy())
    if name == "chirp":  # starts at the chirp's peak: distal capstan 1 near +360°
        assert theta[1, 0] == pytest.approx(2 * math.pi, abs=0.15)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"physics": {"dt_sec": 0.001}}, "physics.dt_sec"),
        ({"physics": {"dt_s": 0.5}}, "physics.dt_s"),
        ({"contacts": [{"segment": "distal", "disk": 0, "force_n": [1, 2]}]}, "contacts.0.disk"),
        ({"contacts": [{"segment": "distal", "disk": 4, "force_n": [1, 2], "kind": "constant",
                        "start_s": 1.0}]}, "contacts.0"),
        ({"capstans": {"distal": [{"angle_deg": {"kind": "constant", "value": 0},
                                   "torque_nm": {"kind": "constant", "value": 0}},
                                  {"angle_deg": {"kind": "constant"}}]}}, "capstans.distal.0"),
        ({"capstans": {"distal": [{"angle_deg": {"kind": "square"}},
                                  {"angle_deg": {"kind": "constant"}}]}}, "capstans.distal.0"),
        ({"streams": {"strings": {"loss_probability": 1.5}}},
         "streams.strings.loss_probability"),
        ({"skin": {"rate_hz": 2000.0}}, "skin.rate_hz"),
    ],
)
def test_scenario_validation_errors_name_the_field(data: dict[str, Any], field: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario({"scenario": data}, "inline.yaml")
    assert field in str(err.value)
    assert "inline.yaml" in str(err.value)


def test_scenario_names_must_fit_the_robot(robot: Robot) -> None:
    scenario = parse_scenario({"contacts": [{"segment": "elbow", "disk": 1, "force_n": [1, 0]},
                                            {"segment": "distal", "disk": 9, "force_n": [1, 0]}]})
    with pytest.raises(ScenarioError) as err:
        scenario.check_against(robot)
    assert "contacts.0.segment" in str(err.value) and "contacts.1.disk" in str(err.value)


def test_missing_scenario_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "nope.yaml")


def test_chirp_is_model_13_and_its_rate_is_the_derivative() -> None:
    chirp = ChirpProfile(kind="chirp")
    for t in (0.0, 0.7, 2.5, 5.9):
        phase = 2 * math.pi * (0.01 * t + (0.25 - 0.01) * t * t / (2 * 6.0)) + math.pi / 2
        assert chirp.value_at(t) == pytest.approx(360.0 * math.sin(phase), abs=1e-9)
        lo, hi = max(0.0, t - 1e-6), t + 1e-6
        numeric = (chirp.value_at(hi) - chirp.value_at(lo)) / (hi - lo)
        assert chirp.rate_at(t) == pytest.approx(numeric, rel=1e-4, abs=1e-3)
    assert chirp.value_at(7.0) == chirp.value_at(6.0)  # held after the sweep
    assert chirp.value_at(0.0) == pytest.approx(360.0)  # φ₀ = 90°: starts at the peak


@pytest.mark.parametrize("coupled", [True, False])
def test_start_pose_is_a_static_equilibrium(robot: Robot, coupled: bool) -> None:
    """At the start pose the full model does not accelerate: the coupled mechanism (the
    distal segment rides on the proximal end disk, the default) or each segment on its own
    base (`physics.coupled: false`)."""
    scenario = _scenario("default", physics={"coupled": coupled}, contacts=[
        {"segment": "distal", "disk": 4, "force_n": [20.0, -15.0], "kind": "constant"}])
    sim = SimRobot(robot, scenario, SimWiring())
    q = sim.q0
    theta = np.einsum("pij,pj->pi", sim._capstan_jac, q.numpy())
    tau = torch.as_tensor(sim._torque_at_rest(theta, np.arange(2)))
    assert sim._contact_tensors is not None
    if coupled:
        chain = sim.plant
        assert isinstance(chain, CoupledPlant) and isinstance(chain.inner, ModelPlant)
        acc = chain.inner.acceleration(chain.to_chain(q), chain.to_chain(torch.zeros_like(q)),
                                       chain.to_chain(tau), chain.contacts(sim._contact_tensors))
    else:
        assert isinstance(sim.plant, ModelPlant)
        acc = sim.plant.acceleration(q, torch.zeros_like(q), tau, sim._contact_tensors)
    assert float(acc.abs().max()) < 1e-6
    assert float(q[1].abs().max()) > 0.01  # the distal segment does bend under the contact


def test_coupled_plant_maps_rows_the_same_through_numpy_and_torch(robot: Robot) -> None:
    """The coupled plant's row ↔ chain maps take numpy views for plain CPU tensors (the
    simulated robot's step) and torch operators under autograd: 50 linearized steps with a
    contact, both ways, agree to rounding, and the chain did move."""
    scenario = _scenario("default", contacts=[
        {"segment": "distal", "disk": 4, "force_n": [20.0, -15.0], "kind": "constant"}])
    sim = SimRobot(robot, scenario, SimWiring(), plant="linearized")
    plant = sim.plant
    assert isinstance(plant, CoupledPlant)
    sim._update_contacts(0.5)
    contacts = sim._contact_tensors
    theta = np.einsum("pij,pj->pi", sim._capstan_jac, sim.q0.numpy())
    tau = torch.as_tensor(sim._torque_at_rest(theta, np.arange(2))) + 0.05
    states = {}
    for grad in (False, True):
        q, qd = sim.q0.clone(), torch.zeros_like(sim.q0)
        for _ in range(50):
            if grad:  # autograd: the torch maps (and the plant's torch step)
                q, qd = q.detach().requires_grad_(), qd.detach().requires_grad_()
            q, qd = plant(q, qd, tau, contacts, 0.0025)
        states[grad] = (q.detach().numpy(), qd.detach().numpy())
    for fast, slow in zip(states[False], states[True], strict=True):
        np.testing.assert_allclose(fast, slow, rtol=1e-9, atol=1e-12)
    assert np.abs(states[False][0] - sim.q0.numpy()).max() > 1e-4


def test_coupled_proximal_carries_the_distal_segment(robot: Robot) -> None:
    """Coupled (the default), the proximal segment holds the distal one up: at rest under
    gravity it bends several times more than on its own, the distal shape barely changes."""
    poses = {}
    for coupled in (True, False):
        sim = SimRobot(robot, _scenario("default", physics={"coupled": coupled}, contacts=[]),
                       SimWiring(), plant="linearized")
        poses[coupled] = sim.q0.numpy()
    prox, dist = list(robot.segments).index("proximal"), list(robot.segments).index("distal")
    assert np.abs(poses[True][prox]).max() > 3 * np.abs(poses[False][prox]).max()
    assert np.abs(poses[True][dist] - poses[False][dist]).max() < 0.05 * np.abs(
        poses[False][dist]).max()


# -- the wire, decoded by the production drivers ---------------------------------------------
def _reading_bounds(robot: Robot, name: str, sigma_m: float) -> np.ndarray:
    """Worst-case |error| per reading: half a count of quantization plus 5 σ of noise."""
    seg = robot.segments[name]
    mpc = np.array([e.metres_per_count for e in seg.config.string_encoders])
    a = seg.config.actuation
    rad_per_count = 2 * math.pi / (a.encoder_counts_per_motor_rev * a.gearhead_ratio
                                   * a.pinion_gear_ratio)
    return np.concatenate([0.5 * mpc + 5 * sigma_m, [0.5 * rad_per_count] * 2])


def test_drivers_decode_the_true_shape_within_sensor_noise(robot: Robot) -> None:
    """Full model, starting straight so it sags under gravity: every matched packet set
    solves (seg.sensor.solve) to the q the packets were stamped with, within noise."""
    sigma = 2e-5
    scenario = _scenario(
        "default", duration_s=0.0,
        # each segment on its own base: it sags at once (coupled, the robot first falls as a
        # whole and its shape changes slowly; this test is about the wire, not the mechanism)
        physics={"start": "straight", "coupled": False},
        sensors={"noise": {"string_encoder_m": sigma, "motor_encoder_counts": 0.0,
                           "motor_current_a": 0.0}},
        contacts=[{"segment": "distal", "disk": 4, "force_n": [20.0, -15.0],
                   "kind": "constant"}],
        skin={"force_noise_n": 0.0, "proximity_noise_m": 0.0},
    )
    axes = {"proximal": (0, 1), "distal": (2, 3)}
    matched: list[float] = []
    with Rig(robot, scenario, plant="model") as rig:
        sim = rig.robot_sim

        def check() -> bool:
            rig.poll()
            m = rig.motor.latest()
            samples = {n: d.latest() for n, d in rig.strings.items()}
            if m is None or any(s is None for s in samples.values()):
                return False
            for name, sample in samples.items():
                assert sample is not None
                past = sim.truth_at(sample.sensor_time_us * 1e-6)
                if past is None:
                    continue
                seg = robot.segments[name]
                ideal = seg.sensor.readings(torch.as_tensor(past.q[name])).numpy()
                angles = np.array([m.angle_rad[a] for a in axes[name]])
                bounds = _reading_bounds(robot, name, sigma)
                torques = np.array([m.torque_nm[a] for a in axes[name]])
                if np.any(np.abs(angles - ideal[4:]) > bounds[4:]) or not np.allclose(
                        torques, past.tau_nm[name], rtol=0.0, atol=0.0011 * 1.786):
                    continue  # motor frames from another physics step than this string packet
                decoded = np.concatenate([sample.lengths_m, angles])
                assert np.all(np.abs(decoded - ideal) <= bounds), (name, decoded - ideal)
                q_hat = seg.sensor.solve(torch.as_tensor(decoded)).numpy()
                pinv = np.linalg.pinv(seg.sensor.matrix)
                q_bound = np.abs(pinv) @ bounds
                assert np.all(np.abs(q_hat - past.q[name]) <= q_bound), (name, q_hat - past.q[name])
                if name == "distal" and past.t_s not in matched:
                    matched.append(past.t_s)
            return len(matched) >= 4 and max(matched) >= 0.008

        assert rig.poll_until(check, 12.0), f"matched only {matched}; {sim.status()}"
        truth = sim.truth()
        # the robot really moved between the matched states (sagging from straight)
        first, last = sim.truth_at(0.0), sim.truth_at(max(matched))
        assert first is not None and last is not None
        moved = {n: np.abs(last.q[n] - first.q[n]).max() / np.abs(
            np.linalg.pinv(robot.segments[n].sensor.matrix)
            @ _reading_bounds(robot, n, sigma)).max() for n in ("proximal", "distal")}
        assert max(moved.values()) > 3, moved
        skin = rig.skin.latest()
        assert skin is not None
        assert skin.contact == (False, False, False, True, False, False)  # distal disk 4 → id 3
        assert skin.force_n[3] == pytest.approx(25.0, abs=0.06)  # |[20, −15]|, 0.05 N steps
        assert skin.proximity_m[3] == 0.0 and math.isinf(skin.proximity_m[0])
        motor = rig.motor.latest()
        assert motor is not None and all(s & MotorStatus.ENABLED for s in motor.status)
        status = sim.status()
        assert status["realtime_factor"] < 1.0 and status["physics_lag_s"] > 0.0
        assert status["emitted"]["strings"] > 2 * truth.step  # packets keep coming, held state


# -- commands --------------------------------------------------------------------------------
def _all_quick_stop(motor: CanMotorDriver) -> bool:
    sample = motor.latest()
    return sample is not None and all(s & MotorStatus.QUICK_STOP_ACTIVE for s in sample.status)


def _moving(**extra: Any) -> Scenario:
    """Both distal capstans swinging (linearized plant, real time)."""
    sine = {"kind": "sine", "amplitude": 40.0, "frequency_hz": 1.0}
    return _scenario(None, duration_s=0.0, capstans={"distal": [
        {"angle_deg": sine}, {"angle_deg": {**sine, "phase_deg": 90.0}}]}, **extra)


def test_quick_stop_holds_and_capstan_rates_go_to_zero(robot: Robot) -> None:
    with Rig(robot, _moving()) as rig:
        sim = rig.robot_sim
        assert wait_for(lambda: sim.truth().t_s > 0.2, 3.0)
        rates = sim.truth().capstan_rate_rad_per_s["distal"]
        assert float(np.abs(rates).max()) > 0.3  # it is moving
        port = sim.command_port
        assert port is not None
        with UdpCommandOutput(UdpCommandConfig(target=UdpTarget(port=port))) as out:
            assert out.send_quick_stop(StopReason.CONTACT_DETECTED)
            assert wait_for(lambda: sim.truth().stopped, 1.0)
        t_stop = sim.truth().t_s
        assert sim.truth().stop_cause == "quick_stop:1"
        assert rig.poll_until(lambda: _all_quick_stop(rig.motor), 1.0)

        def still() -> bool:
            tr = sim.truth()
            return all(float(np.abs(r).max()) < 0.02 for r in tr.capstan_rate_rad_per_s.values())

        assert wait_for(still, 3.0), sim.truth().capstan_rate_rad_per_s
        settle_s = sim.truth().t_s - t_stop
        assert settle_s < 1.0, f"capstans took {settle_s:.3f} s of physics to stop"
        held = sim.truth().capstan_angle_rad["distal"].copy()
        time.sleep(0.2)
        assert np.allclose(sim.truth().capstan_angle_rad["distal"], held, atol=0.01)


def test_repeated_quick_stops_under_load_do_not_creep(robot: Robot) -> None:
    """At rest under gravity and a contact, stopping keeps the pose: the hold keeps the torque
    the PD applied, and stops that keep coming (a supervisor repeats them) change nothing."""
    contact = {"segment": "distal", "disk": 4, "force_n": [20.0, -15.0], "kind": "constant"}
    with Rig(robot, _scenario(None, duration_s=0.0, contacts=[contact])) as rig:
        sim = rig.robot_sim
        assert wait_for(lambda: sim.truth().t_s > 0.05, 2.0)
        before = sim.truth().capstan_angle_rad["distal"].copy()
        assert float(np.abs(sim.truth().tau_nm["distal"]).max()) > 0.1  # carrying a load
        port = sim.command_port
        assert port is not None
        with UdpCommandOutput(UdpCommandConfig(target=UdpTarget(port=port))) as out:
            for _ in range(15):
                out.send_quick_stop(StopReason.FORCE_LIMIT)
                time.sleep(0.02)
        assert sim.truth().stopped and sim.status()["commands"]["QuickStop"] == 15
        after = sim.truth().capstan_angle_rad["distal"]
        np.testing.assert_allclose(after, before, atol=2e-3)


def test_compliance_yields_along_the_contact_force(robot: Robot) -> None:
    contact = {"segment": "distal", "disk": 4, "force_n": [20.0, -15.0], "kind": "constant"}
    scenario = _scenario(None, duration_s=0.0, contacts=[contact])
    with Rig(robot, scenario) as rig:
        sim = rig.robot_sim
        seg = robot.segments["distal"]
        s4 = seg.config.disks[3].s_m
        q_before = torch.as_tensor(sim.truth().q["distal"])
        frames = seg.frames_at(q_before, s4)
        force_base = frames.rotation[0, 0].numpy() @ np.array([20.0, -15.0, 0.0])
        direction = force_base / np.linalg.norm(force_base)
        p_before = frames.position[0, 0].numpy()
        command = ComplianceMode(True, virtual_mass_kg=0.5, damping_ns_per_m=200.0,
                                 stiffness_n_per_m=0.0, direction=tuple(direction),
                                 segment=2, disk=4)
        with CanCommandOutput(CanCommandConfig(bus=rig.bus)) as out:
            assert out.send_compliance(command)
            assert wait_for(lambda: sim.truth().compliant, 1.0)
        t0 = sim.truth().t_s
        assert wait_for(lambda: sim.truth().t_s > t0 + 0.4, 3.0)
        q_after = torch.as_tensor(sim.truth().q["distal"])
        p_after = seg.frames_at(q_after, s4).position[0, 0].numpy()
        moved = p_after - p_before
        along = float(moved @ direction)
        assert along > 0.005, f"yielded only {along * 1e3:.2f} mm along the force"
        assert sim.status()["commands"]["ComplianceMode"] == 1


def test_heartbeat_watchdog_stops_when_heartbeats_stop(robot: Robot) -> None:
    with Rig(robot, _moving(heartbeat_timeout_s=0.3)) as rig:
        sim = rig.robot_sim
        port = sim.command_port
        assert port is not None
        with UdpCommandOutput(UdpCommandConfig(target=UdpTarget(port=port))) as out:
            t_end = time.monotonic() + 0.6
            while time.monotonic() < t_end:
                out.send_heartbeat(1)
                time.sleep(0.01)
            out.send_heartbeat(1)
            t_last = time.monotonic()
            assert not sim.truth().stopped
        assert wait_for(lambda: sim.truth().stopped, 3.0)
        waited = time.monotonic() - t_last
        assert 0.25 < waited < 2.0, waited
        assert sim.truth().stop_cause == "heartbeat_timeout"


# -- stream faults ---------------------------------------------------------------------------
def test_dropout_scenario_makes_the_string_driver_stale(robot: Robot) -> None:
    with Rig(robot, load_scenario(SCENARIOS / "dropout.yaml")) as rig:
        sim = rig.robot_sim
        assert rig.poll_until(lambda: all(d.latest() is not None for d in rig.strings.values())
                              and not rig.strings["distal"].is_stale(limit_s=0.05), 2.0)
        assert rig.poll_until(lambda: sim.truth().t_s > 1.1, 3.0)
        rig.poll()
        for name, driver in rig.strings.items():
            assert driver.is_stale(limit_s=0.05), name
            sample = driver.latest()
            assert sample is not None and sample.sensor_time_us < 1_000_000
        assert not rig.motor.is_stale(limit_s=0.05)  # the other streams keep coming
        assert not rig.skin.is_stale(limit_s=0.05)


def test_packet_loss_shows_as_sequence_gaps(robot: Robot) -> None:
    lossy = {"loss_probability": 0.2}
    scenario = _scenario(None, duration_s=0.0, seed=7,
                         streams={"strings": lossy, "motor": lossy, "skin": lossy})
    with Rig(robot, scenario) as rig:
        sim = rig.robot_sim
        assert rig.poll_until(lambda: sim.status()["emitted"]["strings"] > 300, 3.0)
        time.sleep(0.01)
        rig.poll()
        emitted = sim.status()["emitted"]
        gaps = sum(d.counters.sequence_gaps for d in rig.strings.values())
        # every loss but those after the newest received packet shows as a gap
        assert 0.9 * emitted["strings_lost"] - 4 <= gaps <= emitted["strings_lost"]
        assert emitted["strings_lost"] > 0.1 * emitted["strings"]
        assert rig.motor.counters.sequence_gaps > 0
        assert rig.skin.counters.sequence_gaps > 0
        assert all(d.counters.malformed == 0 for d in rig.strings.values())


def test_skin_faults_disagree_with_the_contact(robot: Robot) -> None:
    scenario = _scenario(
        "skin_disagree", duration_s=0.0,
        contacts=[{"segment": "distal", "disk": 4, "force_n": [20.0, -15.0], "kind": "constant"},
                  {"segment": "distal", "disk": 6, "force_n": [0.0, 8.0], "kind": "step",
                   "start_s": 0.3}],
        skin={"force_noise_n": 0.0, "proximity_noise_m": 0.0, "faults": [
            {"segment": "distal", "disk": 4, "mode": "stuck_off"},
            {"segment": "distal", "disk": 2, "mode": "stuck_on", "stuck_force_n": 12.0},
            {"segment": "proximal", "disk": 1, "mode": "sensor_fault"}]})
    with Rig(robot, scenario) as rig:
        sim = rig.robot_sim
        assert rig.poll_until(lambda: rig.skin.latest() is not None
                              and sim.truth().t_s > 0.05, 2.0)
        skin = rig.skin.latest()
        assert skin is not None
        assert skin.contact == (False, True, False, False, False, False)
        assert skin.force_n[1] == pytest.approx(12.0, abs=0.05) and skin.force_n[3] == 0.0
        # the end disk's obstacle is approaching: proximity falls before the contact at 0.3 s
        assert 0.0 < skin.proximity_m[5] < 0.3
        assert [c.disk for c in sim.truth().contacts] == [4]  # truth knows the real contact
        # proximal disk 1 is wire id 6 on the reference wiring; the skin driver here reads
        # ids 0..5 only, so read its fault bit with a driver configured for it
        with CanSkinDriver(CanSkinConfig(bus=rig.bus, disks=(6,))) as proximal:
            assert wait_for(lambda: (proximal.poll(), proximal.latest())[1] is not None, 1.0)
            state = proximal.latest()
            assert state is not None and state.disks[0] is not None
            assert state.disks[0].sensor_fault
        assert rig.poll_until(lambda: sim.truth().t_s > 0.35, 2.0)

        def end_disk_touched() -> bool:
            latest = rig.skin.latest()
            return latest is not None and latest.contact[5]

        assert rig.poll_until(end_disk_touched, 0.5)


# -- as its own process ----------------------------------------------------------------------
class SimProcess(JsonLinesProcess):
    """``python -m crguard.drivers.sim.robot`` as a child process."""

    def __init__(self, *args: str) -> None:
        super().__init__([sys.executable, "-m", "crguard.drivers.sim.robot", "--robot",
                          str(ROBOT_FILE), "--plant", "linearized", "--status-interval-s", "0.25",
                          *args], "simrobot")

    def close(self) -> None:
        self.stop()


@pytest.fixture
def sim_process() -> Iterator[Any]:
    started: list[SimProcess] = []

    def start(*args: str) -> SimProcess:
        p = SimProcess(*args)
        started.append(p)
        return p

    yield start
    for p in started:
        p.close()




def test_runs_as_its_own_process(sim_process: Any) -> None:
    """Strings over loopback UDP from a subprocess that runs the dropout scenario to its end."""
    with UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0)) as first:
        port = first.bound_address[1]
        proc = sim_process("--scenario", str(SCENARIOS / "dropout.yaml"), "--duration-s", "1.2",
                           "--strings-port", f"distal={port}", "--command-port", "0")
        ready = proc.wait_event(lambda e: e["event"] == "ready", 20.0, first.poll)
        assert ready["command_port"] > 0 and ready["strings"] == {"distal": port}
        done = proc.wait_event(lambda e: e["event"] == "done", 20.0, first.poll)
        assert proc.proc.wait(5) == 0
        first.poll()
    assert any(e["event"] == "status" for e in proc.events)
    assert done["t_physics_s"] == pytest.approx(1.2) and done["error"] is None
    assert first.counters.accepted > 100
    sample = first.latest()
    assert sample is not None and sample.sensor_time_us < 1_000_000  # dropout from 1 s on


def _multicast_bus_config() -> CanBusConfig:
    """A udp_multicast bus on a fresh port, or skip (saying why) if it cannot work here."""
    config: CanBusConfig = multicast_bus_config_or_skip(MULTICAST_GROUP,
                                                        "cross-process simrobot CAN test")
    return config


def test_process_obeys_a_can_quick_stop_and_goes_stale_when_killed(sim_process: Any) -> None:
    bus = _multicast_bus_config()
    proc = sim_process("--scenario", str(SCENARIOS / "default.yaml"), "--duration-s", "0",
                       "--strings-port", "0", "--command-port", "-1",
                       "--can-interface", "udp_multicast", "--can-channel", bus.channel,
                       "--can-bus-kwargs", json.dumps(bus.bus_kwargs))
    with CanMotorDriver(CanMotorConfig(bus=bus)) as motor, \
            CanCommandOutput(CanCommandConfig(bus=bus)) as out:
        proc.wait_event(lambda e: e["event"] == "ready", 20.0, motor.poll)
        assert wait_for(lambda: (motor.poll(), not motor.is_stale(limit_s=0.05))[1], 5.0)
        assert out.send_quick_stop(StopReason.OPERATOR)
        assert wait_for(lambda: (motor.poll(), _all_quick_stop(motor))[1], 2.0)
        proc.wait_event(lambda e: e["event"] == "status" and e["stopped"], 3.0, motor.poll)
        proc.proc.kill()
        proc.proc.wait(5)
        assert wait_for(lambda: (motor.poll(), motor.is_stale(limit_s=0.05))[1], 2.0)
    stopped = [e for e in proc.events if e["event"] == "status" and e["stopped"]]
    assert stopped[0]["stop_cause"] == "quick_stop:4"


def test_default_wiring_matches_the_drivers_defaults(robot: Robot) -> None:
    wiring = SimWiring.default_for(robot, 47801, CanBusConfig(), command_bind_port=47802)
    assert wiring.strings["distal"].port == UdpStringEncoderConfig().bind_port
    assert wiring.strings["proximal"].port == 47811
    assert wiring.command_bind_port == UdpCommandConfig().target.port
    assert wiring.motor_axes == {"proximal": (0, 1), "distal": (2, 3)}
    assert CanMotorConfig().axes == (0, 1, 2, 3)
    assert wiring.skin_disks["distal"] == CanSkinConfig().disks
    assert wiring.skin_disks["proximal"] == tuple(range(6, 12))


def test_cli_refuses_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--scenario", str(SCENARIOS / "default.yaml"), "--strings-port", "x=y"])
    assert exit_info.value.code == 2
    assert "--strings-port" in capsys.readouterr().err
    assert main(["--scenario", str(SCENARIOS / "nope.yaml")]) == 2
    assert "does not exist" in capsys.readouterr().err


# -- plant steppers --------------------------------------------------------------------------
def test_model_plant_rk4_matches_the_segments_rk4_step(robot: Robot) -> None:
    params = robot.stacked_params(["proximal", "distal"])
    plant = ModelPlant(params, "rk4")
    gen = torch.Generator().manual_seed(3)
    q = 0.3 * torch.randn(2, 6, generator=gen, dtype=torch.float64)
    qd = torch.randn(2, 6, generator=gen, dtype=torch.float64)
    tau = torch.tensor([[0.5, -0.2], [1.0, 0.3]], dtype=torch.float64)
    contacts = Contacts(torch.tensor([[0.2133], [0.32]], dtype=torch.float64),
                        torch.tensor([[[20.0, -15.0, 0, 0, 0, 0]], [[0, 5.0, 0, 0, 0, 0]]],
                                     dtype=torch.float64))
    q1, qd1 = plant(q, qd, tau, contacts, 1e-3)
    q2, qd2, _ = rk4_step(params, q, qd, 0.0, 1e-3, lambda t: tau, lambda t: contacts)
    assert torch.allclose(q1, q2, rtol=0, atol=1e-12)
    assert torch.allclose(qd1, qd2, rtol=0, atol=1e-10)


def test_evaluator_forward_drops_into_the_model_plant(robot: Robot) -> None:
    params = robot.stacked_params(["proximal", "distal"])
    evaluator = Evaluator(params, 2, compile=False, forward=True)
    fast = ModelPlant(params, forward=EvaluatorForward(evaluator))
    reference = ModelPlant(params)
    q = torch.full((2, 6), 0.1, dtype=torch.float64)
    qd = torch.full((2, 6), 0.2, dtype=torch.float64)
    tau = torch.tensor([[0.5, -0.2], [1.0, 0.3]], dtype=torch.float64)
    contacts = Contacts(torch.tensor([[0.2133], [0.32]], dtype=torch.float64),
                        torch.tensor([[[20.0, -15.0, 0, 0, 0, 0]], [[0, 5.0, 0, 0, 0, 0]]],
                                     dtype=torch.float64))
    q1, qd1 = fast(q, qd, tau, contacts, 1e-3)
    q2, qd2 = reference(q, qd, tau, contacts, 1e-3)
    assert torch.allclose(qd1, qd2, rtol=1e-9, atol=1e-9)
    assert torch.allclose(q1, q2, rtol=1e-12, atol=1e-12)


def _run_physics(robot: Robot, steps: int) -> dict[str, np.ndarray]:
    scenario = _scenario(None, duration_s=steps * 1e-3, physics={"start": "straight"},
                         contacts=[{"segment": "distal", "disk": 4, "force_n": [20.0, -15.0],
                                    "kind": "constant"}])
    with SimRobot(robot, scenario, SimWiring()) as sim:  # no wires: physics only
        assert sim.wait_finished(30.0)
        truth = sim.truth()
    assert truth.step == steps and truth.finished
    return truth.q


def test_physics_is_deterministic(robot: Robot) -> None:
    first, second = _run_physics(robot, 3), _run_physics(robot, 3)
    for name in first:
        np.testing.assert_array_equal(first[name], second[name])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_physics_on_cuda_matches_cpu(robot: Robot) -> None:
    cuda_robot = load_robot(ROBOT_FILE, device="cuda")
    cpu, gpu = _run_physics(robot, 3), _run_physics(cuda_robot, 3)
    for name in cpu:
        np.testing.assert_allclose(gpu[name], cpu[name], rtol=0, atol=1e-9)
