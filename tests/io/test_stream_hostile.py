"""Hostile inputs for the lazy streamed fit (``spherecal fit FILE --stream``).

The streamed fit reads text files as :class:`spherecal.io.text.LazyBlock` objects; whatever the
file holds, the outcome must be the one the fully parsed blocks give: the same calibration bit for
bit, or the same error (exit code and message naming the line). Every case runs the command line
twice, with lazy blocks and with parsed ones, over many small blocks.
"""

import json

import numpy as np
import pytest

from spherecal.cli.main import main
from spherecal.fit.stream import fit_stream
from spherecal.io import text
from spherecal.io.limits import checked_blocks
from spherecal.simulate import simulate

HUGE = "1" + "0" * 120  # 1e120: beyond the fit's +-1e100, and longer than a plain line


@pytest.fixture(scope="module")
def counts():
    sim = simulate(20000, seed=7, scale=(1.08, 0.95, 1.02), offset=(5.0, -3.0, 2.0), counts_per_unit=1090.0,
                   noise=0.005)
    raw = sim.raw.astype(np.int64)
    raw[::89] *= 3  # outliers for the screen
    return raw


def _lines(rows, fmt="{},{},{}"):
    return [fmt.format(*r) for r in rows]


def _write(path, lines, header="mx,my,mz", newline="\n", final=True):
    body = newline.join(([header] if header is not None else []) + list(lines))
    with open(path, "w", newline="") as fh:
        fh.write(body + (newline if final and body else ""))
    return path


def _cli(path, *extra, lazy, block, monkeypatch, capsys):
    """(exit code, calibration dict or None, stderr) of ``spherecal fit path --stream --json``, reading
    blocks of ``block`` bytes, lazy or parsed."""
    real = text.iter_blocks
    seen = []

    def blocks(info, block_bytes=None, progress=None, lazy_columns=None, **kw):
        for b in real(info, block, progress, lazy_columns=lazy_columns if lazy else None, **kw):
            seen.append(isinstance(b, text.LazyBlock))
            yield b

    with monkeypatch.context() as m:
        m.setattr(text, "iter_blocks", blocks)
        m.delenv("SPHERECAL_DEBUG", raising=False)
        rc = main(["fit", str(path), "--stream", "--json", "--quiet", *extra])
    out, err = capsys.readouterr()
    assert "internal error" not in err and "Traceback" not in err, err
    assert lazy or not any(seen)
    return rc, (json.loads(out) if rc == 0 else None), err, any(seen)


def _same(path, *extra, monkeypatch, capsys, block=1 << 12, expect_lazy=True):
    """Run lazy and parsed; assert the same outcome; return (rc, calibration, stderr)."""
    rc0, cal0, err0, _ = _cli(path, *extra, lazy=False, block=block, monkeypatch=monkeypatch, capsys=capsys)
    rc1, cal1, err1, was_lazy = _cli(path, *extra, lazy=True, block=block, monkeypatch=monkeypatch, capsys=capsys)
    assert was_lazy == expect_lazy
    assert rc1 == rc0, (err0, err1)
    assert err1 == err0
    if rc0 == 0:
        for k in ("offset", "matrix"):
            assert np.array_equal(np.asarray(cal1[k]), np.asarray(cal0[k])), k
        for k in ("n_outliers", "n_samples", "n_dropped"):
            assert cal1["quality"][k] == cal0["quality"][k], k
    return rc0, cal0, err0


def test_plain_file_over_many_large_blocks(tmp_path, counts, monkeypatch, capsys):
    # blocks of ~14000 rows: once the sample is full, only the rows that enter it are parsed
    big = np.concatenate([counts] * 10)
    p = _write(tmp_path / "big.csv", _lines(big.tolist()))
    rc, cal, _ = _same(p, monkeypatch=monkeypatch, capsys=capsys, block=1 << 18)
    assert rc == 0 and cal["quality"]["n_samples"] == len(big) and cal["quality"]["n_outliers"] > 0


@pytest.mark.parametrize("newline", ["\n", "\r\n"])
def test_plain_file(tmp_path, counts, monkeypatch, capsys, newline):
    p = _write(tmp_path / "c.csv", _lines(counts.tolist()), newline=newline)
    rc, cal, _ = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 0 and cal["quality"]["n_samples"] == len(counts)


