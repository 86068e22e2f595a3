"""Still intervals and static poses from continuous logs."""

import json

import numpy as np
import pytest

from spherecal.io import read
from spherecal.sensors import detect_still
from spherecal.sensors.static import describe_direction, moving_variance, pose_advice
from spherecal.simulate import simulate_pair
from tests.conftest import BUNDLED, shared


def test_moving_variance_matches_direct():
    x = np.random.default_rng(0).normal(size=(200, 3))
    mv = moving_variance(x, 10)
    assert mv[100] == pytest.approx(x[95:105].var(axis=0))


def test_simulated_log_poses_found():
    sim = simulate_pair(n_poses=20, per_pose=150, seed=3)
    st = detect_still(sim.acc_raw, sim.fs)
    assert len(st.poses) == 20
    # every detected pose lies inside one simulated still segment
    for p in st.poses:
        labels = set(sim.pose[p.start:p.stop])
        assert len(labels) == 1 and -1 not in labels


def test_an_init_time_longer_than_the_log_is_refused():
    """The still reference came from the whole log, motion included, when --init-time exceeded it."""
    from spherecal.errors import InputError

    sim = simulate_pair(n_poses=8, per_pose=150, seed=2)  # 15.5 s, the first pose still from the start
    with pytest.raises(InputError, match=r"init_time \(--init-time\): 10000 s of stillness .* longer than the log "
                                         r"\(15.5 s at 100 Hz\)"):
        detect_still(sim.acc_raw, sim.fs, init_time=1e4)
    assert len(detect_still(sim.acc_raw, sim.fs, init_time=1.0).poses) == 8  # within the log: as before


def test_bundled_mpu6050_session():
    rec = read(BUNDLED / "mpu6050_static_poses.csv", columns="ax,ay,az")
    gyro = read(BUNDLED / "mpu6050_static_poses.csv", columns="gx,gy,gz").xyz
    st = detect_still(rec.xyz, rec.sample_rate(), gyro=gyro, init_time=rec.init_time())
    assert st.distinct == 10  # the initial still period plus about nine hand-held poses
    assert st.poses[0].start < 100 and st.poses[0].stop > 3000  # the 36.5 s initial period
    # gyro at rest: its bias, the same as the mean of the initial still period
    assert np.allclose(st.gyro_bias, gyro[100:3500].mean(axis=0), atol=15)
    assert st.advice and "12" in st.advice[0]


def test_six_face_session_matches_its_section_list():
    path = shared("imu_six_faces_ms2", "example_ferraris_session.csv")
    sections = json.loads((path.parent / "example_ferraris_session_list.json").read_text())
    rec = read(path, columns="acc_x,acc_y,acc_z")
    st = detect_still(rec.xyz, 102.4)
    for face in ("x_p", "x_a", "y_p", "y_a", "z_p", "z_a"):
        s, e = sections[face]["start"], sections[face]["end"]
        covered = st.mask(len(rec.xyz))[s:e].mean()
        assert covered > 0.6, face
    assert st.distinct >= 6


def test_pose_advice_names_orientations():
    six = np.vstack([np.eye(3), -np.eye(3)])
    adv = pose_advice(six)[0]
    assert "found 6 distinct" in adv and "add 6 more" in adv and "corner" in adv
    assert describe_direction(np.array([0, 0, 1.0])) == "its +Z axis up"
    assert "edge between its +X and -Z" in describe_direction(np.array([1, 0, -1.0]))
