"""The ``spherecal`` command line: one entry point, one subcommand per job.

This module assembles the parser from the command modules (each has ``add_parser(subparsers)`` and
``run(args) -> int``, see :data:`COMMANDS`) and dispatches; it turns every error into one line on
standard error and an exit code:

=====  ==================================================================================
0      success
1      an internal error: a bug to report (``SPHERECAL_DEBUG=1`` shows the traceback)
2      bad usage or input (argparse errors, :class:`~spherecal.errors.InputError`, I/O errors)
3      the data cannot support the result (:class:`~spherecal.errors.InsufficientDataError`)
130    interrupted (Ctrl-C)
=====  ==================================================================================

A new command is a module of this package with ``add_parser`` and ``run``, listed in :data:`COMMANDS`
with its name and its one line of ``spherecal --help`` (and, if any of its options takes a value
starting with ``-``, a ``SIGNED_VALUE_OPTIONS`` tuple in the module).

Start-up: ``spherecal CMD ...`` imports the module of CMD only (and what it needs); the other
commands are listed from :data:`COMMANDS` without importing them, so ``spherecal --help`` and the
argparse errors read as with every parser built. ``tests/cli/test_main.py`` keeps the table in step
with the modules.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
import warnings
from contextlib import nullcontext
from types import ModuleType
from typing import Iterable, NamedTuple, NoReturn, Sequence

from .. import profiling
from ..version import __version__
from ..errors import SpherecalError
from .terminal import ReadProgress, one_line, quiet_stdout, warning_printer


class Command(NamedTuple):
    """One subcommand of :data:`COMMANDS`.

    Attributes
    ----------
    name : str
        What the user types (``spherecal NAME ...``).
    module : str
        Its module in this package (``spherecal.cli.MODULE``, with ``add_parser`` and ``run``).
    help : str
        Its line in ``spherecal --help``: the ``help`` its ``add_parser`` gives.
    """

    name: str
    module: str
    help: str


COMMANDS: tuple[Command, ...] = (
    Command("fit", "fit", "fit a calibration to a recording"),
    Command("export", "export", "write a calibration for another ecosystem"),
    Command("convert", "convert", "read an exported calibration back into spherecal's JSON"),
    Command("apply", "apply", "apply a calibration to a recording"),
    Command("simulate", "simulate", "make a synthetic cloud with a known truth"),
    Command("fit-pair", "fit_pair", "calibrate accelerometer + magnetometer of one log, and the rotation between them"),
    Command("heading", "heading", "magnetic and true heading from a magnetometer calibration"),
    Command("record", "record", "capture a serial port to a CSV, with live progress"),
    Command("plot", "plot", "draw the figures: clouds, coverage, residuals, uncertainty"),
    Command("report", "report", "one self-contained HTML report"),
    Command("live", "live", "live calibration in the browser (serial, UDP or a replayed recording)"),
    Command("inspect", "inspect", "list what a flight or robot log holds (sensors, instances, rates, raw or corrected, "
                                  "calibration parameters)"),
    Command("demo", "demo", "see what spherecal is for, on a real recording shipped with it"),
    Command("fleet", "fleet", "calibrate many devices on Dask: a results table and fleet QA"),
)
"""Every command, in the order of ``spherecal --help``."""

_BY_NAME = {c.name: c for c in COMMANDS}


def command_module(command: Command) -> ModuleType:
    """Import the module of a command.

    Parameters
    ----------
    command : Command
        One of :data:`COMMANDS`.

    Returns
    -------
    module
        ``spherecal.cli.<command.module>``.
    """
    return importlib.import_module(f"{__package__}.{command.module}")


def command_of(argv: Sequence[str]) -> Command | None:
    """The command a command line asks for: its first argument that is not an option (the options before
    the command, ``--help``, ``--version`` and ``--profile``, take no value).

    Parameters
    ----------
    argv : sequence of str
        The command line's arguments.

    Returns
    -------
    Command or None
        None when there is no such argument or it names no command (argparse then prints the help, the
        version or the error, as with every parser built).

    Examples
    --------
    >>> command_of(["--profile", "fit", "r.csv"]).module
    'fit'
    >>> command_of(["--help"]) is None
    True
    """
    name = next((a for a in argv if not a.startswith("-")), None)
    return _BY_NAME.get(name) if name is not None else None


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (the usage block is one ``--help`` away)."""

    def error(self, message: str) -> NoReturn:
        """Print ``PROG: error: MESSAGE; see PROG --help`` and exit with status 2."""
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command (:data:`COMMANDS`, in that order), or of one.

    Parameters
    ----------
    command : str, optional
        Build only this command's parser (and import only its module): the others are listed, with
        their help, by name only, so ``--help`` and the errors read the same; they take no arguments.

    Returns
    -------
    argparse.ArgumentParser
        Parsing gives a namespace with ``command``, ``run`` (the command's ``run``) and
        ``progress`` (None; :func:`main` sets the read-progress callable).
    """
    return _parser(None if command is None else {command})


def _parser(real: set[str] | None) -> argparse.ArgumentParser:
    """The parser with the real parsers of the commands ``real`` (None: every command); the others are
    listed by name and help only (nothing imported)."""
    ap = Parser(
        prog="spherecal",
        description="Calibrate 3-axis magnetometers and accelerometers from a free-hand cloud of readings. "
                    "Convention: calibrated = matrix @ (raw - offset).",
    )
    ap.add_argument("--version", action="version", version=f"spherecal {__version__}")
    ap.add_argument("--profile", action="store_true",
                    help="print where the time went, stage by stage, on standard error (or SPHERECAL_PROFILE=1)")
    ap.set_defaults(run=None, progress=None)
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    for c in COMMANDS:
        if real is None or c.name in real:
            command_module(c).add_parser(sub)
        else:
            sub.add_parser(c.name, help=c.help)
    return ap


def signed_value_options(command: str | None = None) -> set[str]:
    """The options whose value may start with ``-`` (``--axes -Y,+X,-Z``).

    Parameters
    ----------
    command : str, optional
        Those of this command only (default: of every command).

    Returns
    -------
    set of str
        Those of the shared option groups and those a command module lists in its
        ``SIGNED_VALUE_OPTIONS``.
    """
    from . import options

    modules = [command_module(c) for c in COMMANDS if command is None or c.name == command]
    return set(options.SIGNED_VALUE_OPTIONS).union(*(getattr(m, "SIGNED_VALUE_OPTIONS", ()) for m in modules))


def join_signed_values(argv: Sequence[str], options: Iterable[str]) -> list[str]:
    """``--axes -Y,+X,-Z`` -> ``--axes=-Y,+X,-Z`` for the given options (argparse would take
    ``-Y,...`` for an option).

    Parameters
    ----------
    argv : sequence of str
        The command line's arguments.
    options : iterable of str
        The options to join (:func:`signed_value_options`).

    Returns
    -------
    list of str

    Examples
    --------
    >>> join_signed_values(["fit", "r.csv", "--axes", "-Y,+X,-Z"], {"--axes"})
    ['fit', 'r.csv', '--axes=-Y,+X,-Z']
    """
    options = set(options)
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a in options and i + 1 < len(argv) and argv[i + 1].startswith("-"):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command.

    Every error ends as one line on standard error and an exit code (0 success, 2 bad usage or
    input, 3 the data cannot support the result, 1 an internal error: a bug to report).
    ``SPHERECAL_DEBUG=1`` shows the traceback of an internal error.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit code.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    command = command_of(argv)  # build and import that command only: start-up
    parser = _parser({command.name} if command else set())  # no command: --help, --version, an error
    signed = signed_value_options(command.name) if command else ()
    try:
        args = parser.parse_args(join_signed_values(argv, signed))
    except SystemExit as exc:  # --help, --version, or a usage error already printed on one line
        return exc.code if isinstance(exc.code, int) else 2
    if args.run is None:
        parser.print_help()
        return 2
    bar = ReadProgress(not getattr(args, "quiet", False) and not getattr(args, "json", False))
    args.progress = bar  # the commands pass it to the readers
    name = f"spherecal {args.command}"
    profile = args.profile or profiling.enabled_by_environment()
    records: list = []
    t0 = time.perf_counter()
    restore = _catch_termination()
    try:
        with warnings.catch_warnings(), (profiling.recording() if profile else nullcontext([])) as records:
            warnings.showwarning = warning_printer()
            code = int(args.run(args) or 0)
        sys.stdout.flush()  # a full disk behind stdout shows here, not at exit
        if profile:
            print(profiling.table(records, time.perf_counter() - t0), file=sys.stderr)
            geometric = sys.modules.get("spherecal.fit.geometric")  # only when the command fitted something
            if geometric is not None:
                print(f"  fit inner loop: {geometric.KERNELS}", file=sys.stderr)
        return code
    except SpherecalError as exc:
        print(f"{name}: error: {one_line(exc)}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130
    except Terminated as exc:  # SIGTERM, SIGHUP: the files being written were removed on the way out
        print(f"{name}: stopped by signal {exc.signum}; nothing was left half-written", file=sys.stderr)
        return 128 + exc.signum
    except BrokenPipeError:
        quiet_stdout()
        return 0
    except MemoryError:
        print(f"{name}: error: out of memory: the input is too large to hold; use --stream where the command "
              "has it, or a smaller file", file=sys.stderr)
        return 2
    except OSError as exc:  # most often the output: standard output on a full disk
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"{name}: error: cannot read or write{where}: {exc.strerror or exc}; check the disk and the paths",
              file=sys.stderr)
        quiet_stdout()
        return 2
    except Exception as exc:  # a bug: one line, and the traceback on request
        if os.environ.get("SPHERECAL_DEBUG"):
            raise
        print(f"{name}: internal error: {type(exc).__name__}: {one_line(exc, 300)}; this is a bug in spherecal: "
              "please report it with the command line (SPHERECAL_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1
    finally:
        restore()
        bar.close()


class Terminated(BaseException):
    """SIGTERM or SIGHUP (what ``timeout``, systemd and a cancelled CI job send) as an exception, so
    that every ``finally`` runs: an output being written is removed, not left as a ``.part`` file."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _catch_termination():
    """Turn SIGTERM and SIGHUP into :class:`Terminated` while a command runs (main thread only);
    returns the function that puts the previous handlers back."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    old = {}

    def handler(signum, frame):
        raise Terminated(signum)

    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None:
            try:
                old[sig] = signal.signal(sig, handler)
            except (ValueError, OSError):
                pass

    def restore():
        for sig, h in old.items():
            try:
                signal.signal(sig, h)
            except (ValueError, OSError):
                pass
        from ..io import sources

        sources.cleanup()

    return restore


if __name__ == "__main__":
    sys.exit(main())
