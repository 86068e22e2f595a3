"""Hostile inputs to every command that reads a file or a calibration, table-driven.

Each case runs the real command line (``spherecal.cli.main.main``) in a folder of prepared files and
asserts: the exit code; for a failure, exactly one line on stderr of the form ``spherecal CMD: error:
...`` saying what is wrong (matched by the case's pattern) and no traceback anywhere; any JSON printed
or written is strict (no NaN / Infinity); no CSV written holds ``nan`` or ``inf``; and no file that
existed before the command changed, and no file (nor temporary file) appeared that the case does not
expect. A few cases run in a real subprocess, where stdout, stderr and the exit status are the
operating system's.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from spherecal import Calibration, fit
from spherecal.cli.main import main
from spherecal.simulate import simulate

HAVE_FULL = os.path.exists("/dev/full")


# ------------------------------------------------------------------------------- the prepared folder
def _csv(path, a, header="x,y,z", fmt="%.6f"):
    np.savetxt(path, a, delimiter=",", header=header, comments="", fmt=fmt)


def _cal_variant(base: dict, path: Path, **change):
    d = json.loads(json.dumps(base))
    d.update(change)
    path.write_text(json.dumps(d))


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    w = tmp_path_factory.mktemp("hostile")
    mag = simulate(800, field=48.0, offset=(0.3, -0.2, 0.5), scale=(1.05, 0.97, 1.0), noise=0.004, seed=3)
    acc = simulate(800, field=1.0, offset=(0.02, -0.01, 0.03), scale=(1.01, 0.99, 1.0), noise=0.003, seed=4)
    _csv(w / "rec.csv", mag.raw)
    _csv(w / "acc.csv", acc.raw)
    _csv(w / "pair.csv", np.column_stack([acc.raw, mag.raw]), header="ax,ay,az,mx,my,mz")
    from spherecal.simulate import simulate_vehicle

    veh = simulate_vehicle("yaw10", seconds=20.0, seed=5)
    _csv(w / "vehicle.csv", np.column_stack([veh.time, veh.raw, veh.gyro]), header="t_s,mx,my,mz,gx,gy,gz", fmt="%.9g")
    cal = fit(mag.raw, sensor="magnetometer", units="uT")
    cal.save(w / "cal.json")
    base = cal.to_dict()
    Calibration.from_offset_matrix([0.02, -0.01, 0.03], np.eye(3), 1.0, sensor="accelerometer",
                                   units="g").save(w / "acc_cal.json")
    # readings
    np.save(w / "str.npy", np.array([["a", "b", "c"]] * 20))
    np.save(w / "cplx.npy", mag.raw.astype(complex) + 1j)
    np.save(w / "struct.npy", np.zeros(20, dtype=[("x", float), ("y", float), ("z", float)]))
    np.save(w / "obj.npy", np.array([[1, 2, 3]] * 20, dtype=object), allow_pickle=True)
    np.save(w / "big.npy", mag.raw * 1e298)
    _csv(w / "big.csv", mag.raw * 1e298, fmt="%.9g")
    _csv(w / "tiny.csv", mag.raw * 1e-302, fmt="%.9g")
    _csv(w / "bigpair.csv", np.column_stack([acc.raw, mag.raw * 1e299]), header="ax,ay,az,mx,my,mz", fmt="%.9g")
    (w / "bin.dat").write_bytes(bytes(range(256)) * 16)
    (w / "bom.csv").write_bytes(b"\xef\xbb\xbf" + (w / "rec.csv").read_bytes())
    (w / "u16.csv").write_text((w / "rec.csv").read_text(), encoding="utf-16")
    (w / "latin1.txt").write_bytes("A = [\xe9 1 0 0]".encode("latin-1"))
    (w / "empty.csv").write_text("")
    (w / "nan.csv").write_text("x,y,z\n" + "nan,nan,nan\n" * 50)
    (w / "const.csv").write_text("x,y,z\n" + "1,2,3\n" * 50)
    (w / "headeronly.csv").write_text("x,y,z\n")
    (w / "ragged.csv").write_text("x,y,z\n" + "1,2,3\n" * 10 + "4,5\n" + "1,2,3\n" * 10)
    u = mag.raw
    _csv(w / "cols3.csv", np.column_stack([u, u * 2, u * 3]), header="mag_x,mag_y,mag_z,magx,magy,magz,x,y,z")
    _csv(w / "cols2.csv", np.column_stack([u, u * 2]), header="mag_x,mag_y,mag_z,magx,magy,magz")
    # a bad row at line 300 000 of a long recording, and a reading too large to calibrate after 25 000
    rows = np.tile(mag.raw, (375, 1))[:299_998]
    with open(w / "badrow.csv", "w") as fh:
        fh.write("x,y,z\n")
        np.savetxt(fh, rows, delimiter=",", fmt="%.3f")
        fh.write("1.0,oops,3.0\n")
        np.savetxt(fh, rows[:100], delimiter=",", fmt="%.3f")
    far = np.vstack([np.tile(mag.raw, (32, 1))[:25_000], [[1e305, 0.0, 0.0]], mag.raw[:100]])
    _csv(w / "far.csv", far, fmt="%.9g")
    nanrows = mag.raw.copy()
    nanrows[[5, 77, 300]] = np.nan
    _csv(w / "nanrows.csv", nanrows)
    # calibrations
    _cal_variant(base, w / "gyro.json", sensor="gyro")
    _cal_variant(base, w / "field_str.json", field="50")
    _cal_variant(base, w / "units_list.json", units=["uT"])
    _cal_variant(base, w / "units_str.json", units="uT")
    _cal_variant(base, w / "meta_list.json", metadata=[1, 2, 3])
    _cal_variant(base, w / "meta_str.json", metadata="x")
    _cal_variant(base, w / "version_true.json", version=True)
    _cal_variant(base, w / "newer.json", version=99)
    _cal_variant(base, w / "offset_str.json", offset=["1", "2", "3"])
    _cal_variant(base, w / "quality_bad.json", quality={"covariance": [[1.0]]})
    _cal_variant(base, w / "quality_str.json", quality={"residual_rms_percent": "low"})
    _cal_variant(base, w / "c308.json", offset=[1e308, 0, 0])
    _cal_variant(base, w / "c5.json", field=base["field"] * 5)
    _cal_variant(base, w / "evil.json", metadata={"source": {"name": "x\nCOMPASS_OFS_X,9999\n*/ int evil; /*"}})
    deep = {}
    for _ in range(100):
        deep = {"a": deep}
    _cal_variant(base, w / "deepmeta.json", metadata=deep)
    text = json.dumps(base)
    (w / "bigint.json").write_text(text.replace(f'"field": {json.dumps(base["field"])}', '"field": ' + "9" * 5000))
    (w / "bigint4000.json").write_text(text.replace(f'"field": {json.dumps(base["field"])}', '"field": ' + "9" * 4000))
    (w / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    (w / "bin.json").write_bytes(b"\x00\xff\xfe" * 100)
    (w / "notutf8.json").write_bytes(text.replace("magnetometer", "magn\xe9tometer").encode("latin-1"))
    (w / "array.json").write_text("[1, 2, 3]")
    (w / "emptycal.json").write_text("")
    # exported texts, cut or damaged
    from spherecal.export import export

    param = export(cal, "ardupilot")[0]
    (w / "partial.param").write_text("\n".join(ln for ln in param.splitlines() if "DIA" not in ln))
    px4 = export(cal, "px4")[0]
    (w / "partial.params").write_text("\n".join(ln for ln in px4.splitlines() if "YSCALE" not in ln))
    (w / "m2.m").write_text("A = [1 0; 0 1];\nb = [0 0];\n")
    mag_txt = export(cal, "magneto")[0]
    (w / "cut_magneto.txt").write_text(mag_txt[:mag_txt.index("(A^-1)") + 10])
    (w / "ros4.yaml").write_text("SM: [1, 0, 0, 1]\nbias: [0, 0, 0]\n")
    (w / "short.h").write_text("static const float s_offset[3] = {1.0f, 2.0f};\nstatic const float "
                               "s_matrix[3][3] = {{1,0,0},{0,1,0},{0,0,1}};\n")
    (w / "junk.txt").write_text("hello world\n")
    (w / "badcsv.csv").write_text("offset_x,offset_y\n1,2\n")
    # targets that must survive a failed command
    (w / "precious.json").write_text("precious\n")
    (w / "precious.csv").write_text("precious\n")
    (w / "afile").write_text("not a folder\n")
    (w / "adir").mkdir()
    if HAVE_FULL:
        for name in ("full.json", "full.csv", "full.png", "full.h"):
            (w / name).symlink_to("/dev/full")
    return w


# ------------------------------------------------------------------------------- checks
def _snapshot(w: Path) -> dict:
    snap = {}
    for p in sorted(w.rglob("*")):
        rel = str(p.relative_to(w))
        if p.is_symlink():
            snap[rel] = ("link", os.readlink(p))
        elif p.is_dir():
            snap[rel] = ("dir",)
        else:
            st = p.stat()
            digest = hashlib.sha256(p.read_bytes()).hexdigest() if st.st_size < (1 << 20) else None
            snap[rel] = (st.st_size, st.st_mtime_ns, st.st_ino, digest)
    return snap


def strict_json(text):
    def bad(name):
        raise AssertionError(f"{name} in JSON output")

    return json.loads(text, parse_constant=bad)


def no_nan_csv(text):
    for tok in re.split(r"[,\n]", text.lower()):
        assert tok.strip() not in ("nan", "inf", "-inf", "+inf", "infinity"), tok


@dataclass
class Case:
    id: str
    argv: str
    code: int
    msg: str
    creates: tuple = ()
    setup: object = None
    check: object = None
    needs_full: bool = False


def _no_matplotlib(monkeypatch):
    for k in [k for k in sys.modules if k == "matplotlib" or k.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, k)
    monkeypatch.setitem(sys.modules, "matplotlib", None)


def _check_evil(w, out, err):
    params = [ln for ln in out.splitlines() if ln and not ln.startswith("#")]
    assert len(params) == 10 and not any("9999" in ln for ln in params), params


def _check_nanrows(w, out, err):
    text = (w / "out.csv").read_text()
    no_nan_csv(text)
    rows = text.splitlines()
    assert len(rows) == 801 and rows[6] == ",,,," and rows[78] == ",,,," and rows[301] == ",,,,"


def _check_evil_c(w, out, err):
    assert out.index("int evil") < out.index("*/")  # still inside the header's comment
    assert "\nCOMPASS_OFS_X" not in out


def _check_u16(w, out, err):
    from spherecal.io import read

    strict_json(out)
    assert np.array_equal(read(w / "u16.csv").xyz, read(w / "rec.csv").xyz)


def _check_bom(w, out, err):
    from spherecal.io import read

    strict_json(out)
    assert np.array_equal(read(w / "bom.csv").xyz, read(w / "rec.csv").xyz)


CASES = [
    # ---- fit: outputs
    Case("fit-o-missing-folder", "fit {w}/rec.csv -o {w}/missing/a.json", 2, r"folder .*missing does not exist"),
    Case("fit-o-full-disk", "fit {w}/rec.csv -o {w}/full.json", 2, r"No space left on device", needs_full=True),
    Case("fit-o-second-bad-format", "fit {w}/rec.csv -o {w}/a.json -o {w}/b.xyz", 2, r"cannot tell the format"),
    Case("fit-o-is-the-input", "fit {w}/rec.csv -o {w}/rec.csv", 2, r"also an input"),
    Case("fit-o-twice", "fit {w}/rec.csv -o {w}/precious.json -o {w}/./precious.json", 2, r"same file"),
    Case("fit-o-folder", "fit {w}/rec.csv -o {w}/adir", 2, r"is a folder"),
    Case("fit-o-badrow-keeps-old", "fit {w}/badrow.csv -o {w}/precious.json", 2, r"line 300000: expected 3 numbers"),
    # ---- fit: readings
    Case("fit-missing-file", "fit {w}/nope.csv", 2, r"no such file"),
    Case("fit-npy-strings", "fit {w}/str.npy", 2, r"holds text"),
    Case("fit-npy-complex", "fit {w}/cplx.npy", 2, r"complex numbers"),
    Case("fit-npy-structured", "fit {w}/struct.npy", 2, r"structured array"),
    Case("fit-npy-pickle", "fit {w}/obj.npy", 2, r"not a readable NumPy"),
    Case("fit-1e300", "fit {w}/big.csv", 2, r"readings are about \S+e\+(299|300), outside the range.*divide them by 1e29\d"),
    Case("fit-1e300-npy", "fit {w}/big.npy", 2, r"outside the range"),
    Case("fit-1e-300", "fit {w}/tiny.csv", 2, r"readings are about .*e-30\d, outside the range.*multiply"),
    Case("fit-stream-1e300", "fit {w}/big.csv --stream", 2, r"outside the range"),
    Case("fit-stream-1e-300", "fit {w}/tiny.csv --stream", 2, r"outside the range"),
    Case("fit-binary", "fit {w}/bin.dat", 2, r"binary file of unknown format"),
    Case("fit-utf16-read-as-utf8", "fit {w}/u16.csv --json", 0, r"UTF-16 text, read as UTF-8", check=_check_u16),
    Case("fit-utf8-bom-reads-like-utf8", "fit {w}/bom.csv --json", 0, r"^$", check=_check_bom),
    Case("fit-empty", "fit {w}/empty.csv", 2, r"no data found"),
    Case("fit-header-only", "fit {w}/headeronly.csv", 2, r"no data found"),
    Case("fit-ragged", "fit {w}/ragged.csv", 2, r"line 12: expected 3 numbers"),
    Case("fit-all-nan", "fit {w}/nan.csv", 3, r"only 0 usable readings"),
    Case("fit-constant", "fit {w}/const.csv", 3, r"all 50 readings are the same"),
    Case("fit-three-groups-says-which", "fit {w}/cols3.csv --json", 0, r"used the columns x,y,z among"),
    Case("fit-two-groups-asks", "fit {w}/cols2.csv", 2, r"several x/y/z column groups.*--columns"),
    Case("fit-format-dataflash-on-csv", "fit {w}/rec.csv --format dataflash", 2,
         r"does not start like an ArduPilot DataFlash log; it looks like text"),
    Case("fit-format-ulog-on-csv", "fit {w}/rec.csv --format ulog", 2, r"does not start like a PX4 ULog"),
    Case("fit-format-npy-on-csv", "fit {w}/rec.csv --format npy", 2, r"does not start like a NumPy"),
    Case("fit-format-parquet-on-csv", "fit {w}/rec.csv --format parquet", 2, r"does not start like a Parquet"),
    Case("fit-format-rosbag-on-csv", "fit {w}/rec.csv --format rosbag", 2, r"does not start like a ROS bag"),
    # ---- fit: option values
    Case("fit-fs-negative", "fit {w}/acc.csv --sensor accelerometer --fs -5", 2, r"--fs: expected a positive number"),
    Case("fit-fs-zero", "fit {w}/acc.csv --sensor accelerometer --fs 0", 2, r"--fs: expected a positive number"),
    Case("fit-fs-nan", "fit {w}/acc.csv --sensor accelerometer --fs nan", 2, r"--fs: expected a finite number"),
    Case("fit-init-time-nan", "fit {w}/acc.csv --sensor accelerometer --init-time nan", 2, r"--init-time: expected a finite"),
    Case("fit-init-time-negative", "fit {w}/acc.csv --sensor accelerometer --init-time -1", 2,
         r"--init-time: expected a number >= 0"),
    Case("fit-instance-negative", "fit {w}/rec.csv --instance -1", 2, r"--instance: expected a whole number >= 0"),
    Case("fit-field-nan", "fit {w}/rec.csv --field nan", 2, r"field: expected a positive number"),
    Case("fit-location-nan", "fit {w}/rec.csv --sensor magnetometer --location nan,nan", 2, r"--location"),
    Case("fit-location-without-sensor", "fit {w}/rec.csv --location 48,11", 2, r"say which sensor"),
    Case("fit-units-unknown", "fit {w}/rec.csv --units furlong", 2, r"unknown unit 'furlong'"),
    Case("fit-columns-unknown", "fit {w}/rec.csv --columns a,b,c", 2, r"no column named 'a'"),
    Case("fit-axes-bad", "fit {w}/rec.csv --axes X,X,Z", 2, r"axes: expected each of X, Y, Z once"),
    Case("fit-model-bad", "fit {w}/rec.csv --model nope", 2, r"invalid choice"),
    # ---- apply
    Case("apply-o-missing-folder", "apply {w}/cal.json {w}/rec.csv -o {w}/missing/out.csv", 2, r"does not exist"),
    Case("apply-o-is-recording", "apply {w}/cal.json {w}/rec.csv -o {w}/rec.csv", 2, r"also an input"),
    Case("apply-o-is-calibration", "apply {w}/cal.json {w}/rec.csv -o {w}/cal.json", 2, r"also an input"),
    Case("apply-o-full-disk", "apply {w}/cal.json {w}/rec.csv -o {w}/full.csv", 2, r"No space left", needs_full=True),
    Case("apply-badrow-keeps-old-output", "apply {w}/cal.json {w}/badrow.csv -o {w}/precious.csv", 2,
         r"line 300000: expected 3 numbers"),
    Case("apply-far-reading-keeps-old-output", "apply {w}/cal.json {w}/far.csv -o {w}/precious.csv", 2,
         r"reading 25001 .* calibrates to a number too large"),
    Case("apply-far-reading-stdout", "apply {w}/c308.json {w}/rec.csv", 2, r"reading 1 .* too large to hold"),
    Case("apply-other-unit-refused", "apply {w}/c5.json {w}/rec.csv -o {w}/out.csv", 3,
         r"do not fit this calibration: their calibrated magnitude is 0.2 x the field.*--force"),
    Case("apply-accelerometer-cal-on-magnetometer", "apply {w}/acc_cal.json {w}/rec.csv", 3,
         r"do not fit this calibration.*accelerometer"),
    Case("apply-force-writes", "apply {w}/c5.json {w}/rec.csv -o {w}/out.csv --force", 0, r"written anyway: --force",
         creates=("out.csv",)),
    Case("apply-nan-rows-left-empty", "apply {w}/cal.json {w}/nanrows.csv -o {w}/out.csv", 0,
         r"3 readings were not numbers.*left empty", creates=("out.csv",), check=_check_nanrows),
    Case("apply-swapped-arguments", "apply {w}/rec.csv {w}/cal.json", 2, r"is this a recording\?"),
    Case("apply-cal-gyro", "apply {w}/gyro.json {w}/rec.csv", 2, r"sensor: expected .*found 'gyro'"),
    Case("apply-cal-field-string", "apply {w}/field_str.json {w}/rec.csv", 2, r"field: expected a number, found the string '50'"),
    Case("apply-cal-units-list", "apply {w}/units_list.json {w}/rec.csv", 2, r"units: expected an object.*a list"),
    Case("apply-cal-units-string", "apply {w}/units_str.json {w}/rec.csv", 2, r"units: expected an object"),
    Case("apply-cal-metadata-list", "apply {w}/meta_list.json {w}/rec.csv", 2, r"metadata: expected an object, found a list"),
    Case("apply-cal-metadata-string", "apply {w}/meta_str.json {w}/rec.csv", 2, r"metadata: expected an object"),
    Case("apply-cal-5000-digits", "apply {w}/bigint.json {w}/rec.csv", 2, r"thousands of digits"),
    Case("apply-cal-4000-digits", "apply {w}/bigint4000.json {w}/rec.csv", 2, r"field: expected a finite number"),
    Case("apply-cal-deep-nesting", "apply {w}/deep.json {w}/rec.csv", 2, r"nested too deeply"),
    Case("apply-cal-deep-metadata", "apply {w}/deepmeta.json {w}/rec.csv", 2, r"metadata: nested deeper than 64"),
    Case("apply-cal-binary", "apply {w}/bin.json {w}/rec.csv", 2, r"not a text file"),
    Case("apply-cal-not-utf8", "apply {w}/notutf8.json {w}/rec.csv", 2, r"not a text file"),
    Case("apply-cal-array", "apply {w}/array.json {w}/rec.csv", 2, r"expected a JSON object, found a list"),
    Case("apply-cal-empty", "apply {w}/emptycal.json {w}/rec.csv", 2, r"not valid JSON"),
    Case("apply-cal-folder", "apply {w}/adir {w}/rec.csv", 2, r"is a folder"),
    Case("apply-cal-version-bool", "apply {w}/version_true.json {w}/rec.csv", 2, r"integer \"version\""),
    Case("apply-cal-newer", "apply {w}/newer.json {w}/rec.csv", 2, r"version 99 is newer"),
    Case("apply-cal-offset-strings", "apply {w}/offset_str.json {w}/rec.csv", 2, r"offset\[0\]: expected a number"),
    Case("apply-cal-quality-shape", "apply {w}/quality_bad.json {w}/rec.csv", 2, r"quality.covariance: malformed"),
    Case("apply-cal-quality-type", "apply {w}/quality_str.json {w}/rec.csv", 2, r"quality.residual_rms_percent: malformed"),
    Case("apply-npy-strings", "apply {w}/cal.json {w}/str.npy", 2, r"holds text"),
    Case("apply-format-dataflash-on-csv", "apply {w}/cal.json {w}/rec.csv --format dataflash", 2,
         r"does not start like an ArduPilot"),
    Case("apply-binary-recording", "apply {w}/cal.json {w}/bin.dat", 2, r"binary file of unknown format"),
    # ---- export
    Case("export-instance-99", "export {w}/cal.json --to ardupilot --instance 99", 2, r"ardupilot has sensor instances 0 to 2"),
    Case("export-instance-px4-4", "export {w}/cal.json --to px4 --instance 4", 2, r"px4 has sensor instances 0 to 3"),
    Case("export-instance-not-autopilot", "export {w}/cal.json --to c --instance 1", 2, r"only the ardupilot and px4"),
    Case("export-cal-gyro", "export {w}/gyro.json --to c", 2, r"sensor: expected"),
    Case("export-cal-binary", "export {w}/bin.json --to c", 2, r"not a text file"),
    Case("export-o-is-input", "export {w}/cal.json --to json -o {w}/cal.json", 2, r"also an input"),
    Case("export-o-missing-folder", "export {w}/cal.json --to c -o {w}/missing/x.h", 2, r"does not exist"),
    Case("export-o-full-disk", "export {w}/cal.json --to c -o {w}/full.h", 2, r"No space left", needs_full=True),
    Case("export-injection-param", "export {w}/evil.json --to ardupilot", 0, r"", check=_check_evil),
    Case("export-injection-c", "export {w}/evil.json --to c", 0, r"", check=_check_evil_c),
    # ---- convert
    Case("convert-partial-param", "convert {w}/partial.param", 2, r"has no COMPASS_DIA_X .*export the whole calibration again"),
    Case("convert-partial-params", "convert {w}/partial.params", 2, r"has no CAL_MAG0_YSCALE"),
    Case("convert-matlab-2x2", "convert {w}/m2.m", 2, r"expected 9 numbers in A = \[...\]"),
    Case("convert-binary", "convert {w}/bin.dat", 2, r"a binary file"),
    Case("convert-not-utf8", "convert {w}/latin1.txt", 2, r"not UTF-8 text"),
    Case("convert-magneto-cut", "convert {w}/cut_magneto.txt", 2, r"cut short"),
    Case("convert-ros-4-numbers", "convert {w}/ros4.yaml --from ros", 2, r"expected 9 numbers in SM"),
    Case("convert-c-short", "convert {w}/short.h", 2, r"expected 3 offsets and 9 matrix entries"),
    Case("convert-unknown-text", "convert {w}/junk.txt", 2, r"cannot tell the format"),
    Case("convert-csv-bad", "convert {w}/badcsv.csv --from csv", 2, r"must start with 13 numbers"),
    Case("convert-deep-json", "convert {w}/deep.json --from json", 2, r"nested too deeply"),
    Case("convert-o-is-input", "convert {w}/cal.json -o {w}/cal.json", 2, r"also an input"),
    Case("convert-o-missing-folder", "convert {w}/cal.json -o {w}/missing/c.json", 2, r"does not exist"),
    Case("convert-o-full-disk", "convert {w}/cal.json -o {w}/full.json", 2, r"No space left", needs_full=True),
    Case("convert-units-unknown", "convert {w}/partial.param --units furlong", 2, r"unknown unit"),
    # ---- heading
    Case("heading-declination-nan", "heading {w}/cal.json {w}/rec.csv --declination nan", 2, r"--declination: expected a finite"),
    Case("heading-declination-500", "heading {w}/cal.json {w}/rec.csv --declination 500", 2, r"from -180 to 180"),
    Case("heading-accelerometer-cal", "heading {w}/acc_cal.json {w}/rec.csv", 2, r"needs a magnetometer calibration"),
    Case("heading-o-missing-folder", "heading {w}/cal.json {w}/rec.csv -o {w}/missing/h.csv", 2, r"does not exist"),
    Case("heading-other-unit-refused", "heading {w}/c5.json {w}/rec.csv", 3, r"do not fit this calibration"),
    Case("heading-acc-cal-alone", "heading {w}/cal.json {w}/rec.csv --acc-cal {w}/acc_cal.json", 2, r"needs both"),
    Case("heading-forward-bad", "heading {w}/cal.json {w}/rec.csv --forward Q", 2, r"forward: expected one of"),
    Case("heading-cal-deep", "heading {w}/deepmeta.json {w}/rec.csv", 2, r"nested deeper"),
    # ---- fit-pair
    Case("fit-pair-same-outputs", "fit-pair {w}/pair.csv --acc-columns ax,ay,az --mag-columns mx,my,mz "
         "--acc-output {w}/p.json --mag-output {w}/p.json", 2, r"same file"),
    Case("fit-pair-output-is-input", "fit-pair {w}/pair.csv --acc-columns ax,ay,az --mag-columns mx,my,mz "
         "--acc-output {w}/pair.csv", 2, r"also an input"),
    Case("fit-pair-o-missing-folder", "fit-pair {w}/pair.csv --acc-columns ax,ay,az --mag-columns mx,my,mz "
         "--mag-output {w}/missing/m.json", 2, r"--mag-output .* does not exist"),
    Case("fit-pair-fs-zero", "fit-pair {w}/pair.csv --acc-columns ax,ay,az --mag-columns mx,my,mz --fs 0", 2, r"--fs"),
    Case("fit-pair-1e300", "fit-pair {w}/bigpair.csv --acc-columns ax,ay,az --mag-columns mx,my,mz", 2, r"outside the range"),
    Case("fit-pair-binary", "fit-pair {w}/bin.dat --acc-columns 0,1,2 --mag-columns 3,4,5", 2, r"binary"),
    Case("fit-pair-same-columns", "fit-pair {w}/pair.csv --acc-columns ax,ay,az --mag-columns ax,ay,az", 2,
         r"--mag-columns ax,ay,az: the same columns as --acc-columns"),
    Case("fit-pair-column-twice", "fit-pair {w}/pair.csv --acc-columns ax,ax,az --mag-columns mx,my,mz", 2,
         r"--acc-columns ax,ax,az: a column is named twice"),
    Case("fit-pair-axes-two-signs", "fit-pair {w}/pair.csv --acc-columns ax,ay,az --mag-columns mx,my,mz "
         "--mag-axes=+-X,+Y,+Z", 2, r"--mag-axes: axes: expected each of X, Y, Z once"),
    # ---- fit with a gyroscope or covariates
    Case("fit-gyro-file-missing", "fit {w}/vehicle.csv --columns mx,my,mz --gyro-file {w}/none.csv", 2, r"no such file"),
    Case("fit-gyro-columns-two", "fit {w}/vehicle.csv --columns mx,my,mz --gyro-columns gx,gy", 2,
         r"expected three columns"),
    Case("fit-gyro-column-unknown", "fit {w}/vehicle.csv --columns mx,my,mz --gyro-columns gx,gy,nope", 2,
         r"no column named 'nope'"),
    Case("fit-gyro-window-negative", "fit {w}/vehicle.csv --columns mx,my,mz --gyro-columns gx,gy,gz --gyro-window -1",
         2, r"--gyro-window: expected a positive"),
    Case("fit-gyro-window-nan", "fit {w}/vehicle.csv --columns mx,my,mz --gyro-columns gx,gy,gz --gyro-window nan",
         2, r"--gyro-window: expected a finite"),
    Case("fit-gyro-units-unknown", "fit {w}/vehicle.csv --columns mx,my,mz --gyro-columns gx,gy,gz --gyro-units furlong",
         2, r"--gyro-units: invalid choice"),
    Case("fit-gyro-o-missing-folder", "fit {w}/vehicle.csv --columns mx,my,mz --gyro-columns gx,gy,gz "
         "-o {w}/missing/c.json", 2, r"does not exist"),
    Case("fit-covariates-repeated", "fit {w}/vehicle.csv --columns mx,my,mz --covariates gx,gx", 2,
         r"--covariates: expected distinct column names"),
    Case("fit-covariates-unknown", "fit {w}/vehicle.csv --columns mx,my,mz --covariates nope", 2,
         r"--covariates: the column 'nope' could not be read"),
    # ---- plot and report
    Case("plot-offset-1e308", "plot {w}/rec.csv {w}/c308.json -o {w}/p.png --quiet", 2, r"too large to hold"),
    Case("plot-bad-extension", "plot {w}/rec.csv {w}/cal.json -o {w}/p.gif", 2, r"expected \.pdf or \.png or \.svg"),
    Case("plot-o-missing-folder", "plot {w}/rec.csv {w}/cal.json -o {w}/missing/p.png", 2, r"does not exist"),
    Case("plot-o-full-disk", "plot {w}/rec.csv {w}/cal.json -o {w}/full.png --quiet", 2, r"No space left", needs_full=True),
    Case("plot-without-matplotlib", "plot {w}/rec.csv {w}/cal.json -o {w}/p.png", 2, r"needs matplotlib.*pip install",
         setup=_no_matplotlib),
    Case("plot-cal-gyro", "plot {w}/rec.csv {w}/gyro.json -o {w}/p.png", 2, r"sensor: expected"),
    Case("plot-1e300", "plot {w}/big.csv -o {w}/p.png --quiet", 2, r"outside the range"),
    Case("report-without-matplotlib", "report {w}/rec.csv {w}/cal.json -o {w}/r.html", 2, r"needs matplotlib",
         setup=_no_matplotlib),
    Case("report-o-missing-folder", "report {w}/rec.csv {w}/cal.json -o {w}/missing/r.html", 2, r"does not exist"),
    Case("report-bad-extension", "report {w}/rec.csv {w}/cal.json -o {w}/r.pdf", 2, r"expected \.htm or \.html"),
    Case("report-o-is-input", "report {w}/rec.csv {w}/cal.json -o {w}/rec.csv", 2, r"expected \.htm|also an input"),
    Case("report-cal-5000-digits", "report {w}/rec.csv {w}/bigint.json -o {w}/r.html", 2, r"thousands of digits"),
    # ---- live (fails before the server starts)
    Case("live-replay-binary", "live --replay {w}/bin.dat --no-browser", 2, r"binary file"),
    Case("live-replay-npy-strings", "live --replay {w}/str.npy --no-browser", 2, r"holds text"),
    Case("live-rate-negative", "live --replay {w}/rec.csv --rate -5 --no-browser", 2, r"--rate: expected a positive"),
    Case("live-session-dir-is-a-file", "live --replay {w}/rec.csv --session-dir {w}/afile --no-browser", 2, r"not a folder"),
    # ---- simulate (writes files)
    Case("simulate-o-missing-folder", "simulate -o {w}/missing/s.csv", 2, r"does not exist"),
    Case("simulate-o-equals-truth", "simulate -o {w}/s.csv --truth {w}/s.csv", 2, r"same file"),
    Case("demo-o-missing-folder", "demo -o {w}/missing/d.json", 2, r"does not exist"),
    Case("simulate-outliers-2", "simulate -o {w}/s.csv --outliers 2", 2, r"--outliers: expected a number from 0 to 0.9"),
    Case("simulate-vehicle-with-offset", "simulate --vehicle yaw10 --offset 5,5,5 -o {w}/s.csv", 2,
         r"--offset: not an option of --vehicle"),
    Case("simulate-vehicle-with-preset", "simulate --vehicle yaw10 --preset board -o {w}/s.csv", 2, r"two different logs"),
    Case("simulate-vehicle-unknown", "simulate --vehicle submarine -o {w}/s.csv", 2, r"--vehicle: invalid choice"),
    Case("simulate-board-poses-too-many", "simulate --preset board --poses 100000 -o {w}/s.csv", 2,
         r"--poses: expected 6 to 2000 poses"),
    Case("simulate-board-o-missing-folder", "simulate --preset board -o {w}/missing/b.csv", 2, r"does not exist"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile(case, work, capsys, monkeypatch):
    if case.needs_full and not HAVE_FULL:
        pytest.skip("no /dev/full on this system")
    if case.setup:
        case.setup(monkeypatch)
    argv = shlex.split(case.argv.format(w=work))
    before = _snapshot(work)
    try:
        code = main(argv)
        out, err = capsys.readouterr()
        after = _snapshot(work)
        _check_case(case, work, argv, code, out, err, before, after)
    finally:
        for name in case.creates:
            (work / name).unlink(missing_ok=True)


def _check_case(case, work, argv, code, out, err, before, after):
    assert "Traceback" not in out + err
    assert code == case.code, (code, err)
    cmd = argv[0]
    if code != 0:
        lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("warning:", "note:"))]
        assert len(lines) == 1, err
        assert lines[0].startswith(f"spherecal {cmd}: error: "), lines[0]
        assert re.search(case.msg, lines[0]), lines[0]
    else:
        assert re.search(case.msg, err), err
    if out.lstrip().startswith("{"):
        strict_json(out)
    changed = [k for k in before if after.get(k) != before[k]]
    assert not changed, f"pre-existing files changed: {changed}"
    appeared = set(after) - set(before) - set(case.creates)
    assert not appeared, f"unexpected files: {appeared}"
    for name in case.creates:
        assert name in after, f"{name} was not written"
        text = (work / name).read_text()
        if name.endswith(".json"):
            strict_json(text)
        if name.endswith(".csv"):
            no_nan_csv(text)
    if case.check:
        case.check(work, out, err)


def test_the_suite_is_big_enough():
    assert len(CASES) >= 60
    assert len({c.id for c in CASES}) == len(CASES)
    commands = {shlex.split(c.argv)[0] for c in CASES}
    assert commands >= {"fit", "apply", "export", "convert", "heading", "fit-pair", "plot", "report", "live",
                        "simulate"}


# ------------------------------------------------------------------------------- in a real process
def _run(*args, env=None, stdout=subprocess.PIPE, code=None):
    cmd = [sys.executable, *(["-c", code] if code else ["-m", "spherecal"]), *map(str, args)]
    return subprocess.run(cmd, stdout=stdout, stderr=subprocess.PIPE, text=True, env=env)


def test_process_dataflash_on_a_csv_is_one_line(work):
    r = _run("fit", work / "rec.csv", "--format", "dataflash")
    assert r.returncode == 2 and r.stdout == "" and len(r.stderr.splitlines()) == 1


@pytest.mark.skipif(not HAVE_FULL, reason="no /dev/full")
def test_process_stdout_on_a_full_disk(work):
    with open("/dev/full", "w") as full:
        r = _run("export", work / "cal.json", "--to", "c", stdout=full)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.splitlines()) == 1
    assert "No space left" in r.stderr or "cannot read or write" in r.stderr


def test_process_without_matplotlib(work):
    code = ("import sys; sys.modules['matplotlib'] = None; from spherecal.cli.main import main; "
            "sys.exit(main(sys.argv[1:]))")
    r = _run("report", work / "rec.csv", "-o", work / "r.html", code=code)
    assert r.returncode == 2 and r.stderr.strip().endswith("pip install 'spherecal[report]'")
    assert len(r.stderr.splitlines()) == 1 and not (work / "r.html").exists()


def test_process_stream_of_1e300(work):
    r = _run("fit", work / "big.csv", "--stream")
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1 and "outside the range" in r.stderr


def test_process_internal_errors_are_one_line(work, tmp_path):
    code = ("import sys; import spherecal.cli.export as e; from spherecal.cli.main import main; "
            "e.run = lambda a: (_ for _ in ()).throw(ZeroDivisionError('boom')); sys.exit(main(sys.argv[1:]))")
    r = _run("export", work / "cal.json", "--to", "c", code=code)
    assert r.returncode == 1 and "Traceback" not in r.stderr and len(r.stderr.splitlines()) == 1
    assert "internal error: ZeroDivisionError: boom" in r.stderr and "SPHERECAL_DEBUG" in r.stderr


def test_planar_accelerometer_session_is_strict_json(tmp_path, capsys):
    """The case of the issue: "min_separation_deg": NaN in the JSON of the planar session's accelerometer."""
    from tests.conftest import shared

    p = shared("hmc5883l_mpu6050_rotate_z", "mpu6050_accelerometer_export.csv")
    out = tmp_path / "acc.json"
    # the session turns about the vertical only: the accelerometer barely sees gravity change, so
    # the refusal rules hold (exit 3, no file); with --no-checks the fit is written, strict JSON
    assert main(["fit", str(p), "--sensor", "accelerometer", "-o", str(out)]) == 3 and not out.exists()
    capsys.readouterr()
    assert main(["fit", str(p), "--sensor", "accelerometer", "--no-checks", "--json", "-o", str(out)]) == 0
    printed = strict_json(capsys.readouterr().out)
    written = strict_json(out.read_text())
    assert printed["metadata"] == written["metadata"]
    static = written["metadata"]["accelerometer"]["static"]
    if static["min_separation_deg"] is None:  # not computable here: null, and the note says so
        assert any("min_separation_deg" in n for n in written["notes"])
