"""Outputs are checked before anything is written and replaced atomically: nothing is ever lost."""

import errno
import os
import stat

import pytest

from spherecal.errors import InputError
from spherecal import output


def _temps(folder):
    return [p.name for p in folder.iterdir() if p.name.endswith(".part")]


def test_atomic_write_creates_and_replaces_keeping_permissions(tmp_path):
    p = tmp_path / "a.txt"
    output.atomic_write(p, "one\n")
    assert p.read_text() == "one\n"
    os.chmod(p, 0o640)
    output.atomic_write(p, b"two\n")
    assert p.read_bytes() == b"two\n"
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o640
    assert _temps(tmp_path) == []


def test_an_error_part_way_leaves_the_old_file_and_no_temporary(tmp_path):
    p = tmp_path / "out.csv"
    p.write_text("precious\n")
    with pytest.raises(RuntimeError):
        with output.atomic_open(p) as fh:
            fh.write("x,y,z\n" * 1000)
            raise RuntimeError("a bad row at line 300 000")
    assert p.read_text() == "precious\n" and _temps(tmp_path) == []
    new = tmp_path / "new.csv"
    with pytest.raises(KeyboardInterrupt):
        with output.atomic_open(new) as fh:
            fh.write("partial")
            raise KeyboardInterrupt
    assert not new.exists() and _temps(tmp_path) == []


def test_full_disk_by_a_failing_write(tmp_path, monkeypatch):
    p = tmp_path / "cal.json"
    p.write_text("old")
    real_fdopen = os.fdopen

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, k):
            return getattr(self.fh, k)

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.fh.close()

    monkeypatch.setattr(output.os, "fdopen", lambda *a, **k: Full(real_fdopen(*a, **k)))
    with pytest.raises(InputError, match="No space left on device.*free some disk space.*nothing was written"):
        output.atomic_write(p, "new")
    assert p.read_text() == "old" and _temps(tmp_path) == []


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_full_disk_through_dev_full(tmp_path):
    link = tmp_path / "cal.json"
    link.symlink_to("/dev/full")
    with pytest.raises(InputError, match="No space left on device"):
        output.atomic_write(link, "x" * 100000)
    assert link.is_symlink()


def test_a_symbolic_link_is_followed_and_kept(tmp_path):
    real = tmp_path / "real.txt"
    real.write_text("old")
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    output.atomic_write(link, "new")
    assert link.is_symlink() and real.read_text() == "new"


def test_check_targets(tmp_path):
    rec = tmp_path / "rec.csv"
    rec.write_text("x,y,z\n")
    with pytest.raises(InputError, match=r"folder .*missing.* does not exist; create it first"):
        output.check_target(tmp_path / "missing" / "a.json")
    with pytest.raises(InputError, match="is a folder"):
        output.check_target(tmp_path)
    with pytest.raises(InputError, match="also an input"):
        output.check_target(rec, inputs=[rec])
    (tmp_path / "alias.csv").symlink_to(rec)
    with pytest.raises(InputError, match="also an input"):
        output.check_target(tmp_path / "alias.csv", inputs=[rec])
    os.link(rec, tmp_path / "hard.csv")
    with pytest.raises(InputError, match="also an input"):
        output.check_target(tmp_path / "hard.csv", inputs=[rec])
    with pytest.raises(InputError, match="given to -o"):
        output.check_targets([(tmp_path / "a.json", "-o"), (tmp_path / "./a.json", "--truth")])
    with pytest.raises(InputError, match="empty"):
        output.check_target("")

    def json_only(p):
        if p.suffix != ".json":
            raise InputError(f"{p}: expected .json")

    with pytest.raises(InputError, match="expected .json"):
        output.check_targets([(tmp_path / "a.json", "-o", json_only), (tmp_path / "b.xyz", "-o", json_only)])
    assert not (tmp_path / "a.json").exists()
    assert output.check_targets([(None, "-o"), (tmp_path / "ok.json", "-o")]) == [tmp_path / "ok.json"]


@pytest.mark.skipif(os.geteuid() == 0 if hasattr(os, "geteuid") else True, reason="root may write anywhere")
def test_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    try:
        with pytest.raises(InputError, match="permission denied"):
            output.check_target(ro / "a.json")
    finally:
        os.chmod(ro, 0o755)


