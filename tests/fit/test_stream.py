"""The streaming fit agrees with the in-memory fit and keeps memory bounded."""

import numpy as np
import pytest

import spherecal
from spherecal.fit.stream import MomentAccumulator, fit_stream
from spherecal.fit import algebraic
from spherecal.simulate import simulate
from tests.conftest import BOARD, interleaved_sensors


def test_moments_transform_exactly():
    sim = simulate(5000, seed=2, **BOARD)
    acc = MomentAccumulator()
    for i in range(0, 5000, 700):
        acc.add(sim.raw[i:i + 700])
    c, s, Sn = acc.normalisation()
    x = sim.raw
    assert c == pytest.approx(x.mean(axis=0))
    direct = algebraic.moment_matrix((x - c) / s)
    assert np.abs(Sn - direct).max() < 1e-9


def test_streaming_matches_in_memory():
    sim = simulate(60000, seed=5, noise=0.005, **BOARD)
    mem = spherecal.fit(sim.raw)
    blocks = lambda: (sim.raw[i:i + 9000] for i in range(0, len(sim.raw), 9000))  # noqa: E731
    st = fit_stream(blocks)
    assert st.quality.n_samples == 60000
    assert "streamed" in st.quality.basis
    a, b = sim.score(mem)["norm_rms"], sim.score(st)["norm_rms"]
    assert b < 3 * a + 2e-4
    assert np.abs(st.offset - mem.offset).max() < 2e-3


def test_outlier_share_is_of_every_reading_streamed():
    # the warning's share counts the stream's readings, not the subsample the quality figures are on
    sim = simulate(60000, seed=7, noise=0.005, **BOARD)
    x = sim.raw.copy()
    rng = np.random.default_rng(1)
    far = rng.choice(len(x), 6000, replace=False)
    x[far] *= 3.0  # 10 % far outliers
    st = fit_stream(lambda: (x[i:i + 9000] for i in range(0, len(x), 9000)), max_refine=2000)
    share = 100 * st.quality.n_outliers / st.quality.n_samples
    assert 9.5 <= share <= 11
    (warning,) = [w for w in st.quality.warnings if "set aside as outliers" in w]
    assert f"({share:.1f} %)" in warning


@pytest.mark.parametrize("block", [174762, 65536, 7777])
def test_the_streamed_screen_does_not_depend_on_where_blocks_end(block):
    # the first pass's uniform sample is the same set of readings whatever the blocks (one stream of
    # random keys), but it was kept in an order that depended on where blocks ended, and the screen's
    # random subsets on that order: three sensors interleaved in 174 762-row blocks were fitted to a
    # planar circle of radius 10^6 counts (2 % coverage) with exit 0, where other block sizes refused
    from spherecal.errors import InsufficientDataError

    x = interleaved_sensors(70000)
    with pytest.raises(InsufficientDataError, match=r"mixed: 6[5-9] % of the 210000 usable readings"):
        fit_stream(lambda: (x[i:i + block] for i in range(0, len(x), block)))


def test_interleaved_sensors_streamed_are_refused_as_mixed():
    # the streamed fit's M-estimator judges only its spread subsample; the share it sets aside over every
    # reading is estimated on the first pass's uniform sample, so the file is refused as in memory
    from spherecal.errors import InsufficientDataError

    x = interleaved_sensors(20000)
    blocks = lambda: (x[i:i + 20000] for i in range(0, len(x), 20000))  # noqa: E731
    with pytest.raises(InsufficientDataError, match=r"mixed: 6[5-9] % of the 60000 usable readings"):
        fit_stream(blocks)
    cal = fit_stream(blocks, checks=False)
    assert any(w.startswith("refusal rule overridden (checks off): mixed:") for w in cal.quality.warnings)
    # a clean stream with 10 % far outliers is not refused
    sim = simulate(30000, seed=3, noise=0.005, **BOARD)
    y = sim.raw.copy()
    y[::10] *= 3.0
    ok = fit_stream(lambda: (y[i:i + 7000] for i in range(0, len(y), 7000)))
    assert not any("mixed" in w for w in ok.quality.warnings)