@pytest.mark.parametrize("bad", ["nan,1,2", "inf,-inf,3", "NaN,NaN,NaN", f"{HUGE},1,2", f"-{HUGE},{HUGE},0"])
def test_unusable_rows_among_ordinary_ones(tmp_path, counts, monkeypatch, capsys, bad):
    lines = _lines(counts.tolist())
    for i in (3, 5000, 5001, 12345, len(lines) - 1):
        lines[i] = bad
    p = _write(tmp_path / "u.csv", lines)
    rc, cal, _ = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 0 and cal["quality"]["n_dropped"] == 5


def test_long_lines_comments_blanks(tmp_path, counts, monkeypatch, capsys):
    lines = _lines(counts.tolist())
    lines[100] = "1." + "0" * 120 + ",2.5,-3"  # a line longer than 100 bytes holding an ordinary reading
    lines[7000] = "# a comment in the middle"
    lines[7001] = ""
    lines[15000] = "   "
    lines[15001] = "#"
    p = _write(tmp_path / "l.csv", lines)
    rc, cal, _ = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 0 and cal["quality"]["n_samples"] == len(lines) - 4


def test_lone_carriage_return(tmp_path, counts, monkeypatch, capsys):
    lines = _lines(counts.tolist())
    lines[9000] = lines[9000] + "\r" + lines[9001]  # two readings on one "\n" line
    del lines[9001]
    p = _write(tmp_path / "cr.csv", lines)
    _same(p, monkeypatch=monkeypatch, capsys=capsys)


@pytest.mark.parametrize("newline", ["\n", "\r\n"])
def test_missing_final_newline(tmp_path, counts, monkeypatch, capsys, newline):
    p = _write(tmp_path / "f.csv", _lines(counts.tolist()), newline=newline, final=False)
    rc, cal, _ = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 0 and cal["quality"]["n_samples"] == len(counts)


@pytest.mark.parametrize("cut", ["123,45", "123,4", "12", "-"])
def test_last_line_cut(tmp_path, counts, monkeypatch, capsys, cut):
    lines = _lines(counts.tolist()) + [cut]
    p = _write(tmp_path / "cut.csv", lines, final=False)
    rc, _, err = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 2 and f"line {len(lines) + 1}:" in err


def test_header_repeated(tmp_path, counts, monkeypatch, capsys):
    lines = _lines(counts.tolist())
    lines.insert(11000, "mx,my,mz")  # two files concatenated
    p = _write(tmp_path / "h.csv", lines)
    rc, _, err = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 2 and "line 11002:" in err and "'mx,my,mz'" in err


@pytest.mark.parametrize("where", [10, 19990])
def test_bad_line_first_or_last_block(tmp_path, counts, monkeypatch, capsys, where):
    lines = _lines(counts.tolist())
    lines[where] = "12,34"
    p = _write(tmp_path / "b.csv", lines)
    rc, _, err = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 2 and f"line {where + 2}:" in err and "'12,34'" in err


@pytest.mark.parametrize("delim", ["\t", ";"])
def test_tab_and_semicolon(tmp_path, counts, monkeypatch, capsys, delim):
    p = _write(tmp_path / "d.csv", _lines(counts.tolist(), delim.join(["{}"] * 3)), header=delim.join("xyz"))
    rc, cal, _ = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 0 and cal["quality"]["n_samples"] == len(counts)


def test_whitespace_delimited_is_not_lazy(tmp_path, counts, monkeypatch, capsys):
    p = _write(tmp_path / "w.txt", _lines(counts.tolist(), "{}  {} \t{}"), header=None)
    rc, cal, _ = _same(p, monkeypatch=monkeypatch, capsys=capsys, expect_lazy=False)
    assert rc == 0 and cal["quality"]["n_samples"] == len(counts)


