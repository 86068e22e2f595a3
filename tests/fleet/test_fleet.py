"""spherecal fleet on a real Dask cluster: every row equals ``spherecal fit`` on the same file; bad
files are rows, not the end of the job; a killed worker's batches are re-run; --resume; a Parquet
dataset of 1000 devices; a separate ``dask scheduler`` + ``dask worker`` on loopback; the fleet QA
finds the planted outliers and drifts.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from spherecal.cli.main import main as cli
from spherecal.simulate import simulate

distributed = pytest.importorskip("distributed")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pds = pytest.importorskip("pyarrow.dataset")

from spherecal import fleet  # noqa: E402
from spherecal.fleet import table  # noqa: E402

BIN = Path(sys.executable).parent
SAME = ("offset_x", "offset_y", "offset_z", *table.MATRIX, "field", "model", "method", "residual_percent",
        "residual_cv_percent", "coverage_percent", "predicted_norm_error_percent", "predicted_direction_error_deg",
        "predicted_heading_error_deg", "n_readings", "n_outliers")


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                       silence_logs=50)
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()


def device(i, n=400, offset=(0.3, -0.2, 0.1), scale=(1.05, 0.97, 1.0), seed=None):
    return simulate(n, field=50.0, offset=(offset[0] + 0.004 * (i % 5), offset[1], offset[2]), scale=scale,
                    cross=(0.02, 0.0, -0.01), seed=seed if seed is not None else i).raw


def write_csv(path, xyz):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, xyz, delimiter=",", header="x,y,z", comments="", fmt="%.17g")


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Good devices (two of them in two sessions), and corrupt, empty, constant and truncated files."""
    root = tmp_path_factory.mktemp("fleet")
    d = root / "line"
    for i in range(8):
        write_csv(d / f"unit{i:02d}" / "s1.csv", device(i))
    write_csv(d / "unit00" / "s2.csv", device(0, seed=100))
    write_csv(d / "unit01" / "s2.csv", device(1, seed=101))
    (d / "corrupt").mkdir()
    (d / "corrupt" / "s1.csv").write_bytes(b"x,y,z\n1,2,3\n\x00\x01\x02\xff binary junk\n")
    (d / "empty").mkdir()
    (d / "empty" / "s1.csv").write_text("")
    write_csv(d / "constant" / "s1.csv", np.tile([10.0, -4.0, 30.0], (400, 1)))
    write_csv(d / "few" / "s1.csv", device(3)[:5])
    return d


PATTERN = r"(?P<device>[^/]+)/(?P<session>[^/]+)\.csv$"


def fit_cli(path, capsys, *extra):
    """``spherecal fit PATH --json``: (exit code, calibration dict or None, stderr)."""
    capsys.readouterr()
    code = cli(["fit", str(path), "--json", *extra])
    out, err = capsys.readouterr()
    return code, (json.loads(out.splitlines()[0]) if code == 0 else None), err


def assert_same_as_fit(row, cal):
    q = cal["quality"]
    want = {"offset_x": cal["offset"][0], "offset_y": cal["offset"][1], "offset_z": cal["offset"][2],
            **{f"matrix_{i}{j}": cal["matrix"][i][j] for i in range(3) for j in range(3)}, "field": cal["field"],
            "model": cal["model"], "method": cal["method"], "residual_percent": q["residual_rms_percent"],
            "residual_cv_percent": q["residual_rms_cv_percent"], "coverage_percent": q["coverage_percent"],
            "predicted_norm_error_percent": q["predicted_norm_error_percent"],
            "predicted_direction_error_deg": q["predicted_direction_error_deg"],
            "predicted_heading_error_deg": q["predicted_heading_error_deg"], "n_readings": q["n_samples"],
            "n_outliers": q["n_outliers"]}
    for k in SAME:
        assert row[k] == want[k], (row["device"], k, row[k], want[k])  # identical, not close
    assert list(row["warnings"])[:len(q["warnings"])] == list(q["warnings"])


