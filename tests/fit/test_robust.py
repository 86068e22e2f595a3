"""Outliers, degenerate clouds and bad input."""

import numpy as np
import pytest

import spherecal
from spherecal import InputError, InsufficientDataError
from spherecal.simulate import simulate
from tests.conftest import BOARD, interleaved_sensors, shared


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_five_percent_gross_outliers_do_not_move_the_result(seed):
    clean = simulate(1000, noise=0.005, seed=seed, **BOARD)
    dirty = simulate(1000, noise=0.005, seed=seed, outliers=0.05, **BOARD)
    a = clean.score(spherecal.fit(clean.raw))
    cal = spherecal.fit(dirty.raw)
    b = dirty.score(cal)
    assert b["norm_rms"] <= 1.5 * a["norm_rms"] + 2e-4
    # outliers are flagged, not silently dropped: most simulated ones are among the flagged
    flagged = np.zeros(len(dirty.raw), dtype=bool)
    flagged[list(cal.quality.outliers)] = True
    assert flagged[dirty.outlier].mean() > 0.8
    assert flagged[~dirty.outlier].mean() < 0.01
    assert any("outliers" in w for w in cal.quality.warnings)


def test_non_robust_geometric_is_pulled_by_outliers():
    dirty = simulate(1000, noise=0.005, seed=0, outliers=0.05, **BOARD)
    robust = dirty.score(spherecal.fit(dirty.raw))
    plain = dirty.score(spherecal.fit(dirty.raw, method="geometric"))
    assert plain["norm_rms"] > 2 * robust["norm_rms"]


def test_constant_reading_refused():
    with pytest.raises(InsufficientDataError, match="same"):
        spherecal.fit(np.tile([100.0, 20.0, -5.0], (50, 1)))


def test_too_few_readings_refused():
    with pytest.raises(InsufficientDataError, match="only 5 usable readings"):
        spherecal.fit(np.random.default_rng(0).normal(size=(5, 3)))


def test_collinear_cloud_refused():
    t = np.linspace(-1, 1, 200)[:, None]
    with pytest.raises(InsufficientDataError, match="line"):
        spherecal.fit(t * np.array([1.0, 2.0, 0.5]) + 3)


@pytest.mark.parametrize("bad", [np.zeros((10, 2)), np.zeros(30), [["a", "b", "c"]] * 20])
def test_wrong_shape_is_an_input_error(bad):
    with pytest.raises(InputError, match="samples"):
        spherecal.fit(bad)


def test_bad_options_name_the_argument():
    x = simulate(200, seed=1).raw
    with pytest.raises(InputError, match="method"):
        spherecal.fit(x, method="magic")
    with pytest.raises(InputError, match="model"):
        spherecal.fit(x, model="cubic")
    with pytest.raises(InputError, match="field"):
        spherecal.fit(x, field=-1)
    with pytest.raises(InputError, match="sensor"):
        spherecal.fit(x, sensor="gyro")


def test_nan_rows_ignored_and_counted():
    sim = simulate(500, seed=3, **BOARD)
    raw = sim.raw.copy()
    raw[[10, 20, 30]] = np.nan
    raw[40, 1] = np.inf
    cal = spherecal.fit(raw)
    assert cal.quality.n_dropped == 4
    assert cal.quality.n_samples == 500
    assert any("NaN" in w for w in cal.quality.warnings)


def test_planar_vehicle_yaw_gives_reduced_model_with_warning():
    # no misalignment here: the rotation an ellipsoid cannot see is the joint alignment's job
    board = dict(BOARD, misalignment=(0, 0, 0))
    sim = simulate(1000, coverage="yaw", tilt=0, noise=0.005, seed=1, **board)
    cal = spherecal.fit(sim.raw)
    assert cal.model.startswith("planar")
    assert cal.quality.held and "offset along the plane normal" in cal.quality.held[0]
    assert any("plane" in w and "tilt" in w for w in cal.quality.warnings)
    # the convention holds on its own readings: |calibrated| ~ field (the in-plane magnitude)
    e = np.linalg.norm(cal.apply(sim.raw), axis=1) / cal.field - 1
    assert np.sqrt(np.mean(e**2)) < 0.015
    assert cal.field == pytest.approx(0.5 * np.linalg.norm(sim.truth.field), rel=0.05)  # cos(60 deg)
    # predictions only where they hold
    assert cal.quality.prediction_domain == "plane"
    assert np.all(np.linalg.eigvalsh(cal.matrix) > 0)
    # inside the attitudes it saw, headings still hold: fresh level readings, heading error small
    fresh = simulate(2000, coverage="yaw", tilt=0, noise=0.0, seed=99, **board)
    h = cal.apply(fresh.raw)
    truth = fresh.true_field
    # heading = angle in the sensor's horizontal plane, compared up to a constant (mounting) angle
    err = np.angle(np.exp(1j * (np.arctan2(h[:, 1], h[:, 0]) - np.arctan2(truth[:, 1], truth[:, 0]))))
    err = np.angle(np.exp(1j * (err - np.angle(np.mean(np.exp(1j * err))))))
    assert np.degrees(np.sqrt(np.mean(err**2))) < 0.5
    # and the paper baseline on the same cloud: refused rather than garbage
    with pytest.raises(InsufficientDataError):
        spherecal.fit(sim.raw, method="paper")


