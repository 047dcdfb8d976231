import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

from svflash import registry
from svflash.registry import RegistryError, register
from svflash.stage import Stage

REPO = Path(__file__).resolve().parents[1]


def make_stage(doc="A test stage."):
    class Dummy(Stage):
        @dataclass
        class Config:
            value: int = 1

        def __call__(self, capture, state):
            return state

    Dummy.__doc__ = doc
    return Dummy


def test_builtin_stages_are_found_through_entry_points():
    registry.discover()
    names = {(s.kind, s.name): s.distribution for s in registry.list_stages()}
    assert names[("init", "mesh")] == "svflash"
    assert names[("observe", "pyrender")] == "svflash"


def test_duplicate_name_is_an_error_naming_both_sources():
    first = make_stage()
    second = make_stage()
    second.__module__ = "someone_else.stages"
    register("weights", "duplicate_test")(first)
    register("weights", "duplicate_test")(second)
    try:
        with pytest.raises(RegistryError) as error:
            registry.get_stage("weights", "duplicate_test")
        assert "runtime (" in str(error.value) and "someone_else.stages" in str(error.value)
        assert "registered twice" in str(error.value)
        # other names keep working
        assert registry.get_stage("init", "mesh").name == "mesh"
    finally:
        registry._stages.pop(("weights", "duplicate_test"), None)
        registry._conflicts.pop(("weights", "duplicate_test"), None)


def test_unknown_stage_lists_available_ones():
    with pytest.raises(RegistryError, match="available for init: .*mesh"):
        registry.get_stage("init", "no_such_stage")


def test_register_refuses_bad_kind_and_missing_config():
    with pytest.raises(RegistryError, match="unknown stage kind"):
        register("shading", "x")
    class NoConfig(Stage):
        def __call__(self, capture, state):
            return state
    with pytest.raises(RegistryError, match="Config"):
        register("brdf", "no_config")(NoConfig)


def _fake_distribution(root: Path, name: str, entry_points: str, modules: dict) -> None:
    """A minimal installed distribution (dist-info + modules) under ``root`` for sys.path."""
    info = root / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))
    for module, source in modules.items():
        (root / f"{module}.py").write_text(textwrap.dedent(source))


def test_broken_plugin_is_reported_by_name_and_others_still_work(tmp_path):
    _fake_distribution(tmp_path, "broken_plugin", """
        [svflash.plugins]
        broken = broken_stages
        """, {"broken_stages": "import not_a_real_module_xyz\n"})
    import os
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    result = subprocess.run([sys.executable, "-m", "svflash.cli", "plugins"], capture_output=True, text=True,
                            env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "plugin 'broken' from broken_plugin failed to load" in result.stdout
    assert "not_a_real_module_xyz" in result.stdout
    rows = [line.split()[:3] for line in result.stdout.splitlines() if line.strip()]
    assert ["observe", "pyrender", "svflash"] in rows


def test_discovery_is_lazy():
    code = ("import sys, svflash, svflash.registry, svflash.cli; "
            "print(any(m.startswith('svflash_plugins') for m in sys.modules), 'torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.stdout.split() == ["False", "False"], result.stdout + result.stderr


@pytest.mark.parametrize("command", ["run", "render", "synth", "plugins", "export", "report", "check", "calibrate",
                                     "masks"])
def test_a_command_module_imports_no_torch_or_hydra(command):
    """A command checks its arguments before anything heavy is imported: a mistake is refused in
    a fraction of a second (`svflash export foo=1` took 2.7 s when its module imported torch)."""
    code = (f"import sys, svflash.commands.{command}; "
            "print(*[name in sys.modules for name in ('torch', 'hydra', 'omegaconf')])")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.stdout.split() == ["False", "False", "False"], result.stdout + result.stderr


def test_a_stage_module_imported_before_discovery_keeps_its_distribution():
    """A script (or another stage) that imports a built-in stage module directly registers it
    outside any entry point; discovery then attributes it to its distribution, not `runtime`."""
    code = ("import svflash_plugins.init_mesh; from svflash import registry; "
            "print({(s.kind, s.name): s.distribution for s in registry.list_stages()}[('init', 'mesh')])")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "svflash"
