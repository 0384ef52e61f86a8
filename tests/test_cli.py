import subprocess
import sys

from gaft.cli import main


def test_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("fit", "validate", "test", "predict"):
        assert f"  {command} " in out
    from gaft.commands import discover

    for command in discover():
        assert f"  {command} " in out


def test_unknown_command(capsys):
    assert main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err


def test_console_script_runs():
    result = subprocess.run([sys.executable, "-m", "gaft", "--help"], capture_output=True, text=True, check=True)
    assert "usage: gaft COMMAND" in result.stdout