def test_columns_by_name_among_six(tmp_path, counts, monkeypatch, capsys):
    rows = [(f"{i * 0.02:.2f}", r[2], -r[0], r[1], r[0], i % 7) for i, r in enumerate(counts.tolist())]
    p = _write(tmp_path / "six.csv", _lines(rows, "{},{},{},{},{},{}"), header="time,a,b,mag_y,mag_x,flag")
    rc, cal, _ = _same(p, "--columns", "mag_x,mag_y,a", monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 0 and cal["metadata"]["source"]["columns"] == ["mag_x", "mag_y", "a"]
    ref = _write(tmp_path / "three.csv", _lines(counts.tolist()))
    rc, cal3, _ = _same(ref, monkeypatch=monkeypatch, capsys=capsys)
    # the same readings in other blocks (the provisional centre is the first block's mean): rounding apart
    assert np.allclose(cal3["offset"], cal["offset"], rtol=1e-4)
    assert np.allclose(cal3["matrix"], cal["matrix"], rtol=1e-4, atol=1e-9)


def test_axes_with_stream(tmp_path, counts, monkeypatch, capsys):
    p = _write(tmp_path / "a.csv", _lines(counts.tolist()))
    rc, cal, _ = _same(p, "--axes", "-Y,+X,+Z", monkeypatch=monkeypatch, capsys=capsys, expect_lazy=False)
    rc0, plain, _ = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == rc0 == 0
    # the calibration takes the native readings either way; its output axes are the remapped ones
    remap = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.allclose(cal["offset"], plain["offset"], rtol=1e-6)
    assert np.allclose(cal["matrix"], remap @ np.asarray(plain["matrix"]), rtol=1e-6, atol=1e-9)


def test_tiny_readings_are_refused(tmp_path, counts, monkeypatch, capsys):
    p = _write(tmp_path / "t.csv", _lines((counts * 1e-99).tolist(), "{!r},{!r},{!r}"))
    rc, _, err = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 2 and "outside the range" in err and "multiply them by 1e" in err


def test_a_block_of_huge_readings_is_refused(tmp_path, counts, monkeypatch, capsys):
    # the parsed blocks stop at a block whose typical reading is beyond the range; lazy blocks must too
    lines = _lines(counts.tolist())
    lines[8000:8300] = [f"{r[0]}e100,{r[1]}e100,{r[2]}e100" for r in counts[8000:8300].tolist()]
    p = _write(tmp_path / "hb.csv", lines)
    rc, _, err = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 2 and "outside the range" in err and "divide them by" in err


def test_tiny_blocks_early_judged_on_the_whole_file(tmp_path, counts, monkeypatch, capsys):
    # the first 30 blocks tiny (exponents: not plain, parsed), the 60 after them plain and ordinary:
    # the median of the blocks' typical readings is ordinary, which only all of them show (the
    # first pass parses few of the plain blocks)
    big = np.concatenate([counts] * 8)
    lines = _lines(big.tolist())
    lines[:30000] = [f"{r[0]}e-100,{r[1]}e-100,{r[2]}e-100" for r in big[:30000].tolist()]
    p = _write(tmp_path / "te.csv", lines)
    rc, cal, err = _same(p, monkeypatch=monkeypatch, capsys=capsys, block=1 << 15)
    assert rc == 0 and cal["quality"]["n_samples"] == len(big)


@pytest.mark.parametrize("content", ["", "mx,my,mz\n", "mx,my,mz\n" + "0,0,0\n" * 3000,
                                     "mx,my,mz\n" + "1,2,3\n4,5,6\n7,8,9\n1,0,0\n0,1,0\n"])
def test_degenerate_files(tmp_path, monkeypatch, capsys, content):
    p = tmp_path / "g.csv"
    p.write_bytes(content.encode())
    rc, _, err = _same(p, monkeypatch=monkeypatch, capsys=capsys, expect_lazy=content.count("\n") > 2)
    assert rc in (2, 3) and err
    if content.count("\n") == 6:  # five readings: refused as the fit of the file read whole refuses them
        assert rc == 3 and "only 5 usable readings, at least 7" in err


def _changing(gen, extra):
    """A source whose second pass ends with other rows (a file written to between the passes)."""
    calls = []

    def make():
        calls.append(1)
        yield from gen()
        if len(calls) > 1:
            yield extra
    return make


@pytest.mark.parametrize("lazy", [False, True])
@pytest.mark.parametrize("extra", ["more", "bad", "nan"])
def test_file_changing_between_passes(tmp_path, counts, lazy, extra):
    p = _write(tmp_path / "ch.csv", _lines(counts.tolist()))
    gen = text.iter_xyz(p, block_bytes=1 << 12, lazy=lazy)[2]
    block = {"more": counts[:3000] * 1.01, "bad": np.zeros((0, 3)), "nan": np.full((50, 3), np.nan)}[extra]
    cal = fit_stream(checked_blocks(_changing(gen, block), str(p)))
    n = len(counts) + (3000 if extra == "more" else 50 if extra == "nan" else 0)
    assert cal.quality.n_samples == n


def test_file_changing_between_passes_cli(tmp_path, counts, monkeypatch, capsys):
    # rows appended to the file once the first pass is over: the second pass reads them
    p = _write(tmp_path / "grow.csv", _lines(counts.tolist()))
    real = text.iter_blocks
    passes = []

    def blocks(info, block_bytes=None, progress=None, lazy_columns=None, **kw):
        passes.append(1)
        if len(passes) == 2:
            with open(p, "a") as fh:
                fh.write("\n".join(_lines(counts[:2000].tolist())) + "\n12,34\n")
        yield from real(info, 1 << 12, progress, lazy_columns=lazy_columns, **kw)

    monkeypatch.setattr(text, "iter_blocks", blocks)
    rc = main(["fit", str(p), "--stream", "--json", "--quiet"])
    out, err = capsys.readouterr()
    assert "internal error" not in err
    assert rc == 2 and f"line {len(counts) + 2002}:" in err


def test_tiny_plain_readings_are_refused(tmp_path, monkeypatch, capsys):
    # fixed-point readings of about 1e-92 on lines shorter than 100 bytes: plain blocks, refused
    rng = np.random.default_rng(4)
    lines = []
    for i in range(6000):
        v = ["0", "0", "0"]
        v[i % 3] = ("-" if i % 2 else "") + "0." + "0" * 91 + str(rng.integers(1, 10))
        lines.append(",".join(v))
    p = _write(tmp_path / "tp.csv", lines)
    info, cols, gen = text.iter_xyz(p, block_bytes=1 << 12, lazy=True)
    assert all(b.all_usable for b in gen())
    rc, _, err = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 2 and "multiply them by 1e9" in err


def test_mixed_decimals_through_pyarrow(tmp_path, counts, monkeypatch, capsys):
    # a large file's blocks go to pyarrow's reader (numbers of varying decimals); the sample's rows
    # are parsed by the other parsers: the same values
    monkeypatch.setattr(text, "ARROW_MIN_BYTES", 0)
    big = np.concatenate([counts] * 6) / 1090.0
    p = _write(tmp_path / "md.csv", [",".join(repr(v) for v in r) for r in big.tolist()])
    rc, cal, _ = _same(p, monkeypatch=monkeypatch, capsys=capsys, block=1 << 20)
    assert rc == 0 and cal["quality"]["n_samples"] == len(big)


def test_large_files_are_streamed_without_asking(tmp_path, counts, monkeypatch, capsys):
    from spherecal import io

    p = _write(tmp_path / "auto.csv", _lines(counts.tolist()))
    rc0, asked, _ = _same(p, monkeypatch=monkeypatch, capsys=capsys)
    monkeypatch.setattr(io, "STREAM_BYTES", 1000)
    rc = main(["fit", str(p), "--json", "--quiet"])
    cal = json.loads(capsys.readouterr().out)
    assert rc == rc0 == 0 and cal["metadata"]["source"].get("streamed") is True
    assert cal["metadata"]["source"]["sha256"] == io.sha256(p)
    # the default blocks here are larger than the test's: the same rows, other rounding of the moments
    assert np.allclose(cal["offset"], asked["offset"], rtol=1e-4)


@pytest.mark.parametrize("where", [1000, 150001])
def test_bad_line_in_a_block_the_first_pass_does_not_parse(tmp_path, counts, monkeypatch, capsys, where):
    # blocks of ~60000 rows: the first pass parses a few thousand rows of each; a bad line among the
    # others is found by the second pass, with the same message
    big = np.concatenate([counts] * 10)
    lines = _lines(big.tolist())
    lines[where] = "12,34"
    p = _write(tmp_path / "bb.csv", lines)
    rc, _, err = _same(p, monkeypatch=monkeypatch, capsys=capsys, block=1 << 20)
    assert rc == 2 and f"line {where + 2}:" in err
