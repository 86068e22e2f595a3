"""Lazy blocks: the streamed fit's first pass parses only the rows its random sample takes.

The sample, and so the calibration, must be the very one the fully parsed blocks give; a block
that is not plain is parsed at once; a bad line is still reported with its number.
"""

import numpy as np
import pytest

from spherecal import io
from spherecal.errors import InputError
from spherecal.fit.stream import fit_stream
from spherecal.io import text
from spherecal.io.limits import checked_blocks
from spherecal.simulate import simulate


def _write(path, rows, fmt="{:d},{:d},{:d}", newline="\n", header="mx,my,mz"):
    with open(path, "w", newline="") as fh:
        fh.write(header + newline)
        for r in rows:
            fh.write(fmt.format(*r) + newline)
    return path


@pytest.fixture
def counts():
    sim = simulate(20000, seed=3, scale=(1.08, 0.95, 1.02), offset=(5.0, -3.0, 2.0), counts_per_unit=1090.0,
                   noise=0.005)
    raw = sim.raw.astype(np.int64)
    raw[::97] *= 3  # outliers for the screen
    return raw


def _blocks(path, lazy, block_bytes=1 << 14):
    info, cols, gen = text.iter_xyz(path, block_bytes=block_bytes, lazy=lazy)
    return gen


@pytest.mark.parametrize("newline", ["\n", "\r\n"])
def test_lazy_stream_fit_is_the_parsed_one(tmp_path, counts, newline):
    p = _write(tmp_path / "c.csv", counts.tolist(), newline=newline)
    lazy_gen = _blocks(p, True)
    assert any(isinstance(b, text.LazyBlock) for b in lazy_gen())
    a = fit_stream(_blocks(p, False), max_refine=2000)
    b = fit_stream(lazy_gen, max_refine=2000)
    assert np.array_equal(a.offset, b.offset) and np.array_equal(a.matrix, b.matrix)
    assert a.quality.n_outliers == b.quality.n_outliers > 0


def test_rows_are_the_parsed_rows(tmp_path, counts):
    rows = [[r[0] / 100, r[1] / 100, r[2] / 100, i] for i, r in enumerate(counts[:3000].tolist())]
    p = _write(tmp_path / "d.csv", rows, fmt="{:.2f},{:.2f},{:.2f},{:d}", header="mx,my,mz,n")
    ref = np.loadtxt(p, delimiter=",", skiprows=1)[:, :3]
    info, cols, gen = text.iter_xyz(p, block_bytes=1 << 13, lazy=True)
    start = 0
    for b in gen():
        assert isinstance(b, text.LazyBlock) and not b.materialised
        n = len(b)
        idx = np.array([0, 3, n // 2, n - 1])
        assert np.array_equal(b.rows(idx), ref[start + idx])
        assert not b.materialised  # a few rows: only those were parsed
        assert np.array_equal(np.asarray(b), ref[start:start + n]) and b.materialised
        start += n
    assert start == len(ref)


def test_blocks_that_are_not_plain_are_parsed_when_asked(tmp_path):
    lines = ["1,2,3"] * 50 + ["# a comment", "nan,1,2", "1e3,2,3", "", "4,5,6"] + ["7,8,9"] * 50
    p = tmp_path / "m.csv"
    p.write_text("mx,my,mz\n" + "\n".join(lines) + "\n")
    info, cols, gen = text.iter_xyz(p, block_bytes=64, lazy=True)
    blocks = list(gen())
    plain = [b.all_usable for b in blocks]
    assert any(plain) and not all(plain)
    odd = blocks[plain.index(False)]
    assert len(odd) == len(np.asarray(odd)) and odd.materialised  # its length needs its rows
    got = np.concatenate([np.asarray(b) for b in blocks])
    ref = np.concatenate([np.asarray(b) for b in text.iter_xyz(p, block_bytes=64)[2]()])
    assert np.array_equal(got, ref, equal_nan=True)


def test_a_bad_line_is_reported_with_its_number(tmp_path, counts):
    rows = [",".join(map(str, r)) for r in counts[:4000].tolist()]
    rows[2500] = "12,34"  # two fields
    p = tmp_path / "bad.csv"
    p.write_text("mx,my,mz\n" + "\n".join(rows) + "\n")
    info, cols, gen = text.iter_xyz(p, block_bytes=1 << 12, lazy=True)
    blocks = list(gen())
    bad = next(b for b in blocks if isinstance(b, text.LazyBlock) and b._first <= 2502 < b._first + len(b))
    k = 2502 - bad._first
    with pytest.raises(InputError, match="line 2502"):
        bad.rows(np.array([0, k]))  # the sample takes the bad row: the whole block names it
    with pytest.raises(InputError, match="line 2502"):
        fit_stream(text.iter_xyz(p, block_bytes=1 << 12, lazy=True)[2])


def test_every_pass_judges_the_lazy_blocks_from_a_few_rows(tmp_path, counts, monkeypatch):
    # every block counts in every pass's median, as the parsed blocks do; a block no pass parses is
    # judged from the evenly spaced rows the typical reading takes, which are all that is parsed
    from spherecal.io import limits

    p = _write(tmp_path / "c.csv", np.concatenate([counts] * 3).tolist())
    monkeypatch.setattr(limits, "READING_MIN", 1e6)  # the counts (about 5000) are now "too small"
    gen = checked_blocks(text.iter_xyz(p, block_bytes=1 << 20, lazy=True)[2], str(p))
    first = []
    with pytest.raises(InputError, match="outside the range"):
        for b in gen():
            first.append(b)
    assert first and all(isinstance(b, text.LazyBlock) and not b.materialised for b in first)
    with pytest.raises(InputError, match="outside the range"):
        for b in gen():
            np.asarray(b)


def test_stream_of_a_file_uses_lazy_blocks_only_when_asked(tmp_path, counts):
    p = _write(tmp_path / "c.csv", counts[:5000].tolist())
    plain, _ = io.stream(p)
    lazy, _ = io.stream(p, lazy=True)
    remapped, _ = io.stream(p, lazy=True, axes="-Y,+X,+Z")
    assert not any(isinstance(b, text.LazyBlock) for b in plain())
    assert all(isinstance(b, text.LazyBlock) for b in lazy())
    assert not any(isinstance(b, text.LazyBlock) for b in remapped())
