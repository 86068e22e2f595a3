"""Start-up: what ``spherecal CMD`` costs before the command's work, at two revisions side by side.

    .venv/bin/python bench/startup.py [--before REV] [--after REV] [--repeat 5] [--rows 1e6]

Each revision's ``src`` is exported (``git archive``) under bench/out/startup/<rev>/ twice: with its
bytecode compiled (``compileall``: what an installed package has after its first import) and without
(every spherecal module compiled from source on each run: what a machine with
``PYTHONDONTWRITEBYTECODE=1`` and an editable install, like this one, pays on every command). The
same interpreter (this venv's: numpy and the rest from site-packages, with their bytecode) runs
each tree first on ``PYTHONPATH``, as the console script does (``from spherecal.cli.main import
main; sys.exit(main())``). Rounds are interleaved (every case, before then after, per round) and
each figure is the median of ``--repeat`` rounds, process start to exit: wall time, and CPU time
(user + system of the process: the steadier figure when other jobs share the cores).

Cases: the interpreter alone and with numpy (the floor), importing the entry point, ``spherecal
--help``, ``spherecal fit --help`` (the start-up of ``fit``: its imports and parser),
``spherecal fit`` of the bundled recording (22 743 rows) and of a ``--rows`` CSV of int16-like
counts (bench/speed.py's file) with ``--json``, and bench/speed.py's bare ``numpy.loadtxt`` +
Li-Griffiths script on that CSV (the speed issue's yardstick). Results: bench/out/startup.json and
a markdown table on stdout.
"""

from __future__ import annotations

import argparse
import compileall
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tarfile
import time
from io import BytesIO
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import speed  # noqa: E402

OUT = common.OUT / "startup"
BUNDLED = common.ROOT / "src" / "spherecal" / "data" / "qmc5883l_noisy.csv"
ENTRY = "import sys; from spherecal.cli.main import main; sys.exit(main())"
COUNT = ("import sys, contextlib, io; from spherecal.cli.main import main\n"
         "with contextlib.redirect_stdout(io.StringIO()): main()\n"
         "print(sum(m.startswith('spherecal') for m in sys.modules), file=sys.stderr)")


def export(rev: str, compiled: bool) -> Path:
    """``src`` of ``rev`` under bench/out/startup/<sha>-<pyc|source>/, made once; with its compiled
    kernels built in place when the revision has them (``setup.py``), as ``pip install`` builds them."""
    sha = subprocess.run(["git", "rev-parse", "--short=10", rev], cwd=common.ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    root = OUT / f"{sha}-{'pyc' if compiled else 'source'}"
    if not (root / "src" / "spherecal").exists():
        shutil.rmtree(root, ignore_errors=True)
        root.mkdir(parents=True)
        files = subprocess.run(["git", "ls-tree", "--name-only", sha], cwd=common.ROOT, capture_output=True,
                               text=True, check=True).stdout.split()
        paths = ["src"] + [f for f in ("setup.py", "pyproject.toml") if f in files]
        tar = subprocess.run(["git", "archive", sha, *paths], cwd=common.ROOT, capture_output=True, check=True).stdout
        with tarfile.open(fileobj=BytesIO(tar)) as t:
            t.extractall(root, filter="data")
        if (root / "setup.py").exists():
            subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--inplace"], cwd=root, check=True,
                           capture_output=True)
        if compiled:
            compileall.compile_dir(str(root / "src"), quiet=1)
    return root / "src"


def _cpu() -> float:
    u = resource.getrusage(resource.RUSAGE_CHILDREN)
    return u.ru_utime + u.ru_stime


