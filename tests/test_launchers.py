"""Sweeps beyond the in-process launchers: hydra-submitit-launcher (``submitit_local``) and
hydra-ray-launcher (a Ray head started here on the loopback address), a failed job reported
whichever launcher ran it, and ``svflash sweep-report`` reading their jobs."""
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from svflash.commands.run import (
    FAILURES_DIR,
    SWEEP_FAILURES,
    SWEEP_FOLDER,
    absolute_path_override,
    ray_head_problem,
    ray_needs_no_store_size,
    sweep_arguments,
)

RAY = str(Path(sys.executable).parent / "ray") if (Path(sys.executable).parent / "ray").is_file() else "ray"
RUN = ("progress=false", "pipeline.max_iterations=1", "geometry=none", "init.target_vertices=2000")


def run_cli(*arguments, cwd=None, env=None):
    return subprocess.run([sys.executable, "-m", "svflash.cli", *arguments], capture_output=True, text=True,
                          timeout=600, cwd=cwd, env=env)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def error_lines(stderr: str) -> list:
    return [line for line in stderr.splitlines() if line.startswith("svflash: error:")]


def finished_jobs(sweep: Path) -> list:
    return sorted(job.name for job in sweep.iterdir() if (job / "metrics.json").is_file())


def check_sweep_with_one_failed_job(result, sweep: Path):
    """Job 0 (a missing start mesh) failed and is reported in one line; job 1 finished; the
    failures folder is gone; sweep-report lists both jobs."""
    assert result.returncode == 2, result.stderr[-3000:]
    assert "Traceback" not in result.stderr
    lines = error_lines(result.stderr)
    assert lines and lines[-1].startswith("svflash: error: 1 sweep jobs failed (the others ran): job 0"), lines
    assert "nope.ply: mesh file not found" in lines[-1]
    assert [name[:2] for name in finished_jobs(sweep)] == ["1_"], list(sweep.iterdir())
    assert not (sweep / FAILURES_DIR).exists()
    report = run_cli("sweep-report", str(sweep), f"json={sweep / 'report.json'}")
    assert report.returncode == 0, report.stderr[-2000:]
    summary = json.loads((sweep / "report.json").read_text())
    rows = sorted(summary["rows"], key=lambda row: row[0])
    assert summary["columns"][:2] == ["job", "status"] and [row[0] for row in rows] == [0, 1]
    assert rows[0][1] != "ok" and rows[1][1] == "ok"     # the failed job is listed with why it has no metrics


def test_submitit_local_sweep_runs_and_reports(tmp_path, synthetic_capture):
    """Relative output= and init.path, started in a folder whose name has a comma and a space: the
    jobs run in other processes and still land in ./sweep and find ./start.ply."""
    folder = tmp_path / "my runs, 1"
    folder.mkdir()
    shutil.copy(synthetic_capture / "mesh.ply", folder / "start.ply")
    result = run_cli("run", "-m", f"capture={synthetic_capture}", "output=sweep", *RUN,
                     "init.path=nope.ply,start.ply", "hydra/launcher=submitit_local", cwd=folder)
    check_sweep_with_one_failed_job(result, folder / "sweep")
    assert (folder / "sweep" / ".submitit").is_dir()   # submitit's own logs, per job


@pytest.fixture()
def ray_head():
    """A Ray head on 127.0.0.1 (token authentication, its own temp folder), stopped afterwards.
    Yields ``(address, environment)``: the environment carries the token every client needs."""
    environment = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32),
                   "RAY_USAGE_STATS_ENABLED": "0"}
    port, temp = free_port(), tempfile.mkdtemp(prefix="ray")
    start = subprocess.run([RAY, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
                            "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
                            f"--temp-dir={temp}"], capture_output=True, text=True, timeout=180, env=environment)
    assert start.returncode == 0, start.stderr[-3000:]
    try:
        yield f"127.0.0.1:{port}", environment
    finally:
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=120, env=environment)
        shutil.rmtree(temp, ignore_errors=True)


def test_ray_sweep_on_a_loopback_head(tmp_path, synthetic_capture, ray_head):
    address, environment = ray_head
    shutil.copy(synthetic_capture / "mesh.ply", tmp_path / "start.ply")
    result = run_cli("run", "-m", f"capture={synthetic_capture}", "output=sweep", *RUN,
                     "init.path=nope.ply,start.ply", "hydra/launcher=ray", f"hydra.launcher.ray.init.address={address}",
                     cwd=tmp_path, env=environment)
    check_sweep_with_one_failed_job(result, tmp_path / "sweep")


def test_ray_head_that_does_not_answer_is_one_line_before_any_job(tmp_path, synthetic_capture):
    port = free_port()
    result = run_cli("run", "-m", f"capture={synthetic_capture}", f"output={tmp_path / 'sweep'}", *RUN,
                     "brdf.num_basis=1,2", "hydra/launcher=ray", f"hydra.launcher.ray.init.address=127.0.0.1:{port}")
    assert result.returncode == 2
    assert error_lines(result.stderr) == [
        f"svflash: error: hydra.launcher.ray.init.address=127.0.0.1:{port}: no Ray head answers there (Connection "
        f"refused); start one (`ray start --head --port={port}`) or give the head's address"]
    assert not (tmp_path / "sweep").exists()


