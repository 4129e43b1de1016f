"""The Model Q CLI: one clear message and exit code 2 for a bad port or argument; status and gait on the
emulated bus."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hand.driver import xm430
from hand.emulator.bus import BusEmulator
from hand.modelq.__main__ import main
from hand.modelq.description import load_description

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(60)
def test_missing_port_is_one_message_and_exit_2(capsys):
    assert main(["--port", "/dev/qgait-no-such-port", "status"]) == 2
    err = capsys.readouterr().err
    assert "/dev/qgait-no-such-port does not exist" in err and "--port" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


@pytest.mark.timeout(60)
def test_missing_port_through_the_module_entry_point():
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "hand.modelq", "--port", "/dev/qgait-no-such-port", "home"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=50)
    assert proc.returncode == 2
    assert "/dev/qgait-no-such-port" in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stdout == ""


@pytest.mark.timeout(60)
def test_bad_arguments_exit_2(capsys, tmp_path):
    assert main(["--port", "/dev/null", "gait", "trans_x", "5"]) == 2
    assert "trans_x" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["--port", "/dev/null", "gait", "rot_z", "thirty"])
    assert info.value.code == 2
    assert main(["--port", "/dev/null", "--params", str(tmp_path / "none.toml"), "status"]) == 2
    assert "none.toml" in capsys.readouterr().err


@pytest.mark.timeout(60)
def test_unreachable_servo_is_exit_2_naming_it(capsys):
    with BusEmulator(ids=(1, 3, 4)) as emu:
        assert main(["--port", emu.path, "status"]) == 2
    err = capsys.readouterr().err
    assert "servo 2" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.timeout(60)
def test_status_prints_every_servo(capsys):
    with BusEmulator(seed=0) as emu:
        assert main(["--port", emu.path, "status"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 5
    assert lines[2].split()[:5] == ["2", "rotary", "2048", "1422..2674", "0.500"]
    assert all(line.endswith("none") for line in lines[1:])
    assert all(line.split()[7:9] == ["off", "off"] for line in lines[1:])  # torque and watchdog as they were


@pytest.mark.timeout(60)
def test_gait_rot_z_30_degrees_turns_the_rotary(capsys):
    desc = load_description()
    with BusEmulator(seed=0, time_scale=4.0, baudrate=1_000_000) as emu:
        assert main(["--port", emu.path, "--baud", "1000000", "gait", "rot_z", "30"]) == 0
        # from 0 deg: normalized (30 + 55) / 110 = 0.77273 -> 1422 + 0.77273 x 1252 = 2389.5 ticks
        assert emu.settle()
        assert abs(emu.servos[2].get(xm430.PRESENT_POSITION) - 2389.5) <= desc.servo.position_tolerance_ticks + 1
        assert emu.servos[2].get(xm430.TORQUE_ENABLE) == 1  # default safe state: hold
    out = capsys.readouterr().out
    assert out.startswith("rot_z: ")
    # achieved is measured from the rotary's Present Position: within the position tolerance of the 30 deg asked
    rot = desc.actuators[2]
    tol_rad = (desc.servo.position_tolerance_ticks + 1) / (rot.encoder_max - rot.encoder_min) * (
        desc.gait.rotary_max_rad - desc.gait.rotary_min_rad)
    achieved = float(out.split("achieved ")[1].split()[0])
    assert abs(achieved - 0.5236) <= tol_rad + 1e-4