def run(argv: list[str], src: Path | None) -> tuple[float, float]:
    """(wall, CPU) seconds of one process: CPU time (user + system) is the steadier figure when other
    jobs share the cores."""
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")  # the "source" trees stay without bytecode
    if src is not None:
        env["PYTHONPATH"] = str(src)
    c, t = _cpu(), time.perf_counter()
    r = subprocess.run(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    dt, dc = time.perf_counter() - t, _cpu() - c
    if r.returncode not in (0, 2):  # --help exits 0; nothing here should fail
        raise SystemExit(f"{' '.join(argv)} (PYTHONPATH={src}): exit {r.returncode}: {r.stderr[-300:]}")
    return dt, dc


def spherecal_modules(args: list[str], src: Path) -> int:
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", PYTHONPATH=str(src))
    r = subprocess.run([sys.executable, "-c", COUNT, *args], env=env, capture_output=True, text=True)
    return int(r.stderr.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", default="main", help="the revision to compare against (default: main)")
    ap.add_argument("--after", default="HEAD", help="the revision measured (default: HEAD)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rows", type=float, default=1e6, help="rows of the large CSV (0: leave it out)")
    a = ap.parse_args()
    py = sys.executable
    big = speed.make_csv(int(a.rows)) if a.rows else None
    trees = {(side, mode): export(rev, mode == "pyc") for side, rev in (("before", a.before), ("after", a.after))
             for mode in ("pyc", "source")}
    cli = [py, "-c", ENTRY]
    cases = [
        ("python -c pass", [py, "-c", "pass"], False),
        ("python -c 'import numpy'", [py, "-c", "import numpy"], False),
        ("import spherecal.cli.main", [py, "-c", "from spherecal.cli.main import main"], True),
        ("spherecal --help", [*cli, "--help"], True),
        ("spherecal fit --help", [*cli, "fit", "--help"], True),
        (f"spherecal fit {BUNDLED.name} --json", [*cli, "fit", str(BUNDLED), "--json"], True),
    ]
    if big is not None:
        bare = speed.BARE_SCRIPT.format(src=str(trees["after", "pyc"]))
        cases += [(f"spherecal fit {big.name} --json", [*cli, "fit", str(big), "--json"], True),
                  (f"bare loadtxt + Li-Griffiths {big.name}", [py, "-c", bare, str(big)], False)]
    times: dict[tuple, list[tuple[float, float]]] = {}
    for k in range(a.repeat):
        for name, argv, per_tree in cases:
            for mode in ("pyc", "source"):
                for side in ("before", "after"):
                    if not per_tree and (mode, side) != ("pyc", "before"):
                        continue
                    times.setdefault((name, mode, side), []).append(run(argv, trees[side, mode] if per_tree else None))
        print(f"round {k + 1} of {a.repeat} done", file=sys.stderr)
    rows = []
    for name, _, per_tree in cases:
        for mode in ("pyc", "source") if per_tree else ("pyc",):
            row = {"case": name, "bytecode": mode if per_tree else "-"}
            for side in ("before", "after") if per_tree else ("before",):
                ts = times[name, mode, side]
                row[f"{side}_s"] = statistics.median(t for t, _ in ts)
                row[f"{side}_cpu_s"] = statistics.median(c for _, c in ts)
            if per_tree:
                row.update(saved_s=row["before_s"] - row["after_s"], ratio=row["after_s"] / row["before_s"],
                           saved_cpu_s=row["before_cpu_s"] - row["after_cpu_s"])
            rows.append(row)
    if big is not None:
        bare = next(r for r in rows if r["case"].startswith("bare"))
        for r in rows:
            if r["case"] == f"spherecal fit {big.name} --json":
                r["before_x_bare"], r["after_x_bare"] = r["before_s"] / bare["before_s"], r["after_s"] / bare["before_s"]
                r["after_cpu_x_bare"] = r["after_cpu_s"] / bare["before_cpu_s"]
    modules = {side: {" ".join(args) or "(import)": spherecal_modules(args, trees[side, "pyc"])
                      for args in (["--help"], ["fit", "--help"])} for side in ("before", "after")}
    common.save("startup.json", {"before": a.before, "after": a.after, "repeat": a.repeat, "rows": rows,
                                 "spherecal_modules_loaded": modules})
    print(common.md_table(rows, ["case", "bytecode", "before_s", "after_s", "saved_s", "ratio", "before_cpu_s",
                                 "after_cpu_s", "saved_cpu_s", "before_x_bare", "after_x_bare", "after_cpu_x_bare"],
                          ["case", "bytecode", f"{a.before}: s", f"{a.after}: s", "saved s", "after / before",
                           f"{a.before}: CPU s", f"{a.after}: CPU s", "saved CPU s", "before × bare",
                           "after × bare", "after CPU × bare CPU"]))
    print("spherecal modules loaded:", modules)


if __name__ == "__main__":
    main()
