"""Speed: one fit in process, and ``spherecal fit`` end to end from CSV, beside the peers.

    .venv/bin/python bench/speed.py [--sizes 1e3,1e4,1e5,1e6,1e7] [--peer-max 1e6] [--repeat 3]
    .venv/bin/python bench/speed.py --in-process-only
    .venv/bin/python bench/speed.py --against REV [--rounds 3]   # the in-process fit at REV and here, side by side

In process: one fit of the same 1500-reading cloud (the accuracy benchmark's board), median of 20,
``spherecal.fit`` (robust, model ladder, every quality figure) against a bare Li-Griffiths solve
(centre, design matrix, moments, the ellipsoid-specific eigenproblem: what a peer script does) in
this process, and each peer timed inside its own process on the same cloud (the runner times only
the call); the ratio to the bare solve is the figure the speed issue targets.

The CSVs are raw int16-like counts with a header (what a serial logger writes), made once under
bench/out/data. Every command runs as its own process and is measured side by side in one run:
wall time (best of ``--repeat``) and peak resident memory (``/usr/bin/time -v``). spherecal runs its
command line (``spherecal fit FILE --json``); the peers run a script that loads the same file with
``numpy.loadtxt`` (the fastest loader their documentation leaves to the user) and calls their fit.
Results: bench/out/speed.json and a markdown table on stdout.

``--against REV``: the in-process figures of revision REV (its ``src`` exported by ``git archive``,
bytecode compiled, as bench/startup.py does) and of this tree, each in its own process, in
alternating rounds: the comparison to use when the machine's speed drifts between runs.

Bytecode: the source tree is byte-compiled first (``compileall``), as ``pip install`` does and as
any machine has after the first run; where ``PYTHONDONTWRITEBYTECODE`` is set (this project's
machine sets it) an editable install would otherwise recompile every module on every command
(0.1-0.2 s of start-up, for spherecal and for the bare script, which imports from the same tree).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

DATA = common.OUT / "data"
PEER_SCRIPT = """
import sys, numpy as np, warnings, contextlib, io
warnings.simplefilter("ignore")
sys.path.insert(0, {bench!r})
import peers_runner as pr
x = np.loadtxt(sys.argv[1], delimiter=",", skiprows=1)
with contextlib.redirect_stdout(io.StringIO()):
    pr.PEERS[sys.argv[2]](x, x[:10], float(sys.argv[3]))