def test_rows_equal_spherecal_fit_and_bad_files_are_rows(folder, client, tmp_path, capsys):
    # one device streamed (the path a file above spherecal.io.STREAM_BYTES takes), one with its own field
    st = tmp_path / "devices.csv"
    st.write_text('device,session,stream,field,axes\nunit02,,true,,\nunit03,s1,,48.5,\nunit01,s2,,,"-Y,+X,+Z"\n')
    out = tmp_path / "cal.parquet"
    res = fleet.run(str(folder), str(out), device_pattern=PATTERN, settings_table=str(st), client=client, batch=3)
    rows = {(r["device"], r["session"]): r for r in table.read_table(str(out))}
    assert len(rows) == 14 and res.fitted == 14
    for (dev, sess), r in rows.items():
        path = folder / dev / f"{sess}.csv"
        extra = {"unit02": ["--stream"], "unit03": ["--field", "48.5"]}.get(dev, [])
        if (dev, sess) == ("unit01", "s2"):
            extra = ["--axes=-Y,+X,+Z"]
        code, cal, err = fit_cli(path, capsys, *extra)
        assert r["input"] == str(path) and r["input_sha256"] == __import__("hashlib").sha256(path.read_bytes()).hexdigest()
        assert r["spherecal_version"] and r["finished_at"] and r["seconds"] > 0
        if code == 0:
            assert r["status"] == "ok", r["message"]
            assert_same_as_fit(r, cal)
        else:  # the same refusal or error as the command, with its message
            assert r["status"] == {3: "refused", 2: "error"}[code], (dev, r["status"], code)
            assert r["message"][:60] in err
    assert rows[("constant", "s1")]["status"] == "refused" and rows[("few", "s1")]["status"] == "refused"
    assert rows[("corrupt", "s1")]["status"] == "error" and rows[("empty", "s1")]["status"] == "error"
    assert json.loads(rows[("unit03", "s1")]["settings"]) == {"field": 48.5} and rows[("unit03", "s1")]["field"] == 48.5
    assert json.loads(rows[("unit01", "s2")]["settings"]) == {"axes": "-Y,+X,+Z"}
    assert json.loads(rows[("unit01", "s1")]["settings"]) == {}  # a session row holds for that session only
    # QA files beside the table, bad units flagged with their reason
    qa = json.loads(Path(fleet.qa_paths(str(out))[0]).read_text())
    kinds = {(f["device"], f["kind"]) for f in qa["flags"]}
    assert {("constant", "refused"), ("corrupt", "error"), ("empty", "error")} <= kinds
    assert qa["counts"] == {"ok": 10, "refused": 2, "error": 2}
    with open(fleet.qa_paths(str(out))[1]) as fh:
        assert {r["device"] for r in csv.DictReader(fh)} >= {"constant", "corrupt", "empty", "few"}


def test_resume_skips_unchanged_inputs(folder, client, tmp_path):
    work = tmp_path / "line"
    shutil.copytree(folder, work)
    out = tmp_path / "cal.jsonl"
    first = fleet.run(str(work), str(out), device_pattern=PATTERN, client=client)
    assert first.fitted == 14 and first.resumed == 0
    before = {(r["device"], r["session"]): r for r in table.read_table(str(out))}
    again = fleet.run(str(work), str(out), device_pattern=PATTERN, client=client, resume=True)
    # ok and refused rows are kept as they were; the 2 error rows are tried again
    assert again.resumed == 12 and again.fitted == 2
    after = {(r["device"], r["session"]): r for r in table.read_table(str(out))}
    assert after[("unit04", "s1")] == before[("unit04", "s1")]
    write_csv(work / "unit04" / "s1.csv", device(4, seed=44))  # a re-recorded unit: fitted again
    third = fleet.run(str(work), str(out), device_pattern=PATTERN, client=client, resume=True)
    assert third.fitted == 2 + 1
    new = {(r["device"], r["session"]): r for r in table.read_table(str(out))}
    assert new[("unit04", "s1")]["input_sha256"] != before[("unit04", "s1")]["input_sha256"]
    assert new[("unit04", "s1")]["offset_x"] != before[("unit04", "s1")]["offset_x"]
    assert new[("unit05", "s1")] == before[("unit05", "s1")]
    changed = fleet.run(str(work), str(out), device_pattern=PATTERN, client=client, resume=True,
                        settings={"model": "axis"})  # other settings: every unit fitted again
    assert changed.resumed == 0


