"""The README is a script: every command runs as written in a fresh copy, and its shown outputs are current.

One pass (``scripts/gen_readme.py``) copies the files git tracks into a temporary folder, runs every
```` ```sh ```` line and ```` ```python ```` block of README.md there in order, with this Python's ``bin``
folder standing in for ``.venv/bin``, and collects the outputs the ``<!-- output: CMD -->`` blocks show.
The only commands not run are the installs (this environment has the package and the ``test`` extra,
which must hold every extra the README installs) and the ones listed in :data:`NOT_RUN`.
"""

from __future__ import annotations

import importlib.util
import re
import sys
try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: pytest brings tomli
    import tomli as tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"

_spec = importlib.util.spec_from_file_location("gen_readme", ROOT / "scripts" / "gen_readme.py")
gen = importlib.util.module_from_spec(_spec)
sys.modules["gen_readme"] = gen
_spec.loader.exec_module(gen)

# README commands that are not run here, each with the reason and where it is tested instead. Exact
# command lines: a new line that talks to hardware or builds the C library must be added here, so that
# nothing is skipped silently.
NOT_RUN = {
    "./scripts/test-all": "runs this whole test suite",
    ".venv/bin/spherecal record --port /dev/ttyUSB0 --baud 115200 -o session.csv          # live capture":
        "needs a serial port (tests/io/test_capture.py, tests/io/test_serial_port.py)",
    ".venv/bin/spherecal live --port /dev/ttyUSB0 --baud 115200     # or --udp 127.0.0.1:5005, or --replay "
    "src/spherecal/data/qmc5883l_noisy.csv --rate 200": "serves a page until stopped (tests/live)",
    "cmake -S c -B c/build && cmake --build c/build && ctest --test-dir c/build":
        "the C build and its ctest (80 s): scripts/test-all runs them",
    ".venv/bin/dask scheduler --scheduler-file scheduler.json --port 0 &   # on the head node: a free port, written to "
    "the file": "a Dask scheduler serves until stopped (tests/fleet runs scheduler and worker processes on loopback)",
    ".venv/bin/dask worker --scheduler-file scheduler.json --nworkers 2 --nthreads 1 &   # on each worker node (a shared "
    "path)": "a Dask worker serves until stopped (tests/fleet)",
    ".venv/bin/spherecal fleet line -o cluster.parquet --scheduler scheduler.json   # or tcp://HOST:PORT, "
    "DASK_SCHEDULER_ADDRESS": "needs the scheduler above (tests/fleet: test_cli_on_separate_scheduler_and_worker_processes "
    "runs this recipe)",
}
INSTALL = re.compile(r"^(python3 -m venv \.venv && )?\.venv/bin/pip install -e (\.|'\.\[([a-z,]+)\]')$")


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory):
    text = README.read_text()
    cwd = gen.copy_repo(tmp_path_factory.mktemp("clone"))
    return text, gen.run_readme(text, cwd)


def test_every_readme_command_exits_as_stated(readme_run):
    _, run = readme_run
    assert not run.problems, "\n".join(run.problems)
    ran = [o for o in run.outcomes if o.skipped is None]
    assert len(ran) >= 20
    msgs = [f"README.md line {o.command.line}: exit {o.returncode}, expected {o.command.expect}: {o.command.text}\n"
            f"{o.output[-2000:]}" for o in run.failures()]
    assert not msgs, "\n\n".join(msgs)
    # a refusal example refuses for its stated reason, on one line, without a traceback
    for o in ran:
        assert "Traceback" not in o.output, o.command.text
        if o.command.expect:
            assert "error:" in o.output, o.command.text


def test_only_installs_and_the_listed_commands_are_not_run(readme_run):
    _, run = readme_run
    skipped = [o for o in run.outcomes if o.skipped is not None]
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    listed = set()
    for o in skipped:
        t = o.command.text
        if o.skipped == "install":
            m = INSTALL.match(t)
            assert m, f"README.md line {o.command.line}: an install line that is not `.venv/bin/pip install -e ...`: {t}"
            for extra in (m.group(3) or "").split(","):
                if extra:  # what the README installs, the tests have
                    assert set(extras[extra]) <= set(extras["test"]), f"extra {extra!r} is not in the test extra"
        else:
            assert t in NOT_RUN, f"README.md line {o.command.line} is not run and not listed in NOT_RUN: {t}"
            listed.add(t)
    assert listed == set(NOT_RUN), f"NOT_RUN lists commands the README no longer has: {set(NOT_RUN) - listed}"


