"""The entry point (spherecal.cli.main): the command table in step with the command modules, a command
line that builds and imports one command's parser reads as with every parser built, and the options
whose value starts with ``-`` are still joined for the command being run."""

import argparse
import ast
import subprocess
import sys
from pathlib import Path

import pytest

from spherecal.cli import main as main_mod
from spherecal.cli.main import COMMANDS, Parser, build_parser, join_signed_values, main, signed_value_options

CLI = Path(main_mod.__file__).parent
NAMES = [c.name for c in COMMANDS]


def _defines(path: Path) -> set[str]:
    return {n.name for n in ast.parse(path.read_text()).body if isinstance(n, ast.FunctionDef)}


def _subparsers(ap: argparse.ArgumentParser) -> argparse._SubParsersAction:
    return next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))


def test_every_command_module_is_in_the_table():
    modules = {p.stem for p in CLI.glob("*.py") if {"add_parser", "run"} <= _defines(p)}
    assert modules == {c.module for c in COMMANDS}
    assert len(set(NAMES)) == len(NAMES)


@pytest.mark.parametrize("command", COMMANDS, ids=NAMES)
def test_the_table_says_what_the_module_adds(command):
    module = main_mod.command_module(command)
    sub = Parser(prog="spherecal").add_subparsers(dest="command")
    p = module.add_parser(sub)
    assert list(sub.choices) == [command.name]  # one command, no aliases
    assert [a.help for a in sub._choices_actions] == [command.help]
    assert p.get_default("run") is module.run


@pytest.mark.parametrize("name", [None, *NAMES])
def test_one_command_built_reads_as_every_command_built(name, capsys):
    full, one = build_parser(), build_parser(name)
    assert one.format_help() == full.format_help()
    assert list(_subparsers(one).choices) == NAMES
    if name is not None:
        assert _subparsers(one).choices[name].format_help() == _subparsers(full).choices[name].format_help()
    for bad in (["fitt", "x.csv"], [name or "fit", "--no-such-option"]):
        errors = []
        for ap in (full, one):
            with pytest.raises(SystemExit) as exc:
                ap.parse_args(bad)
            errors.append((exc.value.code, capsys.readouterr().err))
        assert errors[0] == errors[1] and errors[0][0] == 2 and errors[0][1].count("\n") == 1


@pytest.mark.parametrize("argv,expected", [
    (["fit", "r.csv", "--axes", "-Y,+X,-Z"], {"axes": "-Y,+X,-Z"}),
    (["plot", "r.csv", "-o", "figs", "--axes", "-X,-Y,+Z"], {"axes": "-X,-Y,+Z"}),
    (["heading", "cal.json", "mag.csv", "--forward", "-Y", "--up", "-Z"], {"forward": "-Y", "up": "-Z"}),
    (["fit-pair", "log.bin", "--acc-columns", "ax,ay,az", "--mag-columns", "mx,my,mz",
      "--acc-axes", "-Y,+X,-Z", "--mag-axes", "-X,+Y,-Z"],
     {"acc_axes": "-Y,+X,-Z", "mag_axes": "-X,+Y,-Z"}),
])
def test_signed_values_of_the_command_being_run(argv, expected):
    signed = signed_value_options(argv[0])
    args = build_parser(argv[0]).parse_args(join_signed_values(argv, signed))
    assert {k: getattr(args, k) for k in expected} == expected
    assert signed <= signed_value_options()  # every command's, as before the table
    assert signed_value_options() == set().union(*(signed_value_options(c.name) for c in COMMANDS))


def test_no_command_prints_the_help_and_exits_2(capsys):
    assert main([]) == 2
    assert capsys.readouterr().out == build_parser().format_help()
    assert main(["--profile"]) == 2


def test_version_unknown_command_and_profile(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("spherecal ")
    assert main(["fitt"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "invalid choice: 'fitt'" in err and "'fit-pair'" in err
    from tests.conftest import BUNDLED

    assert main(["--profile", "fit", str(BUNDLED / "qmc5883l_noisy.csv"), "--json", "--axes", "-Y,+X,-Z"]) == 0
    out = capsys.readouterr()
    assert '"axes": "-Y,+X,-Z"' in out.out and "profile (wall time per stage)" in out.err
    from spherecal.fit import geometric

    assert f"fit inner loop: {geometric.KERNELS}" in out.err  # which implementation ran: compiled or numpy


@pytest.mark.parametrize("command", COMMANDS, ids=NAMES)
def test_a_command_imports_its_own_module_only(command):
    """``spherecal CMD --help`` imports spherecal.cli.CMD and none of the other command modules (command
    modules import the helpers, never each other)."""
    code = ("import sys, contextlib, io; from spherecal.cli.main import main, COMMANDS\n"
            "with contextlib.redirect_stdout(io.StringIO()): code = main(sys.argv[1:])\n"
            "print(code, ' '.join(c.module for c in COMMANDS if 'spherecal.cli.' + c.module in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code, command.name, "--help"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["0", command.module]


def test_examples_run():
    import doctest

    result = doctest.testmod(main_mod)
    assert result.attempted >= 3 and result.failed == 0
