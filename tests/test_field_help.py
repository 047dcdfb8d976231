"""Config fields' help: `svflash plugins KIND/NAME` describes one stage, `svflash run --help`
adds every key of the run config and of the selected stages."""
import json
import subprocess
import sys
from dataclasses import dataclass

import pytest

from svflash import registry
from svflash.cli import main
from svflash.fieldhelp import field_docs, format_field_docs


def flat(text: str) -> str:
    return " ".join(text.split())


@pytest.mark.parametrize("selection", ["geometry/nehab", "nehab", "geometry=nehab"])
def test_plugins_name_shows_the_config_keys_and_the_contract(capsys, selection):
    assert main(["plugins", selection]) == 0
    out = capsys.readouterr().out
    assert out.startswith("geometry/nehab  (from svflash (svflash_plugins.geometry_nehab))")
    assert "geometry.position_weight: float = 0.03  (between 1e-06 and 1.0)" in out
    assert "geometry.solver: str = direct  (one of direct|cg)" in out
    assert "geometry.silhouettes: bool = false\n" in out
    cls = registry.get_stage("geometry", "nehab")
    for doc in field_docs(cls.Config, "geometry"):
        assert f"{doc.key}: {doc.type} = {doc.default}" in out and flat(doc.help) in flat(out)
    assert "contract of a geometry stage" in out and "observations: None (dropped" in out


def test_plugins_name_writes_the_description_as_json(tmp_path):
    assert main(["plugins", "brdf/basis", f"json={tmp_path / 'basis.json'}", "progress=false"]) == 0
    summary = json.loads((tmp_path / "basis.json").read_text())
    assert (summary["kind"], summary["name"], summary["distribution"]) == ("brdf", "basis", "svflash")
    keys = {entry["key"]: entry for entry in summary["config"]}
    assert keys["brdf.num_basis"] == {"key": "brdf.num_basis", "type": "int", "default": "9",
                                      "allowed": "between 1 and 64", "help": "number of basis BRDFs B (the sweep key)"}
    assert summary["contract"]["produces"] == ["basis", "weights", "brdf_model"]


@pytest.mark.parametrize("arguments, said", [
    (["nosuchstage"], "no stage named 'nosuchstage'; stages: init/auto"),
    (["geometry/nosuch"], "no stage geometry=nosuch; available for geometry: nehab, poisson"),
    (["colour/nehab"], "unknown stage kind 'colour'"),
    (["nehab", "poisson"], "describes one stage at a time, got nehab, poisson"),
])
def test_plugins_name_errors_are_one_line(capsys, arguments, said):
    assert main(["plugins", *arguments]) == 2
    error = capsys.readouterr().err
    assert said in error and error.count("\n") == 1, error


def test_a_name_two_kinds_share_must_be_given_with_its_kind(capsys):
    base = registry_stage_base()
    for kind in ("weights", "normals"):
        registry.register(kind, "twin_help_test")(type(f"Twin{kind}", (base,), {}))
    try:
        assert main(["plugins", "twin_help_test"]) == 2
        assert "give one of weights/twin_help_test, normals/twin_help_test" in capsys.readouterr().err
        assert main(["plugins", "normals/twin_help_test"]) == 0
        assert "normals.value: int = 1  (between 0 and 9)" in capsys.readouterr().out
    finally:
        for kind in ("weights", "normals"):
            registry._stages.pop((kind, "twin_help_test"), None)


def registry_stage_base():
    from svflash.config import value_range
    from svflash.stage import Stage

    class Base(Stage):
        """A stage for the help tests."""

        @dataclass
        class Config:
            value: int = value_range(1, 0, 9, help="a number")

        def __call__(self, capture, state):
            return state

    return Base


def test_field_docs_expand_nested_configs_and_wrap_help():
    from svflash.config import RunConfig

    keys = [doc.key for doc in field_docs(RunConfig, skip=registry.KINDS)]
    assert keys[:2] == ["capture", "output"] and "pipeline.max_iterations" in keys and "init" not in keys
    lines = format_field_docs(RunConfig, skip=registry.KINDS, width=60)
    assert "  pipeline.keep: str = best  (one of best|last)" in lines
    assert all(len(line) <= 60 for line in lines if line.startswith("      "))


def test_run_help_shows_the_selected_stages_keys():
    done = subprocess.run([sys.executable, "-m", "svflash.cli", "run", "--help", "geometry=poisson", "normals=none"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    out = done.stdout
    assert "== Configuration groups ==" in out  # Hydra's own help comes first
    ours = out[out.index("== Config keys (svflash) =="):]
    assert "pipeline.patience: int = 1  (between 1 and 100)" in ours
    assert "geometry=poisson: New mesh by screened Poisson" in ours and "normals=none: this kind is skipped" in ours
    assert "geometry.depth: int = 9  (between 6 and 12)\n      octree depth (the paper: 9-10)" in ours
    assert "geometry.position_weight" not in ours  # nehab is not selected
    assert "brdf.num_basis: int = 9  (between 1 and 64)" in ours  # the default brdf=free_diffuse


def test_every_built_in_stage_key_has_help():
    """`svflash plugins KIND/NAME` and `svflash run --help` show every key's meaning: no field of a
    built-in stage's config is without its help text (a trailing comment is not shown). The
    stages are found in the svflash_plugins modules themselves, not the (test-mutable) registry."""
    import dataclasses
    import importlib
    import pkgutil

    import svflash_plugins
    from svflash.stage import Stage

    stages = {}
    for module_info in pkgutil.iter_modules(svflash_plugins.__path__):
        module = importlib.import_module(f"svflash_plugins.{module_info.name}")
        stages.update({value.__qualname__: value for value in vars(module).values()
                       if isinstance(value, type) and issubclass(value, Stage) and value is not Stage
                       and value.__module__ == module.__name__
                       and dataclasses.is_dataclass(getattr(value, "Config", None))})
    assert len(stages) >= 10
    missing = [f"{name}.{item.name}" for name, cls in stages.items() for item in dataclasses.fields(cls.Config)
               if not item.metadata.get("help")]
    assert not missing, missing
