"""The layering of the README's developer section: the library (svflash/ below the commands,
and the built-in stages in plugins/) never imports a command module (``svflash.commands.*``)
or the dispatcher (``svflash.cli``), at module level or inside a function."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMAND_MODULES = ("svflash.commands", "svflash.cli")


def imported_modules(source: str, package: str) -> list:
    """Every module an ``import`` or ``from ... import`` of ``source`` names (relative imports
    resolved against ``package``, the dotted package of the file), and every string constant that
    names a module of svflash (what ``importlib.import_module("svflash....")`` would import)."""
    names = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.startswith("svflash."):
            names.append(node.value.split(":")[0])
        elif isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            names += [base] + [f"{base}.{alias.name}" for alias in node.names]
    return names


def is_command(module: str) -> bool:
    return any(module == name or module.startswith(name + ".") for name in COMMAND_MODULES)


def library_files() -> list:
    files = sorted((ROOT / "svflash").rglob("*.py")) + sorted((ROOT / "plugins").rglob("*.py"))
    commands = ROOT / "svflash" / "commands"
    return [f for f in files if commands not in f.parents and f != ROOT / "svflash" / "cli.py"]


def test_the_check_sees_a_command_import():
    assert is_command("svflash.commands.run")
    assert not is_command("svflash.commandsx")
    assert any(is_command(m) for m in imported_modules("def f():\n    from svflash.cli import main\n", "svflash"))
    assert any(is_command(m) for m in imported_modules("from ..commands import run\n", "svflash.export"))
    assert any(is_command(m) for m in imported_modules("from svflash import cli\n", "svflash"))
    assert any(is_command(m) for m in imported_modules(
        "import importlib\nimportlib.import_module('svflash.commands.run')\n", "svflash"))
    assert not any(is_command(m) for m in imported_modules("from svflash.config import parse_options\n", "svflash"))


@pytest.mark.parametrize("path", library_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_library_module_imports_a_command(path):
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    offending = [m for m in imported_modules(path.read_text(), package) if is_command(m)]
    assert not offending, f"{path.relative_to(ROOT)} imports {offending}: move the shared code below the commands"


def test_every_package_folder_is_in_setup_cfg():
    """A folder of svflash/ with an ``__init__.py`` that setup.cfg does not list installs
    nowhere in a non-editable install (``pip install .``): its modules would be missing."""
    import configparser

    parser = configparser.ConfigParser()
    parser.read(ROOT / "setup.cfg")
    listed = set(parser["options"]["packages"].split())
    folders = {".".join(path.parent.relative_to(ROOT).parts) for path in (ROOT / "svflash").rglob("__init__.py")}
    assert folders - listed == set(), f"add {sorted(folders - listed)} to setup.cfg's [options] packages"