def test_partial_cap_is_never_mirrored_or_collapsed():
    for seed in range(5):
        sim = simulate(800, coverage="cap", cap_angle=45, noise=0.01, seed=seed, **BOARD)
        try:
            cal = spherecal.fit(sim.raw)
        except InsufficientDataError:
            continue  # refusing is allowed; a silent wrong answer is not
        sc = sim.score(cal)
        assert not sc["mirrored"]
        assert np.all(np.linalg.eigvalsh(cal.matrix) > 0)
        assert sc["norm_rms"] * 100 <= 4 * cal.quality.predicted_norm_error_percent + 0.1
        assert any("covered" in w for w in cal.quality.warnings)


def test_coverage_warning_names_the_motion():
    sim = simulate(1000, coverage="hemisphere", seed=0)
    w = " ".join(spherecal.fit(sim.raw).quality.warnings)
    assert "directions are covered" in w and "-Z" in w and "turn the device about its" in w


def test_correlated_residuals_inflate_the_uncertainty():
    from spherecal.fit.geometric import correlation_time

    rng = np.random.default_rng(0)
    white = rng.normal(size=5000)
    assert correlation_time(white) < 1.5
    slow = np.convolve(rng.normal(size=5100), np.ones(100) / 10, mode="valid")[:5000]
    assert 50 < correlation_time(slow) < 250
    # a cloud whose disturbance drifts slowly gets a wider, honest prediction than a white one
    sim = simulate(3000, coverage="hemisphere", noise=0.002, seed=1, **BOARD)
    drift = np.convolve(rng.normal(size=3200), np.ones(200) / np.sqrt(200), mode="valid")[:3000]
    # the field strength wanders slowly, as when the device moves through a non-uniform field
    raw = sim.raw + (sim.raw - sim.truth.offset) * (drift * 0.01)[:, None]
    a, b = spherecal.fit(sim.raw), spherecal.fit(raw)
    assert b.quality.correlation_time > 20 * a.quality.correlation_time
    assert b.quality.predicted_norm_error_percent > 3 * a.quality.predicted_norm_error_percent


def test_gain_prior_only_when_units_are_physical_and_shared():
    sim = simulate(800, coverage="cap", cap_angle=40, noise=0.01, seed=0, **BOARD)
    off = spherecal.fit(sim.raw, field=1.0)
    on = spherecal.fit(sim.raw, field=1.0, units="uT")
    counts = spherecal.fit(sim.raw, field=1.0, units="counts")
    assert off.metadata["fit"]["gain_prior"] is None and counts.metadata["fit"]["gain_prior"] is None
    assert on.metadata["fit"]["gain_prior"] == 0.1
    # the gain prior pins the radius of a small cap: the fitted gain moves towards the truth (1)
    gain = lambda c: np.linalg.det(c.matrix) ** (1 / 3)  # noqa: E731
    true_gain = np.linalg.det(sim.truth.matrix) ** (1 / 3)
    assert abs(gain(on) - true_gain) <= abs(gain(off) - true_gain) + 1e-9
    with pytest.raises(InputError, match="gain_prior"):
        spherecal.fit(sim.raw, gain_prior=0.1)


