"""The virtual lab: its config, the PLUS-style tracker stream (devices, rigid poses, line of
sight in both PLUS modes, v2 only after the client spoke v2, keep-alives), the calibration a user
would have, and the loop run against it.

Every server listens on 127.0.0.1, port 0; every wait is bounded."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from trackloop.calibration.io import read_calibration
from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.hardware.igtl import Message, Status, Transform, encode_request
from trackloop.hardware.robot_link import IgtlRobot, RobotLinkConfig
from trackloop.hardware.transport import IgtlStream, connect
from trackloop.hardware.virtual_lab import (
    CalibrationErrorSettings,
    RobotServerSettings,
    SceneSettings,
    TrackerServerSettings,
    VirtualLab,
    VirtualLabConfig,
    calibration_error_pose,
    lab_scene,
    load_config,
)
from trackloop.models import tracker as trk
from trackloop.targeting import Decision, StopRule, TargetingLoop

from conftest import pose_error

DEVICES = ("ToolToTracker", "ReferenceToTracker", "TargetToTracker")


def config(faces_away: bool = False, **tracker: Any) -> VirtualLabConfig:
    return VirtualLabConfig(
        scene=SceneSettings(drf_faces_away=faces_away, seed=3),
        calibration_error=CalibrationErrorSettings(4.0, (0.0, 1.0, 1.0), (0.5, 0.0, 0.0)),
        tracker_server=TrackerServerSettings(**{"port": 0, "rate_hz": 100.0, **tracker}),
        robot_server=RobotServerSettings(port=0, rate_hz=100.0, move_duration_s=0.01),
    )


@pytest.fixture
def lab() -> Iterator[VirtualLab]:
    with VirtualLab(config()) as lab:
        yield lab


def collect(stream: IgtlStream, seconds: float) -> list[Message]:
    got: list[Message] = []
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        m = stream.read_message(left)
        if m is not None:
            got.append(m)
    return got


def latest(msgs: list[Message], device: str) -> Message:
    return [m for m in msgs if m.device == device][-1]


def robot_link(lab: VirtualLab) -> IgtlRobot:
    return IgtlRobot(RobotLinkConfig(port=lab.robot_port, ack_timeout_s=0.5, move_timeout_s=2.0))


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------


def test_config_defaults():
    c = VirtualLabConfig()
    assert c.host == "127.0.0.1"
    assert (c.tracker_server.port, c.robot_server.port) == (18944, 18945)
    assert c.tracker_server.send_valid_only and c.tracker_server.keepalive_s == 0.25
    assert VirtualLabConfig.from_mapping({}) == c
    assert c.to_dict()["scene"]["target_offset_mm"] == (0.0, 0.0, 2.0)


@pytest.mark.parametrize(
    ("data", "start"),
    [
        ({"hots": "x"}, "lab.toml: hots: unknown setting, expected one of host, scene"),
        ({"scene": {"robott": 1}}, "lab.toml: scene.robott: unknown setting"),
        ({"scene": {"robot": "ur5"}}, "lab.toml: scene.robot: expected one of lwr4plus"),
        ({"scene": {"seed": -1}}, "lab.toml: scene.seed: expected a whole number"),
        ({"scene": {"drf_faces_away": 1}}, "lab.toml: scene.drf_faces_away: expected true or"),
        ({"scene": {"target_offset_mm": [0, 0]}}, "lab.toml: scene.target_offset_mm: expected"),
        ({"scene": 3}, "lab.toml: scene: expected a table of settings"),
        ({"calibration_error": {"axis": [0, 0, 0]}}, "lab.toml: calibration_error.axis: expected"),
        ({"calibration_error": {"angle_deg": 200}}, "lab.toml: calibration_error.angle_deg: expec"),
        ({"tracker_server": {"port": 70000}}, "lab.toml: tracker_server.port: expected a whole"),
        ({"tracker_server": {"rate_hz": 0}}, "lab.toml: tracker_server.rate_hz: expected a number"),
        ({"tracker_server": {"tool_name": "x" * 21}}, "lab.toml: tracker_server.tool_name: expec"),
        ({"robot_server": {"rate_hz": 5}}, "lab.toml: robot_server.rate_hz: expected at least 10"),
        ({"robot_server": {"port": 18944}}, "lab.toml: robot_server.port: expected a port other"),
    ],
)
def test_config_errors_are_one_line_naming_the_key(data, start):
    with pytest.raises(InputError) as e:
        VirtualLabConfig.from_mapping(data, "lab.toml")
    assert str(e.value).startswith(start), str(e.value)
    assert "\n" not in str(e.value)


def test_config_file_is_read_and_its_errors_name_the_file(tmp_path: Path):
    good = tmp_path / "lab.toml"
    good.write_text('[scene]\nseed = 7\n[calibration_error]\nangle_deg = 2.5\n', encoding="utf-8")
    c = load_config(good)
    assert c.scene.seed == 7 and c.calibration_error.angle_deg == 2.5
    bad = tmp_path / "bad.json"
    bad.write_text('{"robot_server": {"move_duration_s": -1}}', encoding="utf-8")
    with pytest.raises(InputError, match=r"bad.json: robot_server.move_duration_s: expected"):
        load_config(bad)


def test_example_config_is_valid():
    example = Path(__file__).resolve().parents[2] / "examples" / "virtual-lab.toml"
    c = load_config(example)
    assert c == VirtualLabConfig()  # the example spells out every default


def test_lab_refuses_a_remote_host_unless_allowed():
    with pytest.raises(InputError, match="not a loopback address"):
        VirtualLab(VirtualLabConfig(host="0.0.0.0"))


# ---------------------------------------------------------------------------------------------
# The tracker stream
# ---------------------------------------------------------------------------------------------


def test_tracker_stream_sends_tool_reference_and_target_as_plus_does(lab):
    with connect("127.0.0.1", lab.tracker_port) as s:
        t0 = time.time()
        msgs = collect(s, 0.3)
    poses = [m for m in msgs if m.type == "TRANSFORM"]
    assert {m.device for m in poses} == set(DEVICES)
    assert len(poses) >= 3 * 15  # about 100 Hz
    for m in poses:
        assert isinstance(m.content, Transform) and m.content.finite
        assert float(tf.rigidity_error(m.content.matrix)) < 1e-5  # rigid after float32
        assert m.version == 1 and not m.metadata  # the client never spoke v2
        assert abs(m.timestamp - t0) < 2.0  # UTC seconds
    target = latest(poses, "TargetToTracker").content
    assert isinstance(target, Transform)
    assert np.allclose(target.matrix, lab.T_tracker_target, atol=1e-3)  # noise-free
    for device, truth, tol_mm in (
        ("ReferenceToTracker", lab.scene.T_tracker_basedrf, 0.5),
        ("ToolToTracker", lab.true_T_tracker_tool(), 0.5),
    ):
        c = latest(poses, device).content
        assert isinstance(c, Transform)
        mm, deg = pose_error(c.matrix, truth)
        assert 0 < mm[0] < tol_mm and deg[0] < 1.0  # measured, with marker noise
    # the tool DRF is X away from the TCP, the target is where the tool should end
    assert not np.allclose(lab.T_tracker_target, lab.true_T_tracker_tool(), atol=1.0)


@pytest.mark.parametrize("send_valid_only", [True, False])
def test_an_invisible_drf_in_both_plus_modes(send_valid_only):
    with VirtualLab(config(True, send_valid_only=send_valid_only)) as lab:
        with robot_link(lab) as robot:
            robot.move(lab.scene.T_base_tcp_target)  # the tool DRF now faces away
        m = trk.measure(lab.scene.tracker, lab.scene.tool_drf, lab.true_T_tracker_tool(),
                        np.random.default_rng(0))
        assert trk.Reason(int(m.reason)) is trk.Reason.NOT_VISIBLE
        with connect("127.0.0.1", lab.tracker_port) as s:
            v1 = collect(s, 0.2)
            s.send(encode_request("GET_STATUS", "", time.time(), version=2))
            v2 = [m for m in collect(s, 0.3) if m.version == 2]
    seen1 = {m.device for m in v1 if m.type == "TRANSFORM"}
    seen2 = {m.device for m in v2 if m.type == "TRANSFORM"}
    if send_valid_only:  # not sent at all
        assert seen1 == seen2 == {"ReferenceToTracker", "TargetToTracker"}
        return
    assert seen1 == seen2 == set(DEVICES)
    tool1 = latest(v1, "ToolToTracker")
    assert isinstance(tool1.content, Transform)
    assert np.array_equal(tool1.content.matrix, np.eye(4)) and tool1.transform_status is None
    tool2, ref2 = latest(v2, "ToolToTracker"), latest(v2, "ReferenceToTracker")
    assert isinstance(tool2.content, Transform)
    assert np.array_equal(tool2.content.matrix, np.eye(4))
    assert tool2.transform_status == "OUT_OF_VIEW" and ref2.transform_status == "OK"
    assert any(m.type == "STATUS" for m in v2)  # the answer to GET_STATUS


def test_idle_links_get_empty_status_keepalives():
    with (
        VirtualLab(config(rate_hz=2.0, keepalive_s=0.1)) as lab,
        connect("127.0.0.1", lab.tracker_port) as s,
    ):
        msgs = collect(s, 0.7)
    keep = [m for m in msgs if m.type == "STATUS"]
    assert len(keep) >= 3
    assert all(m.device == "" and isinstance(m.content, Status) and m.content.ok for m in keep)
    assert sum(m.type == "TRANSFORM" for m in msgs) <= 3 * 2


# ---------------------------------------------------------------------------------------------
# The calibration a user would have, and the loop against the lab
# ---------------------------------------------------------------------------------------------


def test_simulated_calibration_is_n_inverse_x_and_reads_back(tmp_path: Path):
    cfg = config()
    N = calibration_error_pose(cfg.calibration_error)
    X = lab_scene(cfg.scene).T_tcp_tool
    mm, deg = pose_error(N, np.eye(4))
    assert abs(deg[0] - 4.0) < 1e-9 and abs(mm[0] - 0.5) < 1e-12
    with VirtualLab(cfg) as lab:
        cal = lab.calibration()
        path = lab.write_calibration(tmp_path / "cal.json", source="test")
    assert np.allclose(cal.T_tcp_tool, tf.compose(tf.inverse(N), X), atol=1e-12)
    back = read_calibration(path)
    assert np.array_equal(back.calibration.T_tcp_tool, cal.T_tcp_tool)
    assert np.array_equal(back.calibration.T_basedrf_base, lab.scene.T_basedrf_base)
    assert back.calibration.n_samples == 0 and "simulated" in back.calibration.warnings[0]
    assert back.source == "test"


@pytest.mark.parametrize("faces_away", [False, True])
def test_loop_against_the_lab_converges_or_loses_the_drf_as_it_turns_away(faces_away):
    with VirtualLab(config(faces_away)) as lab, robot_link(lab) as robot:
        tracker = trk.TwinTracker(lab.scene.tracker, lab.scene.tool_drf, lab.true_T_tracker_tool,
                                  np.random.default_rng(1), frames=100)
        res = TargetingLoop(lab.T_tcp_tool_est, StopRule(max_iterations=20)).run(
            robot, tracker, lab.T_tracker_target
        )
    if faces_away:
        assert res.stop_reason is Decision.NO_MEASUREMENT and res.iterations >= 1
    else:
        assert res.converged and res.final_mm < 0.8, (res.stop_reason, res.message)