"""


def make_csv(n: int) -> Path:
    DATA.mkdir(parents=True, exist_ok=True)
    p = DATA / f"cloud_{n}.csv"
    if p.exists():
        return p
    from spherecal.simulate import simulate

    chunk = 1_000_000
    with open(p, "w") as fh:
        fh.write("mx,my,mz\n")
        for start in range(0, n, chunk):
            k = min(chunk, n - start)
            sim = simulate(k, seed=start, scale=(1.08, 0.95, 1.02), cross=(0.03, -0.02, 0.015),
                           offset=(5.0, -3.0, 2.0), counts_per_unit=1090.0, noise=0.005)
            a = sim.raw.astype(np.int64)
            fh.write("\n".join(f"{r[0]},{r[1]},{r[2]}" for r in a.tolist()))
            fh.write("\n")
    return p


def measure(cmd: list[str], repeat: int) -> dict:
    best, rss, ok, err = float("inf"), 0, True, ""
    for _ in range(repeat):
        t = time.perf_counter()
        r = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True)
        dt = time.perf_counter() - t
        m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", r.stderr)
        if r.returncode != 0:
            ok, err = False, r.stderr.strip().splitlines()[-1][:100] if r.stderr.strip() else "failed"
            break
        best = min(best, dt)
        rss = max(rss, int(m.group(1)) if m else 0)
    return {"seconds": best if ok else float("nan"), "peak_mb": rss / 1024 if ok else float("nan"),
            "ok": ok, "error": err}


BARE_SCRIPT = """
import sys, numpy as np
sys.path.insert(0, {src!r})
from spherecal.fit import algebraic
x = np.loadtxt(sys.argv[1], delimiter=",", skiprows=1)
c = x.mean(axis=0)
s = np.sqrt(np.mean(np.einsum("ij,ij->i", x - c, x - c)))
S = algebraic.moment_matrix((x - c) / s)
centre, A = algebraic.li_griffiths(S)
print(c + s * centre)
"""


def bare_li_griffiths(x):
    """The bare algebraic fit a peer script does: centre, scale, moments, Li-Griffiths."""
    from spherecal.fit import algebraic

    c = x.mean(axis=0)
    s = np.sqrt(np.mean(np.einsum("ij,ij->i", x - c, x - c)))
    return algebraic.li_griffiths(algebraic.moment_matrix((x - c) / s))


def median_ms(f, repeat=20):
    f()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return 1000 * float(np.median(ts))


def in_process(rows, with_peers=True):
    import spherecal
    from spherecal.simulate import simulate

    sys.path.insert(0, str(common.BENCH))
    from accuracy import BOARD

    x = simulate(1500, seed=0, **BOARD).raw
    lg = median_ms(lambda: bare_li_griffiths(x))
    fit = median_ms(lambda: spherecal.fit(x))
    rows.append({"what": "bare Li-Griffiths (numpy)", "ms": lg, "ratio": 1.0})
    rows.append({"what": "spherecal.fit (robust, ladder, every quality figure)", "ms": fit, "ratio": fit / lg})
    if with_peers:
        py = common.peers_python()
        if py is not None:
            import json
            import tempfile

            with tempfile.TemporaryDirectory() as td:
                p = Path(td) / "x.npy"
                np.save(p, x)
                code = ("import sys, json, time, numpy as np, warnings, contextlib, io; warnings.simplefilter('ignore');"
                        f"sys.path.insert(0, {str(common.BENCH)!r}); import peers_runner as pr;"
                        "x = np.load(sys.argv[1]); out = {}\n"
                        "for name in pr.PEERS:\n"
                        "    ts = []\n"
                        "    try:\n"
                        "        for k in range(21):\n"
                        "            t = time.perf_counter()\n"
                        "            with contextlib.redirect_stdout(io.StringIO()): pr.PEERS[name](x, x[:10], 1.0)\n"
                        "            ts.append(time.perf_counter() - t)\n"
                        "        out[name] = 1000 * float(np.median(ts[1:]))\n"
                        "    except Exception as e: out[name] = None\n"
                        "print(json.dumps(out))")
                r = subprocess.run([str(py), "-c", code, str(p)], capture_output=True, text=True)
                if r.returncode == 0:
                    for name, ms in json.loads(r.stdout).items():
                        if ms is not None:
                            rows.append({"what": f"{name} (own process)", "ms": ms, "ratio": ms / lg})
    return rows


AT_REVISION = """
import sys, json, time, numpy as np
sys.path.insert(0, sys.argv[1]); sys.path.insert(1, {bench!r})
import spherecal
assert spherecal.__file__.startswith(sys.argv[1])
from spherecal.simulate import simulate
from accuracy import BOARD
from speed import bare_li_griffiths, median_ms
from spherecal.fit import geometric
x = simulate(1500, seed=0, **BOARD).raw
print(json.dumps({{"lg": median_ms(lambda: bare_li_griffiths(x)), "fit": median_ms(lambda: spherecal.fit(x)),
                  "kernels": getattr(geometric, "KERNELS", "numpy")}}))
