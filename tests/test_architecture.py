"""The package's layering, checked on its source: what each layer may import, no import cycles, no
private name imported from another module, and ruff clean (the rule set is in pyproject.toml).

The layers (docs/architecture.md): the foundation (the result types and small helpers) imports
nothing above it; the estimator (``fit``) and the readers (``io``) import only the foundation and
never each other; the sensor workflows build on the estimator, the exports on the foundation; the
shells (report, live, cli, fleet) may import anything below them.
"""

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "src" / "spherecal"

FOUNDATION = {"errors", "units", "geometry", "rotations", "axes", "output", "quality", "calibration", "version",
              "profiling",
              "threads"}
# package (first component below spherecal) -> the packages it may import besides itself and the foundation
ALLOWED = {
    "foundation": set(),
    "fit": set(),
    "io": set(),
    "simulate": set(),
    "simulate_hand": {"simulate"},
    "sensors": {"fit"},
    "export": set(),
    "report": {"fit", "sensors", "export", "io"},
    "live": {"fit", "sensors", "export", "io", "report"},
    "fleet": {"fit", "sensors", "export", "io", "report"},
    "cli": {"fit", "sensors", "export", "io", "report", "live", "simulate", "simulate_hand", "fleet"},
    "vectors": {"fit", "simulate", "simulate_hand", "io"},
    "cbinding": {"fit"},
    "__main__": {"cli"},
    "__init__": {"fit"},
}


def _modules():
    for p in sorted(PKG.rglob("*.py")):
        rel = p.relative_to(PKG).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(["spherecal", *parts]), p


def _package(mod: str) -> str:
    parts = mod.split(".")
    if len(parts) == 1:
        return "__init__"
    head = parts[1]
    return "foundation" if head in FOUNDATION else head


def _imports(mod: str, path: Path):
    """(imported module, names imported from it, line, at module level) for every import of spherecal."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    top_level = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("spherecal"):
                    yield a.name, [], node.lineno, id(node) in top_level
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                target = base[:len(base) - node.level + 1] if node.level > 1 else base
                name = ".".join(target + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if not name.startswith("spherecal"):
                continue
            names = [a.name for a in node.names]
            yield name, names, node.lineno, id(node) in top_level


def _resolve(name: str, modules: set) -> str:
    while name not in modules and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


# compiled extension modules (no .py file) and the one module whose private implementation each is
PRIVATE_EXTENSIONS = {"spherecal.fit._kernels": "spherecal.fit.geometric"}


def test_layers_and_private_names():
    mods = dict(_modules())
    problems = []
    for mod, path in mods.items():
        me = _package(mod)
        for target, names, line, _ in _imports(mod, path):
            t = _resolve(target, set(mods))
            for n in names:
                sub = f"{t}.{n}"
                if sub in mods:  # "from . import module": the module is the target
                    tp = _package(sub)
                    if n.startswith("_") and sub != mod:
                        problems.append(f"{path.relative_to(ROOT)}:{line}: imports the private module {sub}")
                    if tp not in (me, "foundation") and tp not in ALLOWED.get(me, set()) and me != "__init__":
                        problems.append(f"{path.relative_to(ROOT)}:{line}: {me} imports {tp} ({sub})")
                    continue
                if n.startswith("_") and not n.startswith("__") and t != mod and \
                        PRIVATE_EXTENSIONS.get(sub) != mod:
                    problems.append(f"{path.relative_to(ROOT)}:{line}: imports the private name {n} from {t}")
            tp = _package(t)
            if names and all(f"{t}.{n}" in mods for n in names):
                continue
            if tp not in (me, "foundation") and tp not in ALLOWED.get(me, set()):
                problems.append(f"{path.relative_to(ROOT)}:{line}: {me} imports {tp} ({t})")
    assert not problems, "\n".join(problems)


def test_no_import_cycles():
    mods = dict(_modules())
    graph = {m: set() for m in mods}
    for mod, path in mods.items():
        for target, names, _, top in _imports(mod, path):
            if not top:
                continue
            t = _resolve(target, set(mods))
            subs = [f"{t}.{n}" for n in names if f"{t}.{n}" in mods]
            for dep in subs or [t]:
                if dep != mod and not mod.startswith(dep + "."):  # a package's __init__ is loaded first anyway
                    graph[mod].add(dep)
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in graph[m]:
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m)
    assert not cycles, "\n".join(cycles)


def test_ruff_clean():
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    if not Path(ruff).exists():
        if os.environ.get("CI"):
            pytest.fail("ruff is not installed (it is in the test extra)")
        pytest.skip("ruff is not installed")
    r = subprocess.run([ruff, "check", "--no-cache", "src", "tests", "bench"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-4000:]


def test_the_command_line_starts_without_the_heavy_libraries():
    """`spherecal --help` (and the parser every command builds) loads neither scipy.spatial, matplotlib,
    dask, pyarrow nor aiohttp: they cost 0.3-1 s and tens of MB at start-up and only some commands need
    them (a module-level scipy.spatial import in fit.gyro, reached through the CLI options, added 0.37 s
    and 28 MB to every command)."""
    import subprocess
    import sys

    code = ("import sys; from spherecal.cli.main import build_parser; build_parser(); "
            "print(' '.join(m for m in ('scipy.spatial', 'matplotlib', 'dask', 'distributed', 'pyarrow', 'aiohttp') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", f"loaded at start-up: {r.stdout.strip()}"


def test_a_command_starts_with_its_own_module_only():
    """`spherecal fit ...` imports spherecal.cli.fit and none of the other command modules (each costs
    imports of its own: export, simulate, report figures, logs, fleet), nor the heavy libraries;
    `spherecal --help` lists the commands without importing any (cli.main.COMMANDS holds the names and
    help lines)."""
    import subprocess
    import sys

    from spherecal.cli.main import COMMANDS

    modules = [f"spherecal.cli.{c.module}" for c in COMMANDS]
    heavy = ["scipy.spatial", "matplotlib", "dask", "distributed", "pyarrow", "aiohttp"]
    code = ("import sys, contextlib, io; from spherecal.cli.main import main\n"
            "with contextlib.redirect_stdout(io.StringIO()): main(sys.argv[2:])\n"
            "print(' '.join(m for m in sys.argv[1].split(',') if m in sys.modules))")
    for argv, allowed in ((["fit", "--help"], {"spherecal.cli.fit"}), (["--help"], set())):
        r = subprocess.run([sys.executable, "-c", code, ",".join(modules + heavy), *argv], capture_output=True,
                           text=True)
        assert r.returncode == 0, r.stderr
        loaded = set(r.stdout.split())
        assert loaded == allowed, f"spherecal {' '.join(argv)} loaded at start-up: {sorted(loaded - allowed)}"
