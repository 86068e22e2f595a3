"""Hostile tests of the fixed-point fast path of the CSV reader (``spherecal.io.text._parse_decimal``).

The contract: on a block of whole lines, ``_parse_decimal`` returns either None (the general parsers
then read the block and report any bad line by its number) or exactly the array
``numpy.loadtxt(io.BytesIO(block), delimiter=..., ndmin=2)`` reads, bit for bit, the sign of zero
included. A wrong array would be a wrong answer reported as success, so every test here compares
with loadtxt itself rather than with hand-written values; and on the plain formats a logger writes
(``%d``, ``%.Nf``) the fast path must actually be taken, or it is useless.
"""

import io
import os
import tempfile
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

from spherecal.errors import InputError
from spherecal.io import text
from spherecal.io.text import TableInfo, _parse_block, _parse_decimal, iter_blocks, read_text, sniff

DELIMS = (",", ";", "\t")
N_EXAMPLES = int(os.environ.get("SPHERECAL_FUZZ_EXAMPLES", "150"))  # raise it for a long soak
SETTINGS = settings(max_examples=N_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _info(delim, ncol: int) -> TableInfo:
    return TableInfo("<block>", delim, ncol, None, 1, 0)


def _loadtxt(block: bytes, delim):
    """loadtxt's array, or None where it refuses the block."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return np.loadtxt(io.BytesIO(block), delimiter=delim, ndmin=2)
        except Exception:  # noqa: BLE001 - any refusal counts: the fast path must then say None
            return None


def _assert_identical(got: np.ndarray, ref: np.ndarray, what) -> None:
    assert got.dtype == np.float64, what
    assert got.shape == ref.shape, (what, got.shape, ref.shape)
    assert np.array_equal(got, ref), (what, got, ref)
    assert np.array_equal(np.signbit(got), np.signbit(ref)), (what, "sign of zero", got, ref)


def check(block: bytes, delim, ncol: int):
    """The contract: None, or loadtxt's array bit for bit (and never an exception)."""
    fast = _parse_decimal(block, _info(delim, ncol))
    if fast is None:
        return None
    ref = _loadtxt(block, delim)
    assert ref is not None, f"the fast path read {block[:200]!r} as {fast!r} but loadtxt refuses it"
    _assert_identical(fast, ref, block[:200])
    return fast


# ---------------------------------------------------------------------------------------------
# 1. Property tests: random tables
# ---------------------------------------------------------------------------------------------

def _printf_column(d: int, as_int: bool):
    """One column's numbers as printf writes them: %d, or %.Nf with N = d (negative zeros too)."""
    limit = 10**15 - 1 if d == 0 else 10**14 - 1
    m = st.one_of(st.integers(-limit, limit), st.integers(-10**(d + 1), 10**(d + 1)))
    if as_int:
        return m.map(lambda v: "%d" % v)
    # m / 10**d is correctly rounded, and %.*f gives back the 15-or-fewer digits of m
    return st.one_of(m.map(lambda v: "%.*f" % (d, v / 10**d)), st.just("%.*f" % (d, -0.0)))  # "-0.000"


@st.composite
def printf_tables(draw):
    """What ``printf("%d")`` / ``printf("%.Nf")`` write: N = 0..6 per column, numbers of at most 16
    bytes (15 digits and a sign for %d, 14 digits, a sign and a point for %.Nf), negative zeros."""
    ncol = draw(st.integers(1, 8))
    decs = draw(st.lists(st.integers(0, 6), min_size=ncol, max_size=ncol))
    cols = [_printf_column(d, d == 0 and draw(st.booleans())) for d in decs]
    rows = draw(st.lists(st.tuples(*cols), min_size=1, max_size=25))
    return _join(draw, rows) + (ncol,)


def _join(draw, rows):
    """The block of these rows, with a drawn delimiter, line end and final line end or not."""
    delim = draw(st.sampled_from(DELIMS))
    eol = draw(st.sampled_from(["\n", "\r\n"]))
    body = eol.join(delim.join(t) for t in rows) + (eol if draw(st.booleans()) else "")
    return body.encode(), delim


@SETTINGS
@given(printf_tables())
@example((b"-0,-0.000,0.0\n", ",", 3))
@example((b"-123456789012345,-12345678901.234\r\n999999999999999,0.001", ",", 2))
def test_printf_tables_are_read_fast_and_exactly(table):
    block, delim, ncol = table
    got = check(block, delim, ncol)
    assert got is not None, f"the fast path refused a plain printf table: {block[:200]!r}"


DIGITS = "0123456789"


def _digits(lo: int, hi: int):
    """lo..hi decimal digits, leading zeros included (drawn as integers: far faster than text); all
    zeros often, since "-0", "-0.000", "000.5" are where signs of zero and lengths go wrong."""
    def make(n, v, zeros):
        return "0" * n if zeros else str(v % 10**n).zfill(n) if n else ""
    return st.builds(make, st.integers(lo, hi), st.integers(0, 10**15), st.integers(0, 3).map(lambda k: k == 0))


def tokens(shape):
    """Numbers of a column whose shape is (has a point, number of decimals): "+12", "-.5", "5.",
    "-0.000", up to 15 digits before the point."""
    has_dot, n_frac = shape
    return st.builds(lambda sign, intp, frac: sign + intp + ("." if has_dot else "") + frac,
                     st.sampled_from(["", "", "-", "+"]), _digits(0 if (has_dot and n_frac) else 1, 15),
                     _digits(n_frac, n_frac))


shapes = st.one_of(st.just((False, 0)), st.tuples(st.just(True), st.integers(0, 6)))


@st.composite
def free_tables(draw, mixed: bool):
    """Tables of the forms above; ``mixed``: every number draws its own shape (so most columns mix
    their decimals), else each column keeps one shape as the fast path needs."""
    ncol = draw(st.integers(1, 8))
    if mixed:
        cols = [st.one_of([tokens((False, 0))] + [tokens((True, n)) for n in range(7)])] * ncol
    else:
        cols = [tokens(s) for s in draw(st.lists(shapes, min_size=ncol, max_size=ncol))]
    rows = draw(st.lists(st.tuples(*cols), min_size=1, max_size=12))
    return _join(draw, rows) + (ncol, max(len(t) for r in rows for t in r))


@SETTINGS
@given(free_tables(mixed=False))
@example((b"+.5,5.,-0\n-.5,6.,+0\n", ",", 3, 3))
@example((b"-0.000\r\n+0.000", ";", 1, 6))
def test_signs_points_and_zeros_per_column(table):
    """'+' signs, '.5', '5.', '-0', '-0.000', CRLF, no final newline: read exactly, and fast
    whenever every number fits the 16 bytes the fast path keeps exact."""
    block, delim, ncol, longest = table
    got = check(block, delim, ncol)
    if longest <= text._MAX_TOKEN:
        assert got is not None, f"the fast path refused a table of its own kind: {block[:200]!r}"


@SETTINGS
@given(free_tables(mixed=True))
def test_mixed_decimals_never_wrong(table):
    block, delim, ncol, _ = table
    check(block, delim, ncol)


# ---------------------------------------------------------------------------------------------
# 2. Hostile blocks
# ---------------------------------------------------------------------------------------------

# (block, delimiter, columns) - each must give None or loadtxt's array
HOSTILE = [
    (b"-\n", ",", 1), (b"+\n", ",", 1), (b"1,-,3\n", ",", 3), (b"1,+,3\n", ",", 3), (b"-+1\n", ",", 1),
    (b"--1\n", ",", 1), (b"1-2\n", ",", 1), (b"1+2,3\n", ",", 2), (b"1-\n", ",", 1), (b"1.5-\n", ",", 1),
    (b"1.2.3\n", ",", 1), (b"1.2.3,4\n", ",", 2), (b"..\n", ",", 1), (b".\n", ",", 1), (b".,1\n", ",", 2),
    (b"-.\n", ",", 1), (b"+.\n", ",", 1), (b"-.,1\n", ",", 2), (b".-5\n", ",", 1), (b"1..5\n", ",", 1),
    (b"1,,3\n", ",", 3), (b",2,3\n", ",", 3), (b"1,2,\n", ",", 3), (b",,\n", ",", 3), (b"1,2,3,\n", ",", 3),
    (b"1,2,3\n\n4,5,6\n", ",", 3), (b"\n1,2,3\n", ",", 3), (b"1,2,3\n\n", ",", 3), (b"1\n\n2\n", ",", 1),
    (b"1,2\n", ",", 3), (b"1,2,3,4\n", ",", 3), (b"1,2,3\n4,5\n", ",", 3), (b"1,2,3,4,5,6\n", ",", 3),
    (b"1,2\n3,4\n5,6\n", ",", 3), (b"1,2,3\n4,5,6,7\n", ",", 3),
    (b"1234567890123456,1\n", ",", 2), (b"12345678901234567,1\n", ",", 2), (b"-1234567890123456\n", ",", 1),
    (b"9007199254740993\n", ",", 1), (b"9223372036854775807\n", ",", 1), (b"9223372036854775808\n", ",", 1),
    (b"-9223372036854775809\n", ",", 1), (b"99999999999999999999999\n", ",", 1),
    (b"1234567890123.4567\n", ",", 1), (b"900719925474099.3\n", ",", 1), (b"0.1234567890123456\n", ",", 1),
    (b"nan,1,2\n", ",", 3), (b"NaN\n", ",", 1), (b"inf,1\n", ",", 2), (b"-inf\n", ",", 1), (b"1e5\n", ",", 1),
    (b"1E5,2\n", ",", 2), (b"1e-3\n", ",", 1), (b"0x10\n", ",", 1), (b"1_000\n", ",", 1),
    (b" 1,2,3\n", ",", 3), (b"1 ,2,3\n", ",", 3), (b"1, 2,3\n", ",", 3), (b"1,2,3 \n", ",", 3), (b"1\t,2\n", ",", 2),
    (b"# comment\n1,2,3\n", ",", 3), (b"1,2,3 # note\n", ",", 3), (b"1,2,3\n#\n", ",", 3), (b"1,2#,3\n", ",", 3),
    ("1,2,\u00b53\n".encode(), ",", 3), (b"1,2,\xff\n", ",", 3), (b"\xef\xbb\xbf1,2,3\n", ",", 3),
    ("\u0661,2\n".encode(), ",", 2), (b"1,2,3\x00\n", ",", 3), (b"\x00\n", ",", 1), (b"1\x002\n", ",", 1),
    (b"x,y,z\n1,2,3\n", ",", 3), (b"1,2,3\nx,y,z\n4,5,6\n", ",", 3), (b'"1",2,3\n', ",", 3),
    (b"\n", ",", 1), (b"\n\n\n", ",", 3), (b"\r\n", ",", 1), (b"\r\n\r\n", ",", 3), (b"\r", ",", 1), (b"\r\r", ",", 3),
    (b"1,2\r3,4\n", ",", 3), (b"1\r2,3\n", ",", 2), (b"1,2,3\r\r\n", ",", 3), (b"1,2,3\n\r4,5,6\n", ",", 3),
    (b"\r1,2,3\n", ",", 3), (b"1,2,3\r4,5,6\r7,8,9\r", ",", 3), (b"1,2,3\r4,5,6\r7,8,9\r10,11,12\r", ",", 3),
    (b"1,2,3\r", ",", 3), (b"1,2,3\r\n4,5,6\r", ",", 3),
    (b"1;2;3\n", ",", 3), (b"1,2,3\n", ";", 3), (b"1\t2\t3\n", ",", 3), (b"1,2;3\n", ";", 2),
    (b"1," * 20000 + b"1\n", ",", 3), (b"1," * 20000 + b"1\n", ",", 20001), (b"1" * 100000 + b"\n", ",", 1),
    (b"1.5," * 5000 + b"1.5\n", ",", 5001),
]


@pytest.mark.parametrize("block, delim, ncol", HOSTILE, ids=[repr(h[0][:24]) for h in HOSTILE])
def test_hostile_block_gives_none_or_loadtxts_array(block, delim, ncol):
    check(block, delim, ncol)


# Bugs the tests above found (each returned an array, or raised, before the fix in text.py):
# a lone CR was dropped, joining two lines into one row ("1\r2,3" read as [12, 3]; a logger's line cut
# short and restarted after a CR, "1.000,2\r3.000,4.000,5.000", read as [1, 23, 4, 5]) or accepted where
# loadtxt refuses ("1,2,3\r\r\n"); a block of only CRs raised IndexError; a non-ASCII delimiter raised
# UnicodeDecodeError.
@pytest.mark.parametrize("block, delim, ncol", [
    (b"1\r2,3\n", ",", 2), (b"1.000,2\r3.000,4.000,5.000\n", ",", 4), (b"1,2\r3,4\n", ",", 3),
    (b"1,2,3\r\r\n", ",", 3), (b"\r", ",", 1), (b"\r\r", ",", 3), (b"1\n2\n", "\u20ac", 1), (b"1\n2\n", "\xe9", 1),
])
def test_found_bugs_stay_fixed(block, delim, ncol):
    assert _parse_decimal(block, _info(delim, ncol)) is None


@pytest.mark.parametrize("delim", [" ", "|", ":", "e", "\x0b", "\x00", "\r", "\n", ".", "-", "5", ",,", "", None])
def test_odd_delimiters(delim):
    """Delimiters sniff never picks (one space, letters, control bytes, number bytes, two characters):
    still None or loadtxt's array, never an exception."""
    d = delim if delim else ","
    for block in (b"1%s2%s3\n" % ((d.encode(),) * 2), b"1e2\n", b"12\n-3\n", b"1.5\r\n2.5\r\n"):
        for ncol in (1, 2, 3):
            if delim is None or len(delim) != 1:
                assert _parse_decimal(block, _info(delim, ncol)) is None
            else:
                check(block, delim, ncol)


@pytest.mark.parametrize("token", ["9999999999999999", "9007199254740993", "9007199254740995", "-999999999999999",
                                   "+999999999999999", "999999999999999.", ".999999999999999", "-.99999999999999",
                                   "0.00000000000001", "-0.0000000000000", "-000000000000000", "+.00000000000000"])
def test_sixteen_byte_numbers_are_fast_and_exact(token):
    """The longest numbers the fast path takes: 16 digits (one rounding, int64 to float64, like
    strtod's), 15 digits with a sign or a point, 14 with both, 14 decimals, zeros of either sign."""
    assert len(token) == text._MAX_TOKEN
    block = (token + "," + token + "\n").encode() * 3
    assert check(block, ",", 2) is not None


HOSTILE_BYTES = [bytes([c]) for c in b"0123456789+-.,;\t\r\n #eE\"x"] + [b"\x00", b"\xff", b"\xc3\xa9", b"nan", b"1e5"]


@SETTINGS
@given(printf_tables(), st.lists(st.tuples(st.sampled_from(["insert", "replace", "delete"]), st.integers(0, 10**6),
                                           st.sampled_from(HOSTILE_BYTES)), min_size=1, max_size=4))
def test_mutated_tables_never_wrong(table, edits):
    """A plain table with a few bytes inserted, replaced or deleted (the damage a serial line does)."""
    block, delim, ncol = table
    b = bytearray(block)
    for op, pos, byte in edits:
        i = pos % (len(b) + 1)
        if op == "insert":
            b[i:i] = byte
        elif op == "replace":
            b[i:i + 1] = byte
        else:
            del b[i:i + 1]
    check(bytes(b), delim, ncol)


@SETTINGS
@given(st.text("0123456789+-.,;\t\r\n #e", max_size=60), st.sampled_from(DELIMS), st.integers(1, 4))
def test_byte_soup_never_wrong(soup, delim, ncol):
    check(soup.encode(), delim, ncol)


@SETTINGS
@given(st.binary(max_size=60), st.integers(1, 4))
def test_random_bytes_never_wrong(block, ncol):
    check(block, ",", ncol)


def test_parse_block_reports_a_joined_line():
    """The general parsers, which take over from the fast path, name the line a lone CR spoils."""
    info = TableInfo("log.csv", ",", 4, None, 1, 0)
    with pytest.raises(InputError, match=r"log\.csv, line 12: expected 4 numbers"):
        _parse_block(b"1.000,2.000,3.000,4.000\n1.000,2\r3.000,4.000,5.000\n", info, first_line=11)


# ---------------------------------------------------------------------------------------------
# 3. End to end: read_text and iter_blocks on files
# ---------------------------------------------------------------------------------------------

def _good_lines(n: int, start: int = 0) -> list[str]:
    return [f"{(i % 997) * 0.013:.3f},{(i % 101) - 50.5:.3f},{-(i % 31) * 0.25:.3f},{(i % 7) * -1.5:.3f}\n"
            for i in range(start, start + n)]


def _ref_file(path: str, info: TableInfo) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.loadtxt(path, delimiter=info.delimiter, skiprows=info.data_line - 1, comments="#", ndmin=2)


@pytest.fixture(scope="module")
def big_lines():
    """Lines enough for more than one default block (4 MiB)."""
    lines = _good_lines(10000)
    reps = text._BLOCK_BYTES // len("".join(lines).encode()) + 1
    return lines * reps


@pytest.mark.parametrize("bad", ["1.000,2\r3.000,4.000,5.000", "1.000,2.000,,4.000", "1.000,2.000,3.000",
                                 "1.000,2.0.00,3.000,4.000", "1.000,-,3.000,4.000", "t,x,y,z", "1.000,2.000,3.000,4.000,5.000"])
def test_read_text_names_a_bad_line_in_a_later_block(tmp_path, big_lines, bad):
    path = tmp_path / "log.csv"
    lines = ["t,x,y,z\n"] + big_lines + [bad + "\n"] + _good_lines(50)
    path.write_text("".join(lines), newline="")
    assert path.stat().st_size > text._BLOCK_BYTES + 1000  # the bad line is past the first block
    bad_no = len(lines) - 50  # 1-based number of the bad line
    with pytest.raises(InputError, match=rf"log\.csv, line {bad_no}: "):
        read_text(path)


def test_read_text_of_several_blocks_equals_loadtxt(tmp_path, big_lines, monkeypatch):
    path = tmp_path / "log.csv"
    path.write_text("t,x,y,z\n" + "".join(big_lines) + "-0.000,+1.500,-.250,5.000", newline="")
    calls = []
    real = text._parse_decimal
    monkeypatch.setattr(text, "_parse_decimal", lambda b, i: calls.append(real(b, i)) or calls[-1])
    got = read_text(path)
    ref = _ref_file(str(path), got.info)
    assert len(calls) >= 2 and all(c is not None for c in calls[:-1])  # several blocks, read fast
    _assert_identical(got.xyz, ref[:, 1:], "xyz")
    _assert_identical(got.time, ref[:, 0], "time")


SEGMENTS = {
    "fixed": lambda i: f"{i * 0.37 - 20:.3f},{-i * 1.25:.2f},{i % 5 - 2},{(i % 3) * -0.5:.1f}\n",  # fast
    "zeros": lambda i: f"-0.000,-0.00,-0,{-0.0 if i % 2 else 0.0:.1f}\n",  # fast, signed zeros
    "plus": lambda i: f"+{i * 0.5:.3f},+.25,5.,-{i}\n",  # fast: '+', '.25', '5.'
    "crlf": lambda i: f"{i * 0.11:.3f},{i * -0.02:.2f},{i},{i * 0.3:.1f}\r\n",  # fast
    "exp": lambda i: f"{i * 1.7e-3:.6e},{i * -3.1:.6e},{i}e0,{i * 0.5:.1f}\n",  # loadtxt
    "repr": lambda i: f"{i / 7!r},{-i / 3!r},{i},{i * 0.1!r}\n",  # varying decimals: loadtxt
    "comment": lambda i: f"# note {i}\n{i * 0.5:.3f},1.00,2,3.0\n\n",  # comments, blank lines: loadtxt
    "spaces": lambda i: f" {i * 0.5:.3f}, {i:.2f},{i} ,3.0\n",  # loadtxt
    "long": lambda i: f"{123456789012345 + i}.5,{-i * 0.5:.2f},{i},{i:.1f}\n",  # 17 bytes: loadtxt
}


def _mixed_file(path, kinds, rows_per_segment: int, final_newline: bool = True) -> None:
    out, i = ["t,x,y,z\n"], 0
    for k in kinds:
        for _ in range(rows_per_segment):
            out.append(SEGMENTS[k](i))
            i += 1
    body = "".join(out)
    if not final_newline:
        body = body.rstrip("\r\n")
    with open(path, "w", newline="") as fh:
        fh.write(body)


def test_blocks_mixing_fast_and_general_parsers_equal_loadtxt(tmp_path, monkeypatch):
    path = tmp_path / "mixed.csv"
    _mixed_file(path, list(SEGMENTS) + list(SEGMENTS)[::-1], rows_per_segment=40, final_newline=False)
    info = sniff(path)
    calls = []
    real = text._parse_decimal
    monkeypatch.setattr(text, "_parse_decimal", lambda b, i: calls.append(real(b, i)) or calls[-1])
    got = np.concatenate(list(iter_blocks(info, block_bytes=700)))
    fast = sum(c is not None for c in calls)
    assert fast >= 5 and len(calls) - fast >= 5, (fast, len(calls))  # both kinds of block were read
    _assert_identical(got, _ref_file(str(path), info), "mixed blocks")
    whole = read_text(path)  # one block, read by loadtxt
    _assert_identical(whole.xyz, _ref_file(str(path), info)[:, 1:], "read_text")


@settings(max_examples=max(N_EXAMPLES // 4, 20), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from(sorted(SEGMENTS)), min_size=1, max_size=8), st.integers(1, 30),
       st.integers(16, 2000), st.booleans())
def test_any_block_size_and_mix_equals_loadtxt(kinds, rows, block_bytes, final_newline):
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "mixed.csv")
        _mixed_file(path, kinds, rows, final_newline)
        info = sniff(path)
        got = np.concatenate(list(iter_blocks(info, block_bytes=block_bytes)))
        _assert_identical(got, _ref_file(path, info), (kinds, rows, block_bytes))