def test_killed_worker_mid_job_completes(tmp_path):
    d = tmp_path / "many"
    for i in range(40):
        write_csv(d / f"d{i:02d}.csv", device(i, n=300))
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                       silence_logs=50)
    killed = []
    with distributed.Client(cluster) as c:
        pids = c.run(os.getpid)

        def kill_one(done, total):
            if not killed:  # after the first batch: SIGKILL one worker process while the others run
                pid = sorted(pids.values())[0]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)

        res = fleet.run(str(d), None, client=c, batch=1, on_batch=kill_one)
        alive = set(c.run(os.getpid).values())
    cluster.close()
    assert killed and killed[0] not in alive
    assert len(res.rows) == 40 and all(r["status"] == "ok" for r in res.rows), [r["message"] for r in res.rows][:3]
    # which live worker did the rest is the scheduler's race (a fit of 300 readings takes a few ms: the
    # survivor may finish all 39 batches before the nanny's replacement starts), but none came from the
    # killed one after the kill: only the batch fetched before it can carry its pid
    assert sum(r["worker"].endswith(f":{killed[0]}") for r in res.rows) <= 1


def write_dataset(root, n_devices, n=150):
    """A hive-partitioned dataset (device=...) and one flat file with every device, same readings."""
    xs, devs, sess, t = [], [], [], []
    for i in range(n_devices):
        raw = device(i, n=n, offset=(0.3 + (0.2 if i == 7 else 0.0), -0.2, 0.1))
        xs.append(raw)
        devs += [f"sn{i:04d}"] * n
        sess += ["2026-12-01"] * n
        t.append(np.arange(n) / 50.0)
    xyz = np.concatenate(xs)
    tab = pa.table({"device": devs, "session": sess, "time": np.concatenate(t), "mx": xyz[:, 0], "my": xyz[:, 1],
                    "mz": xyz[:, 2]})
    pds.write_dataset(tab, str(root / "hive"), format="parquet", partitioning=["device"], partitioning_flavor="hive",
                      max_rows_per_group=1 << 20)
    pq.write_table(tab, str(root / "flat.parquet"), row_group_size=20 * n)
    return xs


def test_parquet_dataset_of_1000_devices(client, tmp_path, capsys):
    xs = write_dataset(tmp_path, 1000)
    out = tmp_path / "cal.parquet"
    res = fleet.run("file://" + str(tmp_path / "hive"), str(out), device_column="device", session_column="session",
                    settings={"method": "algebraic", "columns": "mx,my,mz"}, client=client)
    rows = table.read_table(str(out))
    assert len(rows) == 1000 and all(r["status"] == "ok" for r in rows)
    assert [r["device"] for r in rows] == [f"sn{i:04d}" for i in range(1000)] and rows[0]["session"] == "2026-12-01"
    # a device's row equals spherecal fit on its readings (written exactly, as .npy)
    for i in (0, 7, 513, 999):
        p = tmp_path / f"sn{i:04d}.npy"
        np.save(p, xs[i])
        code, cal, _ = fit_cli(p, capsys, "--method", "algebraic")
        assert code == 0
        assert_same_as_fit(rows[i], cal)
    # the planted unit (offset 0.2 of the field beyond the fleet's) is the one outlier of offset_x
    out_x = {f["device"] for f in res.qa["flags"] if f["parameter"] == "offset_x"}
    assert out_x == {"sn0007"}
    # the same dataset as one flat file (devices read from the column on the workers): the same rows
    flat = fleet.run(str(tmp_path / "flat.parquet"), None, device_column="device", session_column="session",
                     settings={"method": "algebraic", "columns": "mx,my,mz"}, client=client)
    for a, b in zip(rows[::97], [r for r in flat.rows][::97]):
        # the same readings (hash), the same numbers to the last few bits: numpy's sums depend on where an
        # array starts in memory (SIMD lanes), which differs between a partition and a filtered flat file
        assert (a["device"], a["input_sha256"]) == (b["device"], b["input_sha256"])
        assert np.allclose([a["offset_x"], a["matrix_11"]], [b["offset_x"], b["matrix_11"]], rtol=1e-12, atol=0)