def test_sweep_paths_become_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert absolute_path_override("output=sweep") == f"output='{tmp_path / 'sweep'}'"
    assert absolute_path_override("capture=/data/cap") == "capture=/data/cap"
    assert absolute_path_override("capture=a,b") == "capture=a,b"          # a sweep over captures: left as is
    assert absolute_path_override("init.path=start.ply") == "init.path=start.ply"   # relative to the capture
    from hydra.core.override_parser.overrides_parser import OverridesParser

    quoted = absolute_path_override("json='out dir/s,1.json'")   # as hydra_override passes such a path on
    assert OverridesParser.create().parse_override(quoted).value() == str(tmp_path / "out dir/s,1.json")


def test_the_failures_token_reaches_every_job_and_ray_gets_no_store_size_for_a_cluster(monkeypatch, tmp_path):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.chdir(tmp_path)
    basic = OmegaConf.create({"_target_": "hydra._internal.core_plugins.basic_launcher.BasicLauncher"})
    ray = OmegaConf.create({"_target_": "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher",
                            "ray": {"init": {"address": None}, "remote": {}}})
    arguments = sweep_arguments(["-m", "output=/o", "brdf.num_basis=1,2"], "abc", basic)
    assert arguments == ["-m", "output=/o", "brdf.num_basis=1,2", f"++hydra.job.env_set.{SWEEP_FAILURES}=abc",
                         f"++hydra.job.env_set.{SWEEP_FOLDER}='{tmp_path}'"]
    assert not ray_needs_no_store_size(basic) and not ray_needs_no_store_size(ray)   # Ray starts its own
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.5:6379")
    assert ray_needs_no_store_size(ray)
    assert sweep_arguments([], "t", ray)[-1] == "++hydra.launcher.ray.init.object_store_memory=null"
    ray.ray.init.object_store_memory = 10 ** 8
    assert not ray_needs_no_store_size(ray)                                    # the user's size stays
    assert ray_head_problem(basic) is None
    monkeypatch.setenv("RAY_ADDRESS", "auto")
    assert ray_head_problem(ray) is None                                       # Ray finds it itself


def test_slurm_example_config_composes_to_the_submitit_slurm_launcher():
    """The documented SLURM sweep (configs/experiment/basis_sweep_slurm.yaml): the launcher, the
    resources it asks for, and the basis values of the paper's ablation."""
    from svflash.commands.run import _sweep_hydra
    from svflash.config import compose_run, register_configs

    register_configs()
    overrides = ["+experiment=basis_sweep_slurm", "capture=/shared/cap", "output=/shared/out"]
    cfg = compose_run(overrides, with_hydra=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert cfg.hydra.sweeper.params["brdf.num_basis"] == "1,2,3,5,7,9,13"
    assert launcher.timeout_min > 0 and launcher.cpus_per_task >= 1 and launcher.mem_gb >= 1
    # an experiment that sets hydra.mode sweeps without -m (its failed jobs are counted, as with -m)
    assert _sweep_hydra([], overrides) is not None
    assert _sweep_hydra([], ["+experiment=basis_sweep", *overrides[1:]]) is not None
    assert _sweep_hydra([], overrides[1:]) is None


FAKE_SLURM = Path(__file__).resolve().parent / "fake_slurm"   # sbatch, srun, sacct stand-ins


def test_slurm_example_sweep_runs_through_submitit_on_a_stand_in_slurm(tmp_path, synthetic_capture):
    """The example config end to end through submitit's SLURM executor (batch script, array job,
    pickled jobs and results) with sbatch/srun/sacct replaced by tests/fake_slurm (no cluster
    here): the basis values cut to two, one of them failing."""
    shutil.copy(synthetic_capture / "mesh.ply", tmp_path / "start.ply")
    environment = {**os.environ, "PATH": f"{FAKE_SLURM}{os.pathsep}{os.environ['PATH']}",
                   "FAKE_SLURM_STATE": str(tmp_path / "slurm_state")}
    result = run_cli("run", "+experiment=basis_sweep_slurm", f"capture={synthetic_capture}", "output=sweep", *RUN,
                     "hydra.sweeper.params={brdf.num_basis:'1'}", "init.path=nope.ply,start.ply",
                     "hydra.launcher.cpus_per_task=1", cwd=tmp_path, env=environment)
    check_sweep_with_one_failed_job(result, tmp_path / "sweep")
    script = next((tmp_path / "sweep" / ".submitit").glob("*/*_submission.sh")).read_text()
    assert "#SBATCH --array=0-1%2" in script and "#SBATCH --time=240" in script   # two jobs, both at once
