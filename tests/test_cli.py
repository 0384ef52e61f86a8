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


def test_gaft_study_has_a_flag_for_every_key_of_the_study_file_and_no_other():
    """``gaft study``'s flags are written out by hand (each with its help and its "unset" value): they must name
    exactly the keys of the study file's dataclasses, so that a key added to one is not missing from the other."""
    from dataclasses import fields, is_dataclass

    from jsonargparse import ArgumentParser

    from gaft.commands.study import RUN_FLAGS, add_arguments
    from gaft.pipelines.study.schema import SLURM_KEYS, STEP_KINDS
    from gaft.pipelines.study.spec import StudyFile

    parser = ArgumentParser()
    add_arguments(parser)
    flags = {action.dest for action in parser._actions if action.dest not in ("help", "print_config")}
    keys = set()
    for top in fields(StudyFile):
        nested = top.default_factory() if callable(top.default_factory) else None
        if is_dataclass(nested):
            keys |= {f"{top.name}.{inner.name}" for inner in fields(nested)}
        elif top.name == "overrides":
            keys |= {f"overrides.{kind}" for kind in STEP_KINDS}
        elif top.name == "slurm":
            keys |= {"slurm.cluster"} | {f"slurm.{key}" for key in SLURM_KEYS} | {f"slurm.{k}" for k in STEP_KINDS}
        else:
            keys.add(top.name)
    assert flags - set(RUN_FLAGS) == keys
    assert set(RUN_FLAGS) - {"config"} <= flags  # --config is added by the command runner