def test_readme_outputs_are_current(readme_run):
    text, run = readme_run
    assert gen.markers(text), "README.md shows no generated output"
    new = gen.render(text, run.shown)
    if new != text:
        import difflib

        diff = "".join(difflib.unified_diff(text.splitlines(True), new.splitlines(True), "README.md", "generated", n=1))
        pytest.fail("README.md is not current: run .venv/bin/python scripts/gen_readme.py\n" + diff[:6000])


def bare_programs(cmd: str) -> list[str]:
    """The venv's programs a bash line calls by another path than ``.venv/bin/NAME`` (every command word)."""
    return [w for w in gen.shell_scan(cmd).words
            if w.rsplit("/", 1)[-1] in gen.VENV_PROGRAMS and w != ".venv/bin/" + w.rsplit("/", 1)[-1]]


def test_readme_commands_need_nothing_outside_the_clone():
    text = README.read_text()
    assert "../shared" not in text and "/work/" not in text
    marked = [gen.Command(gen.strip_comment(mc), i + 1, "sh") for i, mc in gen.markers(text)]
    for cmd in gen.commands(text) + marked:
        if cmd.kind == "python":
            continue
        assert not re.search(r"\b(FILE|LOG\.csv|flight\.bin|YOUR_\w+)\b", cmd.text), cmd.text
        # the virtual environment's own programs, never a bare spherecal or pip
        assert not bare_programs(cmd.text), f"line {cmd.line}: bare {bare_programs(cmd.text)}: {cmd.text}"


def test_readme_has_no_unrun_blocks_or_malformed_markers():
    assert gen.problems(README.read_text()) == []


def test_parser_joins_continuations_and_reads_stated_exit_codes():
    text = ("x\n```sh\n# a comment\nprog a \\\n    --b c   # exit 3\nprog d\n```\n"
            "```python\nprint(1)\n```\n```\nnot a command\n```\n")
    cmds = gen.commands(text)
    assert [(c.kind, c.text, c.expect, c.line) for c in cmds] == [
        ("sh", "prog a --b c   # exit 3", 3, 4), ("sh", "prog d", 0, 6), ("python", "print(1)\n", 0, 9)]


def test_render_replaces_marked_blocks_and_check_fails_when_stale(tmp_path, monkeypatch, capsys):
    stale = ("# t\n\n```sh\necho hello; echo in 0.42 s\n```\n\n<!-- output: echo hello; echo in 0.42 s -->\n"
             "```\nold\n```\n<!-- /output -->\nend\n")
    p = tmp_path / "README.md"
    p.write_text(stale)
    assert gen.main(["--check", "--readme", str(p)]) == 1
    assert p.read_text() == stale  # --check writes nothing
    assert "not current" in capsys.readouterr().err
    assert gen.main(["--readme", str(p)]) == 0
    fresh = p.read_text()
    assert "```\nhello\nin ...\n```\n<!-- /output -->\nend\n" in fresh  # timings are not shown
    assert gen.main(["--check", "--readme", str(p)]) == 0
    # a command that fails (exit 1 where the README states 0) fails the run
    p.write_text("```sh\nfalse\n```\n")
    assert gen.main(["--check", "--readme", str(p)]) == 1


# --- the ways a README change could slip through unrun or unchecked (each on a small README text)

def _venv_here(tmp_path):
    """tmp_path with a ``.venv/bin`` that is this Python's, as in the copy the README runs in."""
    (tmp_path / ".venv").mkdir()
    (tmp_path / ".venv" / "bin").symlink_to(Path(sys.executable).parent, target_is_directory=True)
    return tmp_path