def test_no_overwrite_and_unique_names(tmp_path):
    p = tmp_path / "s.csv"
    output.atomic_write(p, "1", overwrite=False)
    with pytest.raises(FileExistsError):
        output.atomic_write(p, "2", overwrite=False)
    assert p.read_text() == "1" and _temps(tmp_path) == []
    assert output.unique_stem(tmp_path, "s", [".csv", ".json"]) == "s-2"
    (tmp_path / "s-2.json").write_text("{}")
    assert output.unique_stem(tmp_path, "s", [".csv", ".json"]) == "s-3"
    assert output.unique_stem(tmp_path, "t", [".csv"]) == "t"


def test_devices_are_written_straight_through(tmp_path):
    assert output.check_target("/dev/null") == output.Path("/dev/null")
    output.atomic_write("/dev/null", "nothing")
    assert _temps(output.Path("/dev")) == []


def test_a_dash_is_not_a_file_name(tmp_path, monkeypatch):
    """``-o -`` used to write a file named "-": it is refused with the way to standard output."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match=r"-o -: expected a file name; for standard output give -o /dev/stdout"):
        output.check_target("-", what="-o")
    assert not (tmp_path / "-").exists()
    assert output.is_device("/dev/null") and not output.is_device(tmp_path / "x.csv")


def test_simulate_to_a_pipe_keeps_its_message_off_the_csv():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "spherecal", "simulate", "-n", "4", "-o", "/dev/stdout"],
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert r.returncode == 0
    assert r.stdout.splitlines()[0] == "x,y,z,outlier" and len(r.stdout.splitlines()) == 5
    assert "wrote 4 readings to /dev/stdout" in r.stderr
    r = subprocess.run([sys.executable, "-m", "spherecal", "simulate", "-n", "4", "-o", "-"], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "for standard output give -o /dev/stdout" in r.stderr


def test_stale_temporary_files_of_a_killed_write_are_swept(tmp_path):
    """A process killed with SIGKILL leaves its ``.NAME.XXXXXXXX.part``; the next write to the same target
    removes the ones nobody has written for STALE_PART_SECONDS, and leaves a fresh one (another writer's)."""
    import time

    old = tmp_path / ".out.csv.deadbeef.part"
    old.write_text("half")
    t = time.time() - output.STALE_PART_SECONDS - 10
    os.utime(old, (t, t))
    fresh = tmp_path / ".out.csv.0123abcd.part"
    fresh.write_text("being written")
    other = tmp_path / ".notours.part"
    other.write_text("x")
    os.utime(other, (t, t))
    output.atomic_write(tmp_path / "out.csv", "a,b,c\n")
    assert not old.exists() and fresh.exists() and other.exists()
    assert (tmp_path / "out.csv").read_text() == "a,b,c\n"


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_a_signal_during_a_write_leaves_no_partial_file(tmp_path, sig):
    """SIGTERM / SIGHUP (timeout, systemd, a cancelled CI job) during apply -o: exit 128 + signal, no
    output and no temporary file."""
    import signal
    import subprocess
    import sys
    import time

    import numpy as np

    rng = np.random.default_rng(0)
    x = rng.normal(size=(600_000, 3)) * 40
    src = tmp_path / "big.csv"
    np.savetxt(src, x, delimiter=",", header="x,y,z", comments="", fmt="%.4f")
    cal = tmp_path / "cal.json"
    from spherecal import Calibration

    Calibration((0, 0, 0), np.eye(3), 40.0, units="uT", sensor="magnetometer").save(cal)
    out = tmp_path / "out.csv"
    proc = subprocess.Popen([sys.executable, "-m", "spherecal", "apply", str(cal), str(src), "-o", str(out),
                             "--force"], stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not list(tmp_path.glob(".out.csv.*.part")) and proc.poll() is None and time.time() - t0 < 60:
        time.sleep(0.01)
    if proc.poll() is not None:
        pytest.skip("the write ended before the signal could be sent (a very fast machine)")
    proc.send_signal(getattr(signal, sig))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + getattr(signal, sig), err
    assert "stopped by signal" in err and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".out.csv.*.part"))
