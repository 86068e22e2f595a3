"""Recordings whose sensor changed while they were recorded: refused with the right reason, or fitted right.

    .venv/bin/python bench/changes.py [--seeds 10] [--clean 200] [--quick]

1. Kinds (``KINDS``): smooth hand trajectories at 50 Hz (:mod:`spherecal.simulate_hand`), 48 uT, 0.5 %
   noise unless the kind says otherwise, each with one defect: jumps of 3-30 %, several jumps,
   switching at 0.1-10 Hz, drift of 5-30 %, range changes, remounts, clipping on 1-3 axes at 5-50 % of
   the readings, duplicate floods 10x-200x, mixed with partial coverage and 0.2-3 % noise. Each is
   fitted by ``spherecal.fit`` (robust, the refusal rules on) over ``--seeds`` seeds and judged:

   * refused with the expected reason (``changed`` for a change of the calibration, ``saturated`` for
     a range too small): right;
   * fitted: right when the norm error over the whole sphere against every true calibration the
     recording holds is within 1.5 x the error of the same recording without the defect, or within
     its predicted error (RMS at most 2 x the predicted RMS: the prediction is a standard deviation);
   * anything else (fitted wrong, refused for another reason) is a failure, listed.

2. Detection: for jumps, drift, switching and gain changes, sizes from 1 % to 30 %: the share of
   seeds refused as ``changed`` and the smallest size detected in at least 90 % of them.
3. False alarms: clean hand recordings over ``--clean`` seeds (full sphere and caps down to 60 deg,
   150-20 000 readings, 0.2-4 % noise, 10-100 Hz) and the same readings in random order (no time
   order: only the two-state test runs), and every bundled and shared real recording: any change
   found, or a refusal ``changed``, is a false alarm.

Writes bench/out/changes.json and prints the tables of docs/benchmarks.md section 9.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import spherecal  # noqa: E402
from spherecal.errors import InsufficientDataError, SpherecalError  # noqa: E402
from spherecal.simulate_hand import simulate_hand, with_change  # noqa: E402

# name -> (base recording settings, change, expected outcome)
KINDS = {
    "jump 3 %": (dict(), ("jump", 0.03, {}), "changed"),
    "jump 5 %": (dict(), ("jump", 0.05, {}), "changed"),
    "jump 10 % (two sessions)": (dict(), ("jump", 0.10, {}), "changed"),
    "jump 30 %": (dict(), ("jump", 0.30, {}), "changed"),
    "three sessions (6 % and 8 %)": (dict(), ("jump", 0.07, {"at": (1 / 3, 2 / 3)}), "changed"),
    "jump 10 % at 85 % of the recording": (dict(), ("jump", 0.10, {"at": (0.85,)}), "changed"),
    "jump 10 %, 60 deg cap": (dict(cap_angle=60), ("jump", 0.10, {}), "changed"),
    "jump 10 %, hemisphere, 3 % noise": (dict(cap_angle=90, noise=0.03), ("jump", 0.10, {}), "changed"),
    "jump 10 %, 400 readings at 10 Hz": (dict(n=400, fs=10), ("jump", 0.10, {}), "changed"),
    "jump 5 %, 0.2 % noise": (dict(noise=0.002), ("jump", 0.05, {}), "changed"),
    "switching 7 % at 0.1 Hz": (dict(), ("switching", 0.07, {"rate": 0.1}), "changed"),
    "switching 7 % at 0.33 Hz (a motor)": (dict(), ("switching", 0.07, {"rate": 0.33}), "changed"),
    "switching 7 % at 1 Hz": (dict(), ("switching", 0.07, {"rate": 1.0}), "changed"),
    "switching 7 % at 10 Hz": (dict(), ("switching", 0.07, {"rate": 10.0}), "changed"),
    "switching 50 % at 0.33 Hz (one state set aside)": (dict(), ("switching", 0.5, {"rate": 0.33}), "changed"),
    "drift 5 %": (dict(), ("drift", 0.05, {}), "changed"),
    "drift 20 %": (dict(), ("drift", 0.20, {}), "changed"),
    "drift 30 %, 90 deg cap": (dict(cap_angle=90), ("drift", 0.30, {}), "changed"),
    "drift 20 % logged at 5 Hz (no trajectory)": (dict(fs=5), ("drift", 0.20, {}), "changed"),
    "range change (gain x 1.25)": (dict(), ("gain", 0.25, {}), "changed"),
    "range change (gain x 0.5)": (dict(), ("gain", -0.5, {}), "changed"),
    "remount (90 deg, hard iron 10 %)": (dict(), ("remount", 0.10, {}), "changed"),
    "two sessions 10 % apart, random order": (dict(), ("shuffle", 0.10, {}), "changed"),
    "x clipped on 5 % of readings": (dict(), ("clip", 0.05, {"axes": 1}), "fitted"),
    "x clipped on 20 % of readings": (dict(), ("clip", 0.20, {"axes": 1}), "fitted"),
    "x, y, z clipped on 15 % each": (dict(), ("clip", 0.15, {"axes": 3}), "saturated"),
    "x, y, z clipped on 50 % each": (dict(), ("clip", 0.50, {"axes": 3}), "saturated"),
    "duplicate flood 10 x": (dict(), ("repeat", 10.0, {}), "fitted"),
    "duplicate flood 200 x": (dict(n=1000), ("repeat", 200.0, {}), "fitted"),
}
SWEEPS = {"jump": [0.01, 0.02, 0.03, 0.05, 0.1, 0.2, 0.3], "drift": [0.02, 0.05, 0.1, 0.2, 0.3],
          "switching": [0.01, 0.02, 0.03, 0.05, 0.1, 0.2], "gain": [0.01, 0.02, 0.05, 0.1, 0.25]}
RIGHT_FACTOR, PREDICTED_FACTOR = 1.5, 2.0


def fit_outcome(rec, **kw) -> dict:
    t0 = time.perf_counter()
    try:
        cal = spherecal.fit(rec.raw, time=rec.time, sensor="magnetometer", units="uT", **kw)
    except InsufficientDataError as exc:
        return {"outcome": "refused", "reasons": list(exc.reasons), "kinds": [c.kind for c in exc.changes],
                "message": str(exc)[:400], "seconds": time.perf_counter() - t0}
    except SpherecalError as exc:
        return {"outcome": "error", "message": str(exc)[:400], "seconds": time.perf_counter() - t0}
    err = rec.error(cal)
    q = cal.quality
    return {"outcome": "fitted", "rms": max(err["rms"]), "rms_each": err["rms"],
            "predicted": q.predicted_norm_error_percent / 100, "changes": [c.kind for c in q.changes],
            "warnings": len(q.warnings), "seconds": time.perf_counter() - t0}


def judge(res: dict, clean_rms: float, expected: str) -> tuple[bool, str]:
    """(right, why) of one outcome (the module docstring)."""
    if res["outcome"] == "refused":
        why = ",".join(res["reasons"]) or "refused"
        return expected in res["reasons"], why
    if res["outcome"] == "error":
        return False, "error: " + res["message"][:80]
    rms = res["rms"]
    ok = rms <= RIGHT_FACTOR * clean_rms or rms <= PREDICTED_FACTOR * res["predicted"]
    return ok, f"fitted {100 * rms:.2g} % (clean {100 * clean_rms:.2g} %, predicted {100 * res['predicted']:.2g} %)"


def base_recording(settings: dict, seed: int):
    s = dict(n=3000, fs=50.0, noise=0.005, cap_angle=180.0)
    s.update(settings)
    rng = np.random.default_rng(seed + 5000)
    return simulate_hand(s["n"], fs=s["fs"], noise=s["noise"], cap_angle=s["cap_angle"],
                         offset=tuple(rng.uniform(-0.5, 0.5, 3)), scale=tuple(rng.uniform(0.9, 1.1, 3)), seed=seed)


def run_kinds(seeds: int) -> dict:
    out = {}
    for name, (settings, (kind, size, kw), expected) in KINDS.items():
        rows = []
        for seed in range(seeds):
            base = base_recording(settings, seed)
            clean = fit_outcome(base)
            clean_rms = clean.get("rms", np.nan)
            res = fit_outcome(with_change(base, kind, size, seed=seed, **kw))
            right, why = judge(res, clean_rms, expected)
            rows.append({"seed": seed, "right": right, "why": why, **res})
        out[name] = {"expected": expected, "rows": rows, "right": sum(r["right"] for r in rows), "n": len(rows)}
        print(f"{name:42s} {out[name]['right']}/{len(rows)} right", file=sys.stderr)
    return out


def run_sweeps(seeds: int) -> dict:
    """{kind: {size: {"detected": share refused as changed, "right": share right (detected, or fitted
    right as :func:`judge` says)}}}."""
    out = {}
    for kind, sizes in SWEEPS.items():
        out[kind] = {}
        for size in sizes:
            hit = right = 0
            for seed in range(seeds):
                base = base_recording({}, seed)
                clean = fit_outcome(base)
                res = fit_outcome(with_change(base, kind, size, seed=seed,
                                              **({"rate": 0.33} if kind == "switching" else {})))
                hit += res["outcome"] == "refused" and "changed" in res["reasons"]
                right += judge(res, clean.get("rms", np.nan), "changed")[0]
            out[kind][str(size)] = {"detected": hit / seeds, "right": right / seeds}
        print(f"sweep {kind}: {out[kind]}", file=sys.stderr)
    return out


def run_clean(n_seeds: int) -> dict:
    alarms, iid_alarms, n_fit, seconds = [], [], 0, []
    for seed in range(n_seeds):
        rng = np.random.default_rng(1000 + seed)
        n = int(np.exp(rng.uniform(np.log(150), np.log(20000))))
        noise = float(np.exp(rng.uniform(np.log(0.002), np.log(0.04))))
        cap = float(rng.choice([180, 120, 90, 60]))
        fs = float(rng.choice([10, 25, 50, 100]))
        rec = simulate_hand(n, fs=fs, noise=noise, cap_angle=cap, offset=tuple(rng.uniform(-0.5, 0.5, 3)),
                            scale=tuple(rng.uniform(0.85, 1.15, 3)), seed=seed)
        for order, alarms_of in (("time", alarms), ("random", iid_alarms)):
            x = rec.raw if order == "time" else rec.raw[np.random.default_rng(seed).permutation(n)]
            t0 = time.perf_counter()
            try:
                cal = spherecal.fit(x, time=rec.time if order == "time" else None)
                n_fit += 1
                if cal.quality.changes:
                    alarms_of.append({"seed": seed, "n": n, "noise": noise, "cap": cap, "fs": fs,
                                      "changes": [c.describe() for c in cal.quality.changes]})
            except InsufficientDataError as exc:
                if "changed" in exc.reasons:
                    alarms_of.append({"seed": seed, "n": n, "noise": noise, "cap": cap, "fs": fs,
                                      "refused": str(exc)[:300]})
            seconds.append(time.perf_counter() - t0)
    return {"seeds": n_seeds, "fitted": n_fit, "alarms": alarms, "alarms_random_order": iid_alarms}


def run_real() -> list:
    from real import RECORDINGS  # noqa: E402  (bench/real.py's list)
    from spherecal.io import read

    rows = []
    extra = [("HMC5883L mag, rotate z (planar)", common.SHARED / "hmc5883l_mpu6050_rotate_z" / "hmc5883l_compass_export.csv",
              "magnetometer")]
    for label, path, sensor in list(RECORDINGS) + extra:
        if not Path(path).exists():
            rows.append({"recording": label, "missing": True})
            continue
        rec = read(path, sensor=sensor)
        row = {"recording": label}
        try:
            cal = spherecal.fit(rec.xyz, time=rec.seconds(), checks=False)
            q = cal.quality
            row.update(changes=[c.describe() for c in q.changes], noise=q.short_term_noise_percent,
                       model_error=q.model_error_percent, residual=q.residual_rms_percent,
                       ordered=q.readings_ordered)
        except SpherecalError as exc:
            row.update(error=str(exc)[:200])
        rows.append(row)
    log = common.SHARED / "ardupilot_log171" / "log171.bin"
    if log.exists():  # a flight log's compasses, undone to raw as spherecal fit does (io.logs)
        from spherecal.io import logs

        contents = logs.load(log, "dataflash")
        for k, label in ((0, "ArduPilot log171, MAG (external compass)"), (1, "ArduPilot log171, MAG2 (internal)")):
            series = contents.series[("magnetometer", k)]
            cal = spherecal.fit(series.for_fit(), time=series.time, checks=False, sensor="magnetometer")
            q = cal.quality
            row = {"recording": label, "changes": [c.describe() for c in q.changes], "noise": q.short_term_noise_percent,
                   "model_error": q.model_error_percent, "residual": q.residual_rms_percent,
                   "ordered": q.readings_ordered}
            if contents.current is not None and q.changes:  # the battery current in each part
                cur = np.interp(series.time, contents.current[0], contents.current[1])
                part = np.zeros(len(series.time), dtype=int)
                for a, b, p in q.segments:
                    part[a:b] = p
                row["current_by_part_A"] = {int(p): float(cur[part == p].mean()) for p in np.unique(part)}
            rows.append(row)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--clean", type=int, default=200)
    ap.add_argument("--quick", action="store_true", help="3 seeds, 20 clean recordings")
    a = ap.parse_args()
    seeds, clean = (3, 20) if a.quick else (a.seeds, a.clean)
    t0 = time.time()
    res = {"kinds": run_kinds(seeds), "sweeps": run_sweeps(seeds), "clean": run_clean(clean), "real": run_real(),
           "seconds": None}
    res["seconds"] = time.time() - t0
    common.OUT.mkdir(exist_ok=True)
    (common.OUT / "changes.json").write_text(json.dumps(res, indent=1, default=float))
    print_tables(res)


def print_tables(res: dict) -> None:
    print("| recording | expected | right | outcomes |")
    print("|---|---|---|---|")
    for name, k in res["kinds"].items():
        outcomes: dict = {}
        for r in k["rows"]:
            key = r["why"] if r["outcome"] == "refused" else ("fitted right" if r["right"] else r["why"])
            if r["outcome"] == "refused" and r.get("kinds"):
                key += " (" + "/".join(sorted(set(r["kinds"]))) + ")"
            outcomes[key] = outcomes.get(key, 0) + 1
        print(f"| {name} | {k['expected']} | {k['right']}/{k['n']} | "
              + "; ".join(f"{v} x {key}" for key, v in outcomes.items()) + " |")
    print()
    print("| change | refused as changed (share of seeds), by size | right (refused, or fitted within its "
          "predicted error) | smallest detected in >= 90 % |")
    print("|---|---|---|---|")
    for kind, row in res["sweeps"].items():
        small = [float(s) for s, v in row.items() if v["detected"] >= 0.9]
        print(f"| {kind} | " + ", ".join(f"{100 * float(s):g} %: {v['detected']:.0%}" for s, v in row.items())
              + " | " + ", ".join(f"{100 * float(s):g} %: {v['right']:.0%}" for s, v in row.items())
              + (f" | {100 * min(small):g} % |" if small else " | none |"))
    c = res["clean"]
    print(f"\nfalse alarms on clean recordings: {len(c['alarms'])} of {c['seeds']} in time order, "
          f"{len(c['alarms_random_order'])} of {c['seeds']} in random order")
    for r in res["real"]:
        print(f"real: {r['recording']}: " + ("missing" if r.get("missing") else
              r.get("error") or f"{len(r['changes'])} changes, noise {r['noise']:.3g} %, model error "
              f"{r['model_error']:.3g} %, residual {r['residual']:.3g} %"
              + (f"; mean current by part {r['current_by_part_A']}" if r.get("current_by_part_A") else "")))
    print(f"\n({res['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
