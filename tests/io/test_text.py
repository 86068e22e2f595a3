"""The CSV / text reader."""

import numpy as np
import pytest

from spherecal import InputError
from spherecal.io import read, text
from tests.conftest import BUNDLED


def _w(tmp_path, name, body):
    p = tmp_path / name
    p.write_text(body)
    return p


@pytest.mark.parametrize("delim", [",", ";", "\t", " ", "  "])
def test_delimiters_and_header(tmp_path, delim):
    rows = np.arange(30, dtype=float).reshape(10, 3) + 0.5
    body = delim.join(["x", "y", "z"]) + "\n" + "\n".join(delim.join(f"{v:g}" for v in r) for r in rows) + "\n"
    rec = read(_w(tmp_path, "a.csv", body))
    assert np.array_equal(rec.xyz, rows)
    assert rec.columns == ["x", "y", "z"]


def test_no_header_three_columns(tmp_path):
    rec = read(_w(tmp_path, "a.txt", "1,2,3\n4,5,6\n7,8,9\n"))
    assert rec.xyz.tolist() == [[1, 2, 3], [4, 5, 6], [7, 8, 9]]


def test_metadata_lines_above_header_bundled_qmc():
    rec = read(BUNDLED / "qmc5883l_noisy.csv")
    assert rec.metadata == {"Fs": "50.00", "Initialization time": "60"}
    assert rec.columns == ["mx", "my", "mz"] and rec.xyz.shape == (22743, 3)
    assert rec.xyz[0].tolist() == [6242, 980, 3872]


def test_gyro_triplet_skipped_and_sensor_picks(tmp_path):
    body = "ax,ay,az,gx,gy,gz,mx,my,mz\n" + "\n".join(",".join(str(i * 9 + j) for j in range(9)) for i in range(5))
    p = _w(tmp_path, "imu.csv", body + "\n")
    with pytest.raises(InputError, match="several x/y/z column groups.*--columns"):
        read(p)
    assert read(p, sensor="accelerometer").xyz[0].tolist() == [0, 1, 2]
    assert read(p, sensor="magnetometer").xyz[0].tolist() == [6, 7, 8]
    assert read(BUNDLED / "mpu6050_static_poses.csv").columns == ["ax", "ay", "az"]


def test_columns_by_name_and_index(tmp_path):
    body = "t,a,b,c,d\n" + "\n".join(",".join(str(i * 5 + j) for j in range(5)) for i in range(4)) + "\n"
    p = _w(tmp_path, "x.csv", body)
    assert read(p, columns="b,c,d").xyz[0].tolist() == [2, 3, 4]
    assert read(p, columns="4,3,1").xyz[1].tolist() == [9, 8, 6]
    with pytest.raises(InputError, match="no column named 'q'.*0:t"):
        read(p, columns="a,b,q")
    with pytest.raises(InputError, match="out of range"):
        read(p, columns="1,2,9")
    with pytest.raises(InputError, match="cannot tell which columns"):
        read(p)


def test_time_column_kept(tmp_path):
    p = _w(tmp_path, "t.csv", "t_s,mag_x_gauss,mag_y_gauss,mag_z_gauss\n0.1,1,2,3\n0.2,4,5,6\n0.3,7,8,9\n")
    rec = read(p)
    assert rec.time.tolist() == [0.1, 0.2, 0.3] and rec.columns[0] == "mag_x_gauss"


def test_bad_line_reports_its_line_number(tmp_path):
    lines = ["# a comment", "x,y,z"] + [f"{i},{i},{i}" for i in range(20)]
    lines[15] = "12,oops,3"
    p = _w(tmp_path, "bad.csv", "\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"bad\.csv, line 16: expected 3 numbers.*'12,oops,3'"):
        read(p)


def test_comment_and_blank_lines_skipped(tmp_path):
    p = _w(tmp_path, "c.csv", "x,y,z\n1,2,3\n\n# note\n4,5,6\n7,8,9\n")
    assert read(p).xyz.tolist() == [[1, 2, 3], [4, 5, 6], [7, 8, 9]]


def test_block_boundaries_do_not_lose_rows(tmp_path):
    rows = np.random.default_rng(0).normal(size=(5000, 3)).round(6)
    p = tmp_path / "big.csv"
    np.savetxt(p, rows, delimiter=",", header="x,y,z", comments="", fmt="%.6f")
    info = text.sniff(p)
    got = np.concatenate(list(text.iter_blocks(info, block_bytes=997)))
    assert np.array_equal(got, rows)


def test_not_a_recording(tmp_path):
    with pytest.raises(InputError, match="no data found"):
        read(_w(tmp_path, "words.txt", "hello\nworld\n"))
    p = tmp_path / "bin.dat"
    p.write_bytes(b"\x00\x01\x02" * 100)
    with pytest.raises(InputError, match="binary"):
        read(p)
    with pytest.raises(InputError, match="no such file"):
        read(tmp_path / "missing.csv")


def test_npy(tmp_path):
    a = np.random.default_rng(1).normal(size=(50, 3))
    np.save(tmp_path / "a.npy", a)
    assert np.array_equal(read(tmp_path / "a.npy").xyz, a)


def test_carriage_return_only_files_are_named_as_such(tmp_path):
    """Classic Mac OS line ends (CR alone): one clear message with the conversion, not a bad 'line 2'."""
    p = tmp_path / "old_mac.csv"
    p.write_bytes(b"x,y,z\r1,2,3\r4,5,6\r7,8,9\r")
    with pytest.raises(InputError, match=r"carriage return alone .* tr '\\r' '\\n'"):
        read(p)
    q = tmp_path / "windows.csv"  # CR LF is fine
    q.write_bytes(b"x,y,z\r\n1,2,3\r\n4,5,6\r\n")
    assert read(q).xyz.shape == (2, 3)