def test_fences_that_would_not_run_are_errors_naming_their_line():
    text = ("# t\n"
            "```bash\nfalse\n```\n"            # line 2
            "```shell\nfalse\n```\n"           # line 5
            "```console\n$ false\n```\n"       # line 8
            "```sh title=\"x\"\nfalse\n```\n"  # line 11
            "```Python\nraise SystemExit(1)\n```\n"  # line 14
            "~~~sh\necho tilde\n~~~\n"         # line 17: runs
            "````sh\necho four\n````\n"        # line 20: runs
            "  ```sh\n  echo indented\n  ```\n"  # line 23: runs
            "```\nshown\n```\n```text\nshown\n```\n```json\n{}\n```\n"
            "```sh\necho never closed\n")      # line 35
    probs = gen.problems(text)
    for line, info in [(2, "bash"), (5, "shell"), (8, "console"), (11, 'sh title="x"'), (14, "Python")]:
        assert any(p.startswith(f"README.md line {line}: ") and repr(info) in p for p in probs), (line, probs)
    assert any(p.startswith("README.md line 35: ") and "never closed" in p for p in probs), probs
    assert len(probs) == 6, probs
    assert [(c.text, c.line) for c in gen.commands(text)] == [
        ("echo tilde", 18), ("echo four", 21), ("echo indented", 24), ("echo never closed", 36)]


def test_check_fails_on_a_bash_fence(tmp_path, capsys):
    p = tmp_path / "README.md"
    p.write_text("# t\n\n```bash\nfalse\n```\n")
    assert gen.main(["--check", "--readme", str(p)]) == 1
    assert "README.md line 3: " in capsys.readouterr().err


def test_a_command_failing_anywhere_in_its_line_fails_it(tmp_path):
    text = ("```sh\n"
            "false; true\n"                                 # line 2
            "for i in 1 2 3; do test $i != 2; done\n"       # line 3: the second pass fails, the last does not
            "false | cat\n"                                  # line 4
            "mkdir -p d && for i in 1 2; do test $i = 2; done\n"  # line 5
            "false || true\n"                                # line 6: the README says failing is fine
            "for i in 1 2; do test $i -ge 1; done\n"        # line 7
            "```\n")
    run = gen.run_readme(text, tmp_path)
    assert not run.problems
    assert sorted(o.command.line for o in run.failures()) == [2, 3, 4, 5]


def test_a_command_sent_to_the_background_is_refused_unless_skipped(tmp_path):
    text = ("```sh\n"
            "false &\n"                                          # line 2
            "sleep 0 & wait   # exit 0\n"                        # line 3
            ".venv/bin/dask scheduler --port 8786 &   # skipped: a server\n"  # line 4
            "echo 'a & b' 2>&1 && echo ok &> out.txt\n"          # line 5: no background job
            "```\n")
    probs = gen.problems(text)
    assert [p.split(":")[0] for p in probs] == ["README.md line 2", "README.md line 3"], probs
    assert all("background" in p for p in probs)
    run = gen.run_readme(text, tmp_path)
    assert [o.command.line for o in run.outcomes if o.skipped is None] == [5]  # the refused ones are not run
    assert not run.failures()


def test_a_marker_run_on_its_own_must_exit_as_stated(tmp_path):
    cwd = _venv_here(tmp_path)
    text = ("# t\n"
            "<!-- output: .venv/bin/spherecal fit nonexistent.csv -->\n```\nold\n```\n<!-- /output -->\n"
            "<!-- output: .venv/bin/spherecal fit nonexistent.csv --units counts # exit 2 -->\n```\nold\n```\n"
            "<!-- /output -->\n")
    run = gen.run_readme(text, cwd)
    assert not run.problems
    assert [(o.command.line, o.returncode, o.command.expect) for o in run.outcomes] == [(2, 2, 0), (7, 2, 2)]
    assert [o.command.line for o in run.failures()] == [2]
    assert "nonexistent.csv" in run.shown[".venv/bin/spherecal fit nonexistent.csv"]


def test_a_marker_naming_a_skipped_command_is_refused_and_not_run(tmp_path):
    text = ("```sh\n.venv/bin/spherecal record --port /dev/ttyUSB0 -o s.csv   # live capture\n```\n"
            "<!-- output: .venv/bin/spherecal record --port /dev/ttyUSB0 -o s.csv -->\n```\nkept\n```\n<!-- /output -->\n"
            "<!-- output: .venv/bin/spherecal live --replay x.csv -->\n```\nkept\n```\n<!-- /output -->\n")
    probs = gen.problems(text)
    assert [p.split(":")[0] for p in probs] == ["README.md line 4", "README.md line 9"], probs
    run = gen.run_readme(text, tmp_path)
    assert [o.returncode for o in run.outcomes] == [None] and run.shown == {}
    assert gen.render(text, run.shown) == text  # their blocks are left alone (and the run fails on the problems)


