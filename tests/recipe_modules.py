"""Import an ``examples/`` recipe as a module, so tests can call its functions in-process.

A subprocess costs a fresh interpreter and about 6 s of torch / tensordict imports; a test of
argument checking needs neither. Tests that run a recipe as a user would still use subprocesses.
"""

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load_recipe(name: str) -> ModuleType:
    """The module ``examples/<name>.py``, imported once per test session."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # the recipes' dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def refusal(name: str, argv: list[str], capsys) -> str:
    """What the recipe ``name``'s ``parse_config(argv)`` writes to stderr as it exits with code 2
    (argparse's usage error), given pytest's ``capsys``; fails the test if it parses."""
    try:
        load_recipe(name).parse_config(argv)
    except SystemExit as exit_info:
        assert exit_info.code == 2, exit_info.code
        return capsys.readouterr().err
    raise AssertionError(f"{name}.parse_config({argv!r}) accepted the flags")
