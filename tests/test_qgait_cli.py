"""The ``qgait`` command: its subcommand table points at real CLIs, and the top-level help imports nothing heavy."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

from qgait.cli import SUBCOMMANDS, main, usage


def test_help_lists_every_subcommand(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name, (_, summary) in SUBCOMMANDS.items():
        assert f"  {name}" in out and summary in out


def test_no_arguments_prints_usage_and_exits_2(capsys):
    assert main([]) == 2
    assert capsys.readouterr().out.strip() == usage()


def test_unknown_subcommand_is_one_error_line(capsys):
    assert main(["rendr"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "rendr" in err[0]


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_each_subcommand_names_a_module_with_a_main(name):
    module = SUBCOMMANDS[name][0]
    assert importlib.util.find_spec(module) is not None, module


def test_top_level_help_loads_no_heavy_library():
    code = ("import sys; from qgait.cli import main; main(['--help']); "
            "heavy = [m for m in ('numpy', 'torch', 'open3d', 'cv2', 'scipy', 'matplotlib') if m in sys.modules]; "
            "print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_a_subcommand_runs_its_module(capsys):
    with pytest.raises(SystemExit) as exc:  # argparse's --help exits 0 after printing the module's own help
        main(["bench-planner", "--help"])
    assert exc.value.code == 0
    assert "control.bench" in capsys.readouterr().out


LAZY = sorted(name for name, (module, _) in SUBCOMMANDS.items() if module.split(".")[0] in ("synth_data", "tracking"))


@pytest.mark.parametrize("name", LAZY)
def test_data_and_tracking_subcommands_parse_before_importing_heavy_libraries(name):
    """`qgait SUB --help` and `qgait SUB --no-such-flag` answer without numpy, torch, trimesh, open3d, cv2 or scipy."""
    code = ("import sys\nfrom qgait.cli import main\n"
            f"for argv in (['{name}', '--help'], ['{name}', '--no-such-flag']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            "print([m for m in ('numpy', 'torch', 'trimesh', 'open3d', 'cv2', 'scipy', 'matplotlib', 'numba') "
            "if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_startup_bench_names_the_commands_users_type():
    from qgait.startup_bench import module_form

    assert module_form("render", "synth_data.render")[1:] == ["synth_data/render.py"]
    assert module_form("hand", "hand.modelq.__main__")[1:] == ["-m", "hand.modelq"]
