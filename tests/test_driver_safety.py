"""The driver's safety promises (issue 14, item 3), each against the servo-bus emulator.

No test here measures a duration: motion is awaited on events (positions, registers) with generous timeouts, and
the Bus Watchdog's expiry is driven by a fake clock where the test is in-process.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hand.driver import protocol2 as p2
from hand.driver import xm430
from hand.driver.dynamixel import DynamixelHand
from hand.emulator.bus import BusEmulator
from hand.faults import CommunicationFault, OverheatFault, WatchdogEvent
from hand.modelq.__main__ import main
from hand.modelq.description import DEFAULT_PARAMS_PATH, load_description
from hand.modelq.gaits import GaitState, plan_action

REPO = Path(__file__).resolve().parents[1]
IDS = (1, 2, 3, 4)
WRITES = {p2.WRITE, p2.REG_WRITE, p2.ACTION, p2.SYNC_WRITE, p2.BULK_WRITE, p2.FACTORY_RESET, p2.REBOOT, p2.CLEAR}
pytestmark = pytest.mark.timeout(120)


def wait_until(predicate, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


def set_position(emu: BusEmulator, servo_id: int, ticks: float) -> None:
    with emu._lock:
        s = emu.servos[servo_id]
        s.position = s.trajectory = float(ticks)
        s.set(xm430.GOAL_POSITION, round(ticks))
        s.profile = None
    emu.settle()


def instructions(emu: BusEmulator, since: int = 0) -> set[int]:
    return {pkt.instruction for pkt in list(emu.packet_log)[since:]}


def params_with(tmp_path: Path, **changes: str) -> Path:
    """A copy of the parameter file with the value of each ``key = value`` line replaced."""
    text = DEFAULT_PARAMS_PATH.read_text()
    for key, value in changes.items():
        text, n = re.subn(rf"(?m)^{key} = [^#\n]*", f"{key} = {value} ", text)
        assert n == 1, key
    path = tmp_path / "params.toml"
    path.write_text(text)
    return path


def cli(*args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "hand.modelq", *args], cwd=REPO, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


# ---------------------------------------------------------------------------- status is read-only


def test_status_only_reads_shows_every_servo_and_leaves_torque_as_it_is(capsys):
    with BusEmulator(seed=0) as emu:
        with emu._lock:
            emu.servos[2].set(xm430.TORQUE_ENABLE, 1)
        set_position(emu, 1, 3950)  # outside the pair's 900..3800: status must still show it
        emu.set_hardware_error(3, 1 << 5)  # overload: its own shutdown turns its torque off
        assert main(["--port", emu.path, "status"]) == 0
        assert instructions(emu) <= {p2.PING, p2.READ, p2.SYNC_READ}  # not one write packet of any kind
        assert emu.servos[2].get(xm430.TORQUE_ENABLE) == 1 and emu.servos[1].get(xm430.TORQUE_ENABLE) == 0
        assert emu.servos[1].get(xm430.PRESENT_POSITION) == 3950
    rows = {line.split()[0]: line for line in capsys.readouterr().out.strip().splitlines()[1:]}
    assert set(rows) == {"1", "2", "3", "4"}
    assert "3950" in rows["1"] and "OUTSIDE RANGE" in rows["1"]
    assert rows["2"].split()[7] == "on" and rows["3"].endswith("overload error")


def test_status_lists_a_silent_servo_and_exits_2(capsys):
    with BusEmulator(seed=0) as emu:
        emu.remove_servo(4)
        assert main(["--port", emu.path, "status"]) == 2
    captured = capsys.readouterr()
    rows = captured.out.strip().splitlines()[1:]
    assert len(rows) == 4 and rows[3].split()[:2] == ["4", "finger_4"] and rows[3].endswith("no reply")
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: no answer from servo 4 (finger_4)") and emu.path in err[0]


# ---------------------------------------------------------------------------- range, configure, baud


def test_a_servo_outside_its_range_at_connect_is_refused_and_never_moved(capsys):
    with BusEmulator(seed=0) as emu:
        set_position(emu, 1, 3950)
        before = len(emu.packet_log)
        assert main(["--port", emu.path, "grasp"]) == 2
        assert not instructions(emu, before) & WRITES
        assert emu.servos[1].get(xm430.PRESENT_POSITION) == 3950 and emu.goal_log(1) == []
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "servo 1 (pair)" in err[0] and "3950 ticks" in err[0] and "900..3800" in err[0]


def test_configure_writes_eeprom_only_where_it_differs_and_motion_keeps_torque(capsys):
    with BusEmulator(seed=0, time_scale=4.0) as emu:
        assert main(["--port", emu.path, "configure"]) == 0
        assert "operating_mode 3 -> 5" in capsys.readouterr().out
        before = len(emu.packet_log)
        assert main(["--port", emu.path, "configure"]) == 0
        assert "nothing written" in capsys.readouterr().out
        assert not instructions(emu, before) & WRITES
        assert main(["--port", emu.path, "grasp"]) == 0
        assert all(emu.servos[i].get(xm430.TORQUE_ENABLE) == 1 for i in IDS)  # hold: left holding
        before = len(emu.packet_log)
        assert main(["--port", emu.path, "open"]) == 0
        torque_writes = [pkt for pkt in list(emu.packet_log)[before:]
                         if pkt.instruction == p2.WRITE and p2.from_le(pkt.params[:2]) == xm430.TORQUE_ENABLE.address]
        assert torque_writes == []  # no torque drop between two commands
        eeprom = [pkt for pkt in list(emu.packet_log)[before:]
                  if pkt.instruction == p2.WRITE and p2.from_le(pkt.params[:2]) < xm430.TORQUE_ENABLE.address]
        assert eeprom == []


def test_configure_moves_the_servos_to_the_configured_baud_rate(capsys):
    with BusEmulator(seed=0) as emu:  # servos at the factory 57600
        assert main(["--port", emu.path, "--baud", "1000000", "status"]) == 2
        assert main(["--port", emu.path, "--baud", "1000000", "configure"]) == 0
        assert "baud rate 57600 -> 1000000" in capsys.readouterr().out
        assert all(emu.servos[i].get(xm430.BAUD_RATE) == 3 for i in IDS)
        assert main(["--port", emu.path, "--baud", "1000000", "status"]) == 0


# ---------------------------------------------------------------------------- faults and safe states


def test_overheating_turns_that_servo_off_holds_the_others_and_rearms_the_watchdog():
    desc = load_description()
    with BusEmulator(seed=0, time_scale=4.0) as emu, DynamixelHand(desc, emu.path) as hand:
        emu.set_temperature(3, 72.0)  # above our 70 C, below the servo's own 80 C
        with pytest.raises(OverheatFault) as info:
            hand.read_state()
        msg = str(info.value)
        assert "servo 3 (finger_3) is at 72 C" in msg and "servo 3 (finger_3) torque off" in msg
        for i in (1, 2, 4):
            assert f"servo {i} ({desc.actuators[i].name}) held at" in msg
        assert emu.settle()
        assert emu.servos[3].get(xm430.TORQUE_ENABLE) == 0
        for i in (1, 2, 4):
            s = emu.servos[i]
            assert s.get(xm430.TORQUE_ENABLE) == 1
            assert abs(s.get(xm430.GOAL_POSITION) - s.get(xm430.PRESENT_POSITION)) <= 2
            assert s.get(xm430.BUS_WATCHDOG) == 15  # re-armed after the fault


def test_a_servo_lost_mid_motion_holds_the_others_where_they_are_now():
    desc = load_description()
    with BusEmulator(seed=0, time_scale=1.0) as emu, DynamixelHand(desc, emu.path) as hand:
        hand.send({2: 0.95, 1: 0.8}, duration_s=3.0)
        assert wait_until(lambda: hand.read_state().actuators[2].ticks > 2100)  # polling keeps the watchdog fed
        emu.remove_servo(3)
        with pytest.raises(CommunicationFault) as info:
            hand.wait_until_reached(10.0)
        msg = str(info.value)
        assert "servo 3 (finger_3) no reply (state unknown)" in msg and "servo 2 (rotary) held at" in msg
        assert emu.settle()
        for i in (1, 2, 4):  # goal = the position read after the fault, not a stale one
            s = emu.servos[i]
            assert abs(s.get(xm430.GOAL_POSITION) - s.get(xm430.PRESENT_POSITION)) <= 2
        assert emu.servos[2].get(xm430.GOAL_POSITION) < desc.actuators[2].to_ticks(0.95) - 50


def test_a_tripped_bus_watchdog_is_rearmed_and_reported():
    now = [1000.0]
    desc = load_description()
    with BusEmulator(seed=0, clock=lambda: now[0]) as emu, DynamixelHand(desc, emu.path) as hand:
        assert all(emu.servos[i].get(xm430.BUS_WATCHDOG) == 15 for i in IDS)  # armed while torque is on
        now[0] += 5.0  # the host seems silent for 5 s
        assert wait_until(lambda: all(emu.servos[i].get(xm430.BUS_WATCHDOG) == -1 for i in IDS))
        hand.read_state()
        assert sorted(e.servo_id for e in hand.events if isinstance(e, WatchdogEvent)) == list(IDS)
        assert all(emu.servos[i].get(xm430.BUS_WATCHDOG) == 15 for i in IDS)
        hand.send({2: 0.6})  # goals are writable again
        assert hand.wait_until_reached(20.0)


def test_waypoint_durations_become_time_based_profiles(capsys):
    desc = load_description()
    plan = plan_action(type("A", (), {"mode": "rot_z", "step": math.radians(30.0)})(), GaitState(), desc.gait)
    with BusEmulator(seed=0, time_scale=4.0) as emu:
        assert main(["--port", emu.path, "gait", "rot_z", "30"]) == 0
        spans = []
        for pkt in emu.packet_log:
            if pkt.instruction == p2.SYNC_WRITE and p2.from_le(pkt.params[:2]) == xm430.PROFILE_ACCELERATION.address:
                body = pkt.params[4:]
                for k in range(0, len(body), 13):
                    if body[k] == 2:
                        accel, span = p2.from_le(body[k + 1:k + 5]), p2.from_le(body[k + 5:k + 9])
                        spans.append((accel, span))
        assert all(emu.servos[i].get(xm430.DRIVE_MODE) == xm430.DRIVE_MODE_TIME_BASED_PROFILE for i in IDS)
    planned = [round(w.duration_s * 1000) for w in plan.waypoints]
    moving = [s for s in spans if s[1] > 0]  # the holds (span 0) aside, one profile per planned waypoint
    assert [s[1] for s in moving] == planned
    assert all(a == int(s * 0.2) for a, s in moving)  # profile_ramp_fraction 0.2 of each span


def test_blocked_servo_is_reported_and_achieved_is_measured(capsys):
    with BusEmulator(seed=0, time_scale=4.0) as emu:
        emu.block(2, 2200.0)  # the rotary cannot pass 2200 ticks (goal 2389.5)
        assert main(["--port", emu.path, "gait", "rot_z", "30"]) == 1
    out = capsys.readouterr().out
    achieved = float(out.split("achieved ")[1].split()[0])
    # (2200 - 2048) / 1252 x 110 deg = 13.4 deg = 0.233 rad, not the planned 0.5236
    assert achieved == pytest.approx(math.radians((2200 - 2048) / 1252 * 110), abs=0.02)
    assert "servo 2 (rotary)" in out and ("overload:" in out or "blocked:" in out)


def test_blocked_finger_mid_gait_is_reported(capsys):
    with BusEmulator(seed=0, time_scale=4.0) as emu:
        emu.block(3, 1900.0)  # finger 3 cannot open below 1900 (its clear posture is 1675)
        assert main(["--port", emu.path, "gait", "rot_z", "30"]) == 1
    out = capsys.readouterr().out
    assert any("servo 3 (finger_3)" in line and ("overload:" in line or "blocked:" in line)
               for line in out.splitlines())


# ---------------------------------------------------------------------------- signals and a killed host


@pytest.mark.parametrize("safe_state", ["hold", "torque_off"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_signals_apply_the_safe_state(tmp_path, sig, safe_state):
    params = params_with(tmp_path, rot_speed_rad_s="0.1")  # 30 deg over 5 s: still moving when signalled
    with BusEmulator(seed=0) as emu:
        proc = cli("--port", emu.path, "--params", str(params), "--safe-state", safe_state, "gait", "rot_z", "30")
        try:
            assert wait_until(lambda: emu.servos[2].get(xm430.PRESENT_POSITION) > 2060, 60.0), proc.poll()
            proc.send_signal(sig)
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 128 + sig
        lines = err.strip().splitlines()
        assert len(lines) == 1 and f"interrupted by {signal.Signals(sig).name}" in lines[0], err
        assert emu.settle()
        for i in IDS:
            s = emu.servos[i]
            if safe_state == "torque_off":
                assert "torque off" in lines[0] and s.get(xm430.TORQUE_ENABLE) == 0
            else:
                assert "held at" in lines[0] and s.get(xm430.TORQUE_ENABLE) == 1
                assert abs(s.get(xm430.GOAL_POSITION) - s.get(xm430.PRESENT_POSITION)) <= 2
        assert emu.servos[2].get(xm430.PRESENT_POSITION) < 2380  # stopped short of the 2389 goal


def test_kill_9_of_the_host_stops_the_servos_through_the_bus_watchdog(tmp_path):
    params = params_with(tmp_path, rot_speed_rad_s="0.1")
    with BusEmulator(seed=0) as emu:
        proc = cli("--port", emu.path, "--params", str(params), "gait", "rot_z", "30")
        try:
            assert wait_until(lambda: emu.servos[2].get(xm430.PRESENT_POSITION) > 2060, 60.0), proc.poll()
            proc.kill()  # SIGKILL: no handler, no safe state from the host
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert wait_until(lambda: all(emu.servos[i].get(xm430.BUS_WATCHDOG) == -1 for i in IDS), 30.0)
        s = emu.servos[2]
        assert s.get(xm430.GOAL_POSITION) == s.get(xm430.PRESENT_POSITION) < 2380  # stopped where it was


# ---------------------------------------------------------------------------- CLI inputs (issue 18, items 7, 18)


def test_implausible_temperature_limit_and_malformed_params_are_refused(tmp_path, capsys):
    hot = params_with(tmp_path, temperature_limit_c="1000.0")
    assert main(["--port", "/dev/null", "--params", str(hot), "status"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(hot) in err[0] and "temperature_limit_c" in err[0]
    bad = tmp_path / "bad.toml"
    bad.write_text("[servo\nbaudrate = 57600\n")
    assert main(["--port", "/dev/null", "--params", str(bad), "status"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(bad) in err[0]


def test_huge_steps_are_refused_at_once_and_negative_steps_are_numbers(capsys):
    for step in ("1e9", "-1e9", "400"):
        assert main(["--port", "/dev/qgait-no-such-port", "gait", "rot_z", step]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "too large for one action" in err[0]
    desc = load_description()
    with BusEmulator(seed=0, time_scale=4.0) as emu:
        assert main(["--port", emu.path, "gait", "rot_z", "-30"]) == 0
        # (-30 + 55) / 110 x 1252 + 1422 = 1706.5 ticks
        assert abs(emu.servos[2].get(xm430.PRESENT_POSITION) - 1706.5) <= desc.servo.position_tolerance_ticks + 1