# ---------------------------------------------------------------- issue 10: far outliers, refusals
def _box_outliers(frac, n=5000, seed=0):
    rng = np.random.default_rng(seed)
    k = int(frac * n)
    u = rng.normal(size=(n - k, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    centre = np.array([10.0, -20.0, 30.0])
    good = centre + 50 * u + rng.normal(scale=0.25, size=u.shape)
    bad = centre + rng.uniform(-1000, 1000, size=(k, 3))
    x = np.vstack([good, bad])
    return x[rng.permutation(n)], centre


@pytest.mark.parametrize("frac", [0.05, 0.2, 0.3, 0.4])
def test_far_outliers_up_to_40_percent(frac):
    x, centre = _box_outliers(frac)
    cal = spherecal.fit(x)
    assert np.linalg.norm(cal.offset - centre) < 0.01 * 50
    assert cal.field == pytest.approx(50, rel=0.01)
    assert cal.quality.n_outliers >= 0.99 * frac * len(x)


def test_mostly_garbage_is_refused():
    x, _ = _box_outliers(0.6)
    with pytest.raises(InsufficientDataError, match="near one ellipsoid|not-ellipsoid"):
        spherecal.fit(x)


def test_one_glitch_far_away_and_the_digits_of_the_file(tmp_path):
    from spherecal.io import read

    x = read(shared("hmc5883l_mpu6050_full_sphere", "hmc5883l_compass_export.csv")).xyz
    clean = spherecal.fit(x)
    g = np.vstack([x, x[100] + [120, -90, 140]])
    for fmt in ("%.6f", "%.8g"):
        p = tmp_path / "g.csv"
        np.savetxt(p, g, delimiter=",", fmt=fmt, header="x,y,z", comments="")
        cal = spherecal.fit(read(p).xyz)
        assert cal.model == "full"
        assert np.linalg.norm(cal.offset - clean.offset) < 1e-4 * clean.field
        assert cal.field == pytest.approx(clean.field, rel=1e-4)
        assert len(x) in cal.quality.outliers  # the glitch's row is flagged


def test_overflow_value_of_the_hmc5883l():
    sim = simulate(1500, seed=4, field=500.0, **BOARD)
    x = sim.raw.copy()
    x[::50] = -4096.0  # the HMC5883L's overflow reading, once every 50
    cal = spherecal.fit(x)
    assert np.linalg.norm(cal.offset - sim.truth.offset) < 0.01 * 500
    # the overflow value is the bottom rail of every axis: set aside as saturated, each of them
    assert cal.quality.n_saturated == 30 and set(cal.quality.saturated_rows) == set(range(0, 1500, 50))
    assert {r["axis"] for r in cal.quality.saturated} == {"X", "Y", "Z"}


def test_a_still_device_is_refused():
    rng = np.random.default_rng(0)
    still = np.array([0.21, -0.05, 0.43]) + rng.normal(scale=0.002, size=(400, 3))
    with pytest.raises(InsufficientDataError, match="never moved"):
        spherecal.fit(still, sensor="magnetometer")
    # with its unit stated, it is still "never moved", not a unit mixed up (in uT this cloud reads 0.5 uT)
    with pytest.raises(InsufficientDataError, match="never moved"):
        spherecal.fit(still * 100, sensor="magnetometer", units="uT")


def test_implausible_magnitudes_are_refused_with_the_rule():
    sim = simulate(1000, seed=2, field=1.0, **BOARD)
    with pytest.raises(InsufficientDataError, match="magnitude.*uT"):
        spherecal.fit(sim.raw, sensor="magnetometer", units="uT")  # 1 uT: not the Earth's field
    cal = spherecal.fit(sim.raw * 48, sensor="magnetometer", units="uT")  # 48 uT: fine
    assert 45 < cal.field < 52
    acc = simulate(800, seed=3, field=1.0, **dict(BOARD, offset=(4.5, 0, 0)))
    with pytest.raises(InsufficientDataError, match="offset is 4.5"):
        spherecal.fit(acc.raw, sensor="accelerometer", units="g", field=1.0)
    # checks=False reports the fit with the reasons as warnings
    cal = spherecal.fit(acc.raw, sensor="accelerometer", units="g", field=1.0, checks=False)
    assert any("overridden" in w and "offset" in w for w in cal.quality.warnings)


def test_a_unit_mixed_up_is_a_wrong_option_naming_the_right_unit():
    sim = simulate(1000, seed=2, field=0.5, **BOARD)  # 0.5 gauss
    with pytest.raises(InputError, match=r"units: readings stated in uT give a field of 0.5\d* uT; read as gauss they give 50"):
        spherecal.fit(sim.raw, sensor="magnetometer", units="uT")
    with pytest.raises(InputError, match="state the unit g "):
        spherecal.fit(simulate(800, seed=3, field=1.0, **BOARD).raw, sensor="accelerometer", units="m/s^2")
    # no unit fits (1.7 uT is 0.017 gauss, 1700 nT): the refusal of poor data stays (exit 3)
    with pytest.raises(InsufficientDataError, match="magnitude"):
        spherecal.fit(sim.raw * 3.4, sensor="magnetometer", units="uT")


def test_pre_normalised_readings_are_warned():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    cal = spherecal.fit(np.round(50 * u, 4), sensor="magnetometer", units="uT")
    assert any("already" in w and "raw" in w for w in cal.quality.warnings)


def test_interleaved_sensors_are_refused_as_mixed():
    # three sensors' rows interleaved (1000, 8000 and 60000 counts per unit): a fit finds one of them
    # and sets the other two thirds aside; that describes a minority of the readings, not a calibration
    x = interleaved_sensors(20000)
    with pytest.raises(InsufficientDataError, match=r"mixed: 67 % of the 60000 usable readings"):
        spherecal.fit(x)
    cal = spherecal.fit(x, checks=False)  # the reason becomes a warning; the fit is the 8000-count sensor's
    assert any("mixed: 67 %" in w for w in cal.quality.warnings)
    assert cal.quality.n_outliers == pytest.approx(40000, rel=0.01)