"""


def against(rev: str, rounds: int) -> list[dict]:
    """The in-process fit at ``rev`` and in this tree, each in its own process, alternating."""
    import json

    from startup import export

    trees = [(rev, export(rev, compiled=True)), ("this tree", common.ROOT / "src")]
    rows = []
    for k in range(rounds):
        for name, src in trees:
            r = subprocess.run([sys.executable, "-c", AT_REVISION.format(bench=str(common.BENCH)), str(src)],
                               capture_output=True, text=True, check=True)
            m = json.loads(r.stdout)
            rows.append({"round": k + 1, "tree": name, "kernels": m["kernels"], "lg_ms": m["lg"], "fit_ms": m["fit"],
                         "ratio": m["fit"] / m["lg"]})
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--in-process-only", action="store_true")
    ap.add_argument("--against", metavar="REV", help="the in-process fit at REV beside this tree's")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--sizes", default="1e3,1e4,1e5,1e6,1e7")
    ap.add_argument("--peer-max", type=float, default=1e6)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--peers", default="magyc ellipsoid_fit|magcal ellipsoid_fit|magcc calibrate_lm|circuitpython-mag-cal")
    a = ap.parse_args()
    import compileall

    compileall.compile_dir(str(common.ROOT / "src"), quiet=1)
    if a.against:
        rows = against(a.against, a.rounds)
        common.save("speed_against.json", rows)
        print(common.md_table(rows, ["round", "tree", "kernels", "lg_ms", "fit_ms", "ratio"],
                              ["round", "tree", "inner loop", "bare Li-Griffiths ms", "spherecal.fit ms", "× bare"]))
        return
    inproc = in_process([])
    print(common.md_table(inproc, ["what", "ms", "ratio"], ["one fit of 1500 readings, in process", "ms (median of 20)",
                                                             "× bare Li-Griffiths"]))
    if a.in_process_only:
        common.save("speed_inprocess.json", inproc)
        return
    sizes = [int(float(s)) for s in a.sizes.split(",")]
    py = common.peers_python()
    exe = str(Path(sys.executable).parent / "spherecal")
    rows = []
    for n in sizes:
        p = make_csv(n)
        r = measure([exe, "fit", str(p), "--json"], a.repeat if n < 10**7 else 1)
        rows.append({"rows": n, "tool": "spherecal fit", **r})
        if n <= 10**6:
            bare = BARE_SCRIPT.format(src=str(common.ROOT / "src"))
            r = measure([sys.executable, "-c", bare, str(p)], a.repeat)
            rows.append({"rows": n, "tool": "bare loadtxt + Li-Griffiths", **r})
        if py is not None and n <= a.peer_max:
            for peer in a.peers.split("|"):
                script = PEER_SCRIPT.format(bench=str(common.BENCH))
                r = measure([str(py), "-c", script, str(p), peer, "1.0"], a.repeat if n < 10**6 else 1)
                rows.append({"rows": n, "tool": peer, **r})
        print(f"{n} rows done", file=sys.stderr)
    for n in sizes:
        ours = next(r for r in rows if r["rows"] == n and r["tool"] == "spherecal fit")
        peers = [r for r in rows if r["rows"] == n and r["tool"] not in ("spherecal fit", "bare loadtxt + Li-Griffiths")
                 and r["ok"]]
        bare = next((r for r in rows if r["rows"] == n and r["tool"] == "bare loadtxt + Li-Griffiths"), None)
        if bare is not None and bare["ok"]:
            ours["ratio_to_bare"] = ours["seconds"] / bare["seconds"]
        if peers:
            fastest = min(peers, key=lambda r: r["seconds"])
            ours["fastest_peer"] = fastest["tool"]
            ours["speedup_vs_fastest_peer"] = fastest["seconds"] / ours["seconds"]
    common.save("speed.json", {"in_process": inproc, "end_to_end": rows})
    print(common.md_table(rows, ["rows", "tool", "seconds", "peak_mb", "ratio_to_bare", "speedup_vs_fastest_peer", "error"],
                          ["rows", "tool", "wall s (best)", "peak MB", "× bare script", "speed-up vs fastest peer",
                           "error"]))


if __name__ == "__main__":
    main()