def test_a_malformed_output_marker_is_an_error():
    text = ("<!--output: echo new-->\n```\nstale\n```\n<!-- /output -->\n"   # lines 1, 5 (an end without start)
            "<!-- output: echo a -->\n```\na\n```\n<!-- /output-->\n"       # lines 6, 10
            "<!-- Output:\n  echo b -->\n"                                  # line 11, over two lines
            "<!-- output: echo c --> trailing\n"                            # line 13
            "<!-- a comment without the word -->\n")
    probs = gen.problems(text)
    lines = sorted({int(p.split(":")[0].split()[-1]) for p in probs})
    assert lines == [1, 5, 6, 10, 11, 13], probs
    assert gen.problems("<!-- output: echo a -->\n```\na\n```\n<!-- /output -->\n") == []


def test_a_backslash_ending_a_comment_is_an_error_and_the_next_line_still_runs():
    text = ("```sh\n"
            "echo ok # comment \\\n"   # line 2
            "false\n"                   # line 3: bash runs it
            "# a comment line \\\n"     # line 4
            "false\n"                   # line 5
            "echo 'a # b' \\\n"        # line 6: a real continuation, the # is quoted
            "  --more\n"
            "echo a\\\\\n"              # line 8: an escaped backslash does not continue
            "false\n"
            "```\n")
    probs = gen.problems(text)
    assert [p.split(":")[0] for p in probs] == ["README.md line 2", "README.md line 4"], probs
    assert all("comment" in p for p in probs)
    assert [(c.text, c.line) for c in gen.commands(text)] == [
        ("echo ok # comment \\", 2), ("false", 3), ("false", 5), ("echo 'a # b' --more", 6),
        ("echo a\\\\", 8), ("false", 9)]


def test_exit_codes_are_read_from_the_trailing_comment_only(tmp_path):
    text = ("```sh\n"
            'echo "see # exit 1 below"; false\n'   # line 2: expects 0, fails
            "echo 'a # exit 2'\n"                   # line 3: expects 0
            "sh -c 'exit 4'   # exit 4\n"           # line 4
            "sh -c 'exit 3'  # refused: # exit 3\n"  # line 5: the comment ends in it
            "echo http://x/#exit 5\n"               # line 6: a # inside a word is no comment
            "```\n")
    cmds = gen.commands(text)
    assert [c.expect for c in cmds] == [0, 0, 4, 3, 0]
    run = gen.run_readme(text, tmp_path)
    assert [o.command.line for o in run.failures()] == [2]


@pytest.mark.parametrize("line", [
    "do spherecal fit x", "for f in a b; do spherecal fit $f; done", "time spherecal fit x", "time -p spherecal fit x",
    "env X=1 spherecal fit x", "env -i X=1 spherecal fit x", "X=1 spherecal fit x", "(spherecal fit x)",
    "echo $(spherecal fit x)", 'echo "$(spherecal fit x)"', "echo `spherecal fit x`", "true && spherecal fit x",
    "true || spherecal fit x", "true; spherecal fit x", "cat x | spherecal fit -", "if true; then spherecal fit x; fi",
    "! spherecal fit x", "{ spherecal fit x; }", "> out spherecal fit x", "nohup pip install x", "while true; do pip3 x; done",
    "/usr/bin/python -c 1", "~/.local/bin/spherecal demo", "exec dask worker x",
])
def test_a_venv_program_called_by_another_path_is_found_in_any_command_position(line):
    assert bare_programs(line), line


@pytest.mark.parametrize("line", [
    ".venv/bin/spherecal fit x", "echo spherecal", "grep -c spherecal README.md > n.txt 2>&1",
    "time .venv/bin/spherecal demo", "env X=1 .venv/bin/spherecal demo", "echo $(.venv/bin/spherecal demo) 'pip'",
    "python3 -m venv .venv && .venv/bin/pip install -e .", ".venv/bin/python -c 'import spherecal'",
])
def test_the_venv_own_programs_and_words_that_are_not_commands_pass(line):
    assert not bare_programs(line), line
