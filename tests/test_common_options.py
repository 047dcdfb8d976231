"""`progress=` and `json=` mean the same on every command: each command's options take them,
progress=false switches the bars off for that command only, and json=FILE gets a summary."""
from __future__ import annotations

import json

import pytest

from svflash.cli import main
from svflash.config import parse_options
from svflash.progress import is_enabled, set_enabled


def schemas():
    """command -> (options dataclass, the arguments it needs besides progress and json)."""
    from svflash.check import CheckOptions
    from svflash.commands.calibrate import CalibrateOptions
    from svflash.commands.export import ExportOptions
    from svflash.commands.masks import MasksOptions
    from svflash.commands.plugins import PluginsOptions
    from svflash.commands.render import RenderOptions
    from svflash.commands.report import ReportOptions, SweepReportOptions
    from svflash.synth import SynthOptions

    return {"render": (RenderOptions, ["result=r", "turntable=1", "out={tmp}/render"]),
            "export": (ExportOptions, ["result=r", "out={tmp}/export"]),
            "check": (CheckOptions, ["capture=c"]),
            "calibrate": (CalibrateOptions, []),
            "synth": (SynthOptions, ["out={tmp}/synth"]),
            "plugins": (PluginsOptions, []),
            "report": (ReportOptions, ["result=r"]),
            "sweep-report": (SweepReportOptions, ["dir=d"]),
            "masks": (MasksOptions, ["capture=c"])}


def test_the_table_covers_every_command():
    """Every command but run (whose keys are the run config's) has its options above, and the
    command table and the handler table name the same commands, each handler importable."""
    from svflash.commands import COMMANDS, HANDLERS, handler

    assert set(schemas()) == set(COMMANDS) - {"run"}
    assert set(HANDLERS) == set(COMMANDS)
    assert all(callable(handler(name)) for name in COMMANDS)


@pytest.fixture(autouse=True)
def bars_back_on():
    yield
    set_enabled(True)


@pytest.mark.parametrize("command", list(schemas()))
def test_every_commands_options_take_progress_and_json(command, tmp_path):
    schema, needed = schemas()[command]
    summary = tmp_path / "summary.json"
    options = parse_options(schema, [a.format(tmp=tmp_path) for a in needed] + ["progress=false", f"json={summary}"],
                            command)
    assert options.progress is False and options.json == str(summary)
    assert not is_enabled()  # parse_options applies progress= for the command
    assert parse_options(schema, [a.format(tmp=tmp_path) for a in needed], command).progress is True
    assert is_enabled()


def test_run_takes_them_too_and_its_fingerprint_ignores_json(synthetic_capture, tmp_path):
    from svflash.config import validate_run_overrides
    from svflash.io.capture import plan_capture
    from svflash.pipeline import fingerprint_difference, run_fingerprint

    first, = validate_run_overrides([f"capture={synthetic_capture}", f"output={tmp_path / 'out'}",
                                     "progress=false", f"json={tmp_path / 'run.json'}"])
    assert first.progress is False and first.json == str(tmp_path / "run.json")
    plain, = validate_run_overrides([f"capture={synthetic_capture}", f"output={tmp_path / 'out'}"])
    plan = plan_capture(synthetic_capture)
    assert fingerprint_difference(run_fingerprint(first, plan), run_fingerprint(plain, plan)) is None


def test_a_json_path_that_cannot_be_written_is_one_line_naming_the_key(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["plugins", f"json={blocker / 'x.json'}"]) == 2
    error = capsys.readouterr().err
    assert "json" in error and len(error.strip().splitlines()) == 1


def test_json_summaries_are_written_and_progress_is_per_command(synthetic_capture, finished_run, tmp_path, capsys):
    """A cheap invocation of each command with json=FILE writes FILE (run, report, sweep-report
    and export have theirs tested with their commands); progress=false leaves stderr without
    bars and the next command has them again."""
    from svflash.calibrate.synthetic import SceneOptions, make_calibration_set

    make_calibration_set(tmp_path / "boards", num_photos=3, focal=800.0, options=SceneOptions(balls=False),
                         tilt_degrees=40, seed=1)
    invocations = {
        "plugins": [],
        "check": [f"capture={synthetic_capture}"],
        "synth": [f"out={tmp_path / 'synth'}", "num_photos=2", "resolution=16", "subdivisions=1"],
        "calibrate": [f"checkerboard={tmp_path / 'boards'}", f"out={tmp_path / 'flash.yaml'}"],
        "render": [f"result={finished_run}", "turntable=1", "resolution=16", "samples=2", "gif=false", "png=false",
                   f"out={tmp_path / 'render'}"],
    }
    for command, arguments in invocations.items():
        summary = tmp_path / f"{command}.json"
        capsys.readouterr()
        code = main([command, *arguments, "progress=false", f"json={summary}"])
        error = capsys.readouterr().err
        assert code == 0, (command, error)
        assert isinstance(json.loads(summary.read_text()), dict), command
        assert "it/s]" not in error and "%|" not in error, (command, error)
        assert is_enabled(), command  # progress=false held for that command only
    assert len(json.loads((tmp_path / "render.json").read_text())["images"]) == 1
    assert json.loads((tmp_path / "synth.json").read_text())["photos"] == 2
    assert main(["check", f"capture={synthetic_capture}"]) == 0
    assert "%|" in capsys.readouterr().err  # the bars are on by default


def test_api_run_writes_the_json_summary_too(synthetic_capture, finished_run, tmp_path):
    """`svflash.api.run(..., ["json=FILE"])` writes what `svflash run json=FILE` writes (it used to
    accept json= and write nothing). On a finished run, so nothing is recomputed."""
    from support import FINISHED_RUN_OVERRIDES

    from svflash.api import run

    arguments = [f"capture={synthetic_capture}", f"output={finished_run}", *FINISHED_RUN_OVERRIDES]
    run(synthetic_capture, finished_run, FINISHED_RUN_OVERRIDES + [f"json={tmp_path / 'api.json'}"])
    assert main(["run", *arguments, f"json={tmp_path / 'cli.json'}"]) == 0
    from_api, from_cli = (json.loads((tmp_path / name).read_text()) for name in ("api.json", "cli.json"))
    assert from_api == from_cli
    assert from_api["output"] == str(finished_run.resolve()) and "test_rmse" in json.dumps(from_api)
