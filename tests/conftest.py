import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("SPHERECAL_SHARED_DATA", ROOT.parent / "shared" / "data"))
BUNDLED = ROOT / "src" / "spherecal" / "data"

# a board with every distortion an ellipsoid fit can see, plus a misalignment it cannot
BOARD = dict(scale=(1.08, 0.95, 1.02), cross=(0.03, -0.02, 0.015), misalignment=(1, -2, 3), offset=(0.3, -0.2, 0.5))


def interleaved_sensors(n_each: int):
    """Three sensors' rows interleaved in one file (1000, 8000 and 60000 counts per unit, rounded to
    counts): what a logger mixing its columns writes; every fit must refuse it as ``mixed``."""
    import numpy as np

    from spherecal.simulate import simulate

    parts = [simulate(n_each, seed=k, scale=(1.05, 0.97, 1.0), offset=(3.0, -2.0, 1.0), counts_per_unit=cpu,
                      noise=0.004).raw for k, cpu in enumerate((1000.0, 8000.0, 60000.0))]
    x = np.empty((3 * n_each, 3))
    for k, p in enumerate(parts):
        x[k::3] = p
    return np.round(x)


def in_ci() -> bool:
    """True under CI=true (or any CI value but "false"/"0"): nothing may be skipped then."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


# skips that stay skips under CI: the condition is the machine's, not a missing install
CI_ALLOWED_SKIPS = ("root may write anywhere", "the numpy path was requested (SPHERECAL_NO_KERNELS)")


def _ci_refuses(reason: str) -> bool:
    return in_ci() and not any(a in reason for a in CI_ALLOWED_SKIPS)


def _skip_reason(longrepr) -> str:
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2])
    return str(longrepr)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under CI a skipped test (a missing optional dependency, compiler or browser) is a failure."""
    outcome = yield
    rep = outcome.get_result()
    if rep.skipped and not hasattr(rep, "wasxfail"):
        reason = _skip_reason(rep.longrepr)
        if _ci_refuses(reason):
            rep.outcome = "failed"
            rep.longrepr = f"skipped under CI=true, which must run every test: {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    """Under CI a test file skipped whole (``pytest.importorskip`` at module level) is a failure."""
    outcome = yield
    rep = outcome.get_result()
    if rep.skipped:
        reason = _skip_reason(rep.longrepr)
        if _ci_refuses(reason):
            rep.outcome = "failed"
            rep.longrepr = f"{collector.nodeid} skipped under CI=true, which must run every test: {reason}"


# recordings of ../shared/data that the repository ships too (same bytes): a fresh clone runs their tests
BUNDLED_COPIES = {
    ("ardupilot_log171", "log171.bin"): ROOT / "examples" / "data" / "ardupilot_log171" / "log171.bin",
    ("imu_six_faces_ms2", "example_ferraris_session.csv"):
        ROOT / "examples" / "data" / "imu_six_faces_ms2" / "example_ferraris_session.csv",
    ("imu_six_faces_ms2", "example_ferraris_session_list.json"):
        ROOT / "examples" / "data" / "imu_six_faces_ms2" / "example_ferraris_session_list.json",
    ("qmc5883l_noisy", "noisy_raw_data.csv"): BUNDLED / "qmc5883l_noisy.csv",
    ("mpu6050_static_poses", "example_data_calibration.csv"): BUNDLED / "mpu6050_static_poses.csv",
}


def shared(*parts) -> Path:
    """A recording of ../shared/data (or the repository's own copy of it, :data:`BUNDLED_COPIES`):
    skipped when absent, a failure under CI=true (the house rule)."""
    p = SHARED.joinpath(*parts)
    if not p.exists() and tuple(parts) in BUNDLED_COPIES and BUNDLED_COPIES[tuple(parts)].exists():
        return BUNDLED_COPIES[tuple(parts)]
    if not p.exists():
        if in_ci():
            pytest.fail(f"shared recording {p} is not available (CI=true requires ../shared/data)")
        pytest.skip(f"shared recording {p} is not available")
    return p


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def browser():
    """One headless Chromium for the whole run (Playwright allows one sync driver per thread)."""
    from tests.browser import launch

    yield from launch()
