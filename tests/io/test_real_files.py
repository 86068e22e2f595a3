"""Files as loggers and spreadsheets write them: each read right (the same calibration as the plain
file), or refused with exit 2 and the fix. Never "no data found" for a file that holds data, never a
hang, never a traceback."""

import datetime as dt
import json
import os
import threading

import numpy as np
import pytest

from spherecal.cli.main import main
from spherecal.simulate import simulate

SIM = simulate(800, field=48.0, offset=(0.3, -0.2, 0.5), noise=0.004, seed=1)
X = SIM.raw
TRUE_OFFSET = np.array([0.3, -0.2, 0.5]) * 48.0


def _rows(fmt="{:.4f}", sep=","):
    return [sep.join(fmt.format(v) for v in r) for r in X]


def iso_label(p):
    t0 = dt.datetime(2026, 5, 1, 12, 0, 0)
    lines = ["time,label,mx,my,mz"] + [
        f"{(t0 + dt.timedelta(seconds=i * 0.02)).isoformat(timespec='milliseconds')}Z,run {i % 3},{r}"
        for i, r in enumerate(_rows())]
    p.write_text("\n".join(lines) + "\n")


def trailing(p):
    p.write_text("".join(r + ",\n" for r in _rows()))


def long_comment(p):
    p.write_text("# settings: " + "a=1;" * 20000 + "\nmx,my,mz\n" + "\n".join(_rows()) + "\n")


def decimal_comma(p):
    p.write_text("mx;my;mz\n" + "\n".join(r.replace(".", ",") for r in _rows(sep=";")) + "\n")


def wide(p):
    pad = ",".join(["0"] * 29997)
    p.write_text(",".join([f"c{i}" for i in range(29997)] + ["mx", "my", "mz"]) + "\n"
                 + "".join(f"{pad},{r}\n" for r in _rows()[:300]))


def every_tenth(p):
    lines = ["t,ax,ay,az,mx,my,mz"]
    rows = _rows()
    for i in range(8000):
        lines.append(f"{i * 0.002:.3f},0.01,0.02,1.00," + (rows[i // 10] if i % 10 == 0 else ",,"))
    p.write_text("\n".join(lines) + "\n")


def quoted_label(p):
    p.write_text('note,mx,my,mz\n' + "".join(f'"turn, slowly",{r}\n' for r in _rows()))


def time_of_day(p):
    p.write_text("time;mx;my;mz\n" + "".join(f"12:00:{i * 0.05:06.3f};{r}\n"
                                             for i, r in enumerate(_rows(sep=";")[:1000])))


def utf32(p):
    p.write_bytes(("mx,my,mz\n" + "\n".join(_rows()) + "\n").encode("utf-32"))


def utf16(p):
    p.write_bytes(("mx,my,mz\n" + "\n".join(_rows()) + "\n").encode("utf-16"))


READ = [iso_label, trailing, long_comment, decimal_comma, wide, every_tenth, quoted_label, time_of_day, utf32, utf16]


@pytest.mark.parametrize("make", READ, ids=[f.__name__ for f in READ])
def test_read_right(tmp_path, capsys, make):
    p = tmp_path / f"{make.__name__}.csv"
    make(p)
    rc = main(["fit", str(p), "--sensor", "magnetometer", "--units", "uT", "--json", "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "Traceback" not in cap.err and "internal error" not in cap.err
    cal = json.loads(cap.out)
    assert np.abs(np.array(cal["offset"]) - TRUE_OFFSET).max() < 0.2  # 0.4 % of the field, the noise's reach
    n = {"wide": 300, "time_of_day": 800}.get(make.__name__, 800)
    assert cal["quality"]["n_samples"] == min(n, 800)


def test_every_tenth_row_says_what_was_skipped(tmp_path, capsys):
    p = tmp_path / "sparse.csv"
    every_tenth(p)
    assert main(["fit", str(p), "--sensor", "magnetometer", "--units", "uT"]) == 0
    assert "7200 rows without mx,my,mz were skipped" in capsys.readouterr().err


def test_an_iso_time_column_is_read_as_seconds(tmp_path):
    from spherecal import io

    p = tmp_path / "iso.csv"
    iso_label(p)
    rec = io.read(p)
    assert rec.columns == ["mx", "my", "mz"] and np.allclose(np.diff(rec.time), 0.02, atol=1e-5)


def test_rotating_delimiters_are_named(tmp_path, capsys):
    p = tmp_path / "rot.csv"
    seps = [",", ";", "\t"]
    p.write_text("".join(seps[i % 3].join(f"{v:.4f}" for v in r) + "\n" for i, r in enumerate(X)))
    assert main(["fit", str(p), "--units", "uT"]) == 2
    err = capsys.readouterr().err
    assert "different delimiters" in err and "one delimiter" in err


def test_a_bad_field_in_a_loose_file_names_its_line(tmp_path, capsys):
    p = tmp_path / "bad.csv"
    rows = [f"x{i},{r}" for i, r in enumerate(_rows())]
    rows[300] = "x300,1.0,oops,2.0"
    p.write_text("label,mx,my,mz\n" + "\n".join(rows) + "\n")
    assert main(["fit", str(p), "--units", "uT"]) == 2
    err = capsys.readouterr().err
    assert "line 302" in err and "'oops'" in err


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes on this system")
def test_a_named_pipe_is_read_once_without_hanging(tmp_path, capsys):
    p = tmp_path / "pipe.csv"
    os.mkfifo(p)
    text = "mx,my,mz\n" + "\n".join(_rows()) + "\n"

    def writer():
        with open(p, "w") as fh:  # blocks until the reader opens the pipe, as a logger would
            fh.write(text)

    th = threading.Thread(target=writer, daemon=True)
    th.start()
    rc = main(["fit", str(p), "--units", "uT", "--json", "--quiet"])
    th.join(10)
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert np.abs(np.array(json.loads(cap.out)["offset"]) - TRUE_OFFSET).max() < 0.2


def test_accelerometer_counts_stated_as_m_s2_name_the_sensitivity(tmp_path, capsys):
    acc = simulate(600, field=1.0, noise=0.003, seed=2, offset=(0.02, -0.01, 0.03))
    p = tmp_path / "acc.csv"
    np.savetxt(p, np.round(acc.raw * 2048), delimiter=",", header="ax,ay,az", comments="", fmt="%d")
    assert main(["fit", str(p), "--sensor", "accelerometer", "--units", "m/s^2"]) == 2
    assert "--units counts --lsb-per-g 2048" in capsys.readouterr().err


def test_a_still_log_with_its_unit_is_said_not_to_have_moved(tmp_path, capsys):
    rng = np.random.default_rng(1)
    p = tmp_path / "still.csv"
    np.savetxt(p, np.array([20.0, -30.0, 25.0]) + rng.normal(0, 0.2, (500, 3)), delimiter=",", header="mx,my,mz",
               comments="", fmt="%.4f")
    assert main(["fit", str(p), "--sensor", "magnetometer", "--units", "uT"]) == 3
    err = capsys.readouterr().err
    assert "never moved" in err and "gauss" not in err