def test_drift_and_report(folder, client, tmp_path):
    work = tmp_path / "line"
    shutil.copytree(folder, work)
    old = tmp_path / "old.parquet"
    fleet.run(str(work), str(old), device_pattern=PATTERN, client=client)
    # unit05 now has a magnet nearby: offset +3 % of the field on x
    write_csv(work / "unit05" / "s1.csv", device(5) + np.array([1.5, 0.0, 0.0]))
    new = tmp_path / "new.parquet"
    rep = tmp_path / "fleet.html"
    res = fleet.run(str(work), str(new), device_pattern=PATTERN, client=client, previous=str(old), report=str(rep))
    drift = {(f["device"], f["parameter"]): f["value"] for f in res.qa["flags"] if f["kind"] == "drift"}
    # 1.5 raw units through a gain of 1/1.05, in % of 50: 2.86 %; a level compass then turns up to asin(2.86 %)
    assert set(drift) == {("unit05", "offset_change_percent"), ("unit05", "heading_change_deg")}
    assert drift[("unit05", "offset_change_percent")] == pytest.approx(100 * 1.5 / 1.05 / 50, rel=0.03)
    assert drift[("unit05", "heading_change_deg")] == pytest.approx(np.degrees(np.arcsin(0.0286)), rel=0.05)
    unchanged = [d for d in res.qa["drift"] if d["device"] == "unit06"][0]
    assert unchanged["offset_change_percent"] == 0 and unchanged["heading_change_deg"] == pytest.approx(0, abs=1e-9)
    page = rep.read_text()
    assert "class='fleet-hist'" in page and "unit05" in page and "constant" in page


def test_heading_drift_of_a_rotated_matrix():
    from spherecal.fleet.qa import drift

    def row(M, b):
        return {**{f"matrix_{i}{j}": M[i, j] for i in range(3) for j in range(3)},
                **{f"offset_{a}": v for a, v in zip("xyz", b)}, "field": 50.0}

    a = np.radians(2.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    M = np.diag([1.02, 0.98, 1.0])
    off, head = drift(row(R @ M, [1, 2, 3]), row(M, [1, 2, 3]))
    assert off == pytest.approx(0.0, abs=1e-12) and head == pytest.approx(2.0, abs=1e-9)


def test_cli_on_separate_scheduler_and_worker_processes(folder, client, tmp_path):
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        for _ in range(200):
            if sched_file.exists() and sched_file.stat().st_size:
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([str(BIN / "dask"), "worker", "--scheduler-file", str(sched_file), "--nworkers",
                                       "1", "--nthreads", "1", "--no-dashboard"], env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        out = tmp_path / "cal.csv"
        # the README's recipe: --scheduler takes the scheduler's file, waits for a worker, and says where it joined
        r = subprocess.run([str(BIN / "spherecal"), "fleet", str(folder), "-o", str(out), "--device-pattern", PATTERN,
                            "--scheduler", str(sched_file)], capture_output=True, text=True, timeout=120, env=env)
        assert r.returncode == 0, r.stderr
        assert f"joined the Dask scheduler {address} (1 worker)" in r.stderr
        assert "14 unit(s)" in r.stdout and "2 refused, 2 error" in r.stdout
        rows = {(x["device"], x["session"]): x for x in table.read_table(str(out))}
        assert len(rows) == 14 and len({x["worker"] for x in rows.values() if x["status"] == "ok"}) == 1
        # the same numbers as a local run (CSV keeps every digit)
        local = {(x["device"], x["session"]): x for x in fleet.run(str(folder), None, device_pattern=PATTERN,
                                                                   client=client).rows}
        for k, x in rows.items():
            assert x["status"] == local[k]["status"]
            if x["status"] == "ok":
                assert all(x[c] == local[k][c] for c in SAME), k
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def test_bad_usage_is_one_line_exit_2(folder, tmp_path, capsys):
    cases = [(["fleet", str(folder), "-o", str(tmp_path / "x.parquet"), "--device-pattern", "(?P<dev>x"], "--device-pattern"),
             (["fleet", str(folder), "-o", str(tmp_path / "x.parquet"), "--device-pattern", "(?P<unit>[^/]+)"],
              "named group (?P<device>"),
             (["fleet", str(tmp_path / "nothing-here"), "-o", str(tmp_path / "x.parquet")], "found nothing to read"),
             (["fleet", str(folder), "-o", str(tmp_path / "no" / "x.parquet")], "does not exist"),
             (["fleet", str(folder), "-o", str(tmp_path / "x.parquet"), "--scheduler", "tcp://127.0.0.1:9"],
              "cannot reach a Dask scheduler")]
    bad = tmp_path / "bad.csv"
    bad.write_text("device,feild\nunit01,50\n")
    cases.append((["fleet", str(folder), "-o", str(tmp_path / "x.parquet"), "--settings", str(bad), "--workers", "1"],
                  "unknown column(s) feild"))
    for argv, text in cases:
        capsys.readouterr()
        assert cli(argv) == 2, argv
        err = capsys.readouterr().err
        assert text in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


def test_defaults_are_those_of_spherecal_fit():
    from spherecal.cli.main import build_parser
    from spherecal.fleet.recording import DEFAULTS

    args = build_parser().parse_args(["fit", "x.csv"])
    assert {k: getattr(args, k) for k in DEFAULTS} == DEFAULTS


def test_a_changed_recording_is_refused_with_its_reason_and_changes(client, tmp_path):
    # the verdicts of spherecal fit, row by row: a unit whose board was remounted during its session is
    # refused as 'changed' with what moved; a stationary one is fitted with no change
    from spherecal.simulate_hand import simulate_hand, with_change

    d = tmp_path / "line"
    recs = {"calm": simulate_hand(2000, seed=1), "remounted": with_change(simulate_hand(2000, seed=2), "jump", 0.1)}
    for name, rec in recs.items():
        (d / name).mkdir(parents=True)
        np.savetxt(d / name / "s1.csv", np.column_stack([rec.time, rec.raw]), delimiter=",", header="t_s,x,y,z",
                   comments="", fmt="%.9g")
    out = tmp_path / "cal.parquet"
    fleet.run(str(d), str(out), device_pattern=PATTERN, client=client)
    rows = {r["device"]: r for r in table.read_table(str(out))}
    assert rows["calm"]["status"] == "ok" and list(rows["calm"]["changes"]) == [] and list(rows["calm"]["reasons"]) == []
    r = rows["remounted"]
    assert r["status"] == "refused" and list(r["reasons"]) == ["changed"]
    assert len(r["changes"]) == 1 and "the offset by" in r["changes"][0] and "(t = " in r["changes"][0]
    qa = json.loads(Path(fleet.qa_paths(str(out))[0]).read_text())
    assert qa["reasons"] == {"changed": 1}


def test_rows_without_a_device_id_are_left_out_and_said(client, tmp_path):
    """Null, NaN or blank device ids belong to no device: no unit named "None", a note naming the files."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(3)
    n = 400
    raws = [simulate(n, field=50.0, noise=0.004, seed=40 + i).raw for i in range(3)]
    devs = ["a"] * n + ["b"] * n + [None] * n
    xyz = np.concatenate(raws)
    pq.write_table(pa.table({"device": devs, "mx": xyz[:, 0], "my": xyz[:, 1], "mz": xyz[:, 2]}),
                   str(tmp_path / "flat.parquet"))
    res = fleet.run(str(tmp_path / "flat.parquet"), None, device_column="device",
                    settings={"method": "algebraic", "columns": "mx,my,mz"}, client=client)
    assert sorted(r["device"] for r in res.rows) == ["a", "b"]
    assert any("device is empty" in n_ and "left out" in n_ for n_ in res.notes)
    del rng
