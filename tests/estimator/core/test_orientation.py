"""Orientation from raw inertial data: the models, the estimator, a real BROAD excerpt, the CLI."""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from estimator.app.cli import main
from estimator.core.kalman import EKF, System
from estimator.core.orientation import (
    OrientationParams,
    estimate_orientation,
    hard_iron_offsets,
    initial_orientation,
    orientation_errors,
    rest_samples,
)
from models import so3
from models.inertial import (
    Accelerometer,
    ConstantRateRotation,
    Gyroscope,
    MagnetometerHeading,
    MeanRevertingTranslation,
    orientation_space,
)
from sensors.session import Table, write_table
from tests.paths import DATA

jax.config.update("jax_enable_x64", True)

EXCERPT = DATA / "broad" / "07_fast_rotation_excerpt.csv"


def _rot(rpy_deg):
    return np.asarray(so3.euler_to_matrix(jnp.radians(jnp.asarray(rpy_deg, float))))


# --- models ----------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("dt", [0.0035, 0.1, 2.0])
def test_held_translation_matches_van_loan_discretisation(dt):
    """F and Q of the held sensor's linear motion equal a numerical discretisation of the same
    continuous system (``expm`` and the integral of the noise through it); the position's
    stationary deviation is the one asked for."""
    m = MeanRevertingTranslation(position_std=0.08, hold_time_constant=0.4, acceleration_time_constant=0.05)
    F, Q = (np.asarray(a) for a in m._blocks(jnp.asarray(dt)))
    w0, la = 1 / 0.4, 1 / 0.05
    A = np.array([[0, 1, 0], [0, 0, 1], [-w0 * w0 * la, -2 * w0 * la, -la]])
    std = np.asarray(m.stationary_std())
    # the white noise density that gives that stationary covariance: scale the unit-density one
    P_unit = scipy.linalg.solve_continuous_lyapunov(A, -np.diag([0.0, 0.0, 1.0]))
    q = 0.08**2 / P_unit[0, 0]
    F_ref = scipy.linalg.expm(A * dt)

    def spread(s):
        E = scipy.linalg.expm(A * s)
        return E @ np.diag([0.0, 0.0, q]) @ E.T

    Q_ref = scipy.integrate.quad_vec(spread, 0.0, dt, epsabs=1e-14, epsrel=1e-10)[0]
    np.testing.assert_allclose(F, F_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(Q, Q_ref, rtol=1e-6, atol=1e-12 * np.abs(Q_ref).max())
    assert np.linalg.eigvalsh(Q).min() > -1e-12 * np.abs(Q).max()
    assert std[0] == pytest.approx(0.08, rel=1e-9)


def test_gyroscope_and_accelerometer_predictions():
    space = orientation_space()
    R = _rot([20.0, -35.0, 110.0])
    x = space.make(
        float,
        orientation=R,
        angular_velocity=[0.1, -0.2, 0.3],
        gyro_bias=[0.01, 0.02, -0.03],
        acceleration=[1.0, 0.0, -2.0],
    )
    np.testing.assert_allclose(Gyroscope().predict(space, x), [0.11, -0.18, 0.27])
    f = np.asarray(Accelerometer().predict(space, x))
    np.testing.assert_allclose(f, R.T @ (np.array([1.0, 0.0, -2.0]) + [0.0, 0.0, 9.81]), atol=1e-12)
    still = orientation_space(linear=False)
    x0 = still.make(float, orientation=R)
    np.testing.assert_allclose(Accelerometer().predict(still, x0), R.T @ [0.0, 0.0, 9.81], atol=1e-12)
    # a sample far from |g| counts for less
    noisy = Accelerometer(acceleration_gain=3.0).prepare(still, x0, None, jnp.array([0.0, 0.0, 14.81]))
    assert float(noisy.noise.sigma) == pytest.approx(math.hypot(0.5, 15.0))


@pytest.mark.slow
def test_magnetometer_turns_about_the_vertical_only_and_refuses_disturbances():
    space = orientation_space(linear=False)
    R_true = _rot([10.0, 25.0, 40.0])
    field = np.array([0.0, 20.0, -40.0])  # north and down, µT
    m = R_true.T @ field
    R_est = _rot([0.0, 0.0, 6.0]) @ R_true  # 6 degrees of heading error
    x = space.make(float, orientation=R_est)
    P = jnp.eye(space.dim) * 0.01
    model = MagnetometerHeading(field_norm=float(np.linalg.norm(field)), dip=math.atan2(40.0, 20.0))
    prep = model.prepare(space, x, P, jnp.asarray(m))
    assert bool(prep.ok)
    r = float(model.residual(space, x, prep.z)[0])
    assert math.degrees(r) == pytest.approx(-6.0, abs=1e-9)
    H = jax.jacfwd(lambda d: model.residual(space, space.boxplus(x, d), prep.z))(jnp.zeros(space.dim))
    up = R_est.T @ [0.0, 0.0, 1.0]  # the vertical in the body frame: the only direction H sees
    np.testing.assert_allclose(H[0, :3], -up, atol=1e-9)
    np.testing.assert_allclose(H[0, 3:], 0.0)
    system = System(space, ConstantRateRotation(), (model,))
    new = EKF().update(system, model, x, P, jnp.asarray(m)).mean["orientation"]
    tilt_before = np.degrees(np.arccos(np.clip(R_est[2] @ R_true[2], -1, 1)))
    tilt_after = np.degrees(np.arccos(np.clip(np.asarray(new)[2] @ R_true[2], -1, 1)))
    assert tilt_after == pytest.approx(tilt_before, abs=1e-6)  # the update did not tilt
    assert (
        orientation_errors(
            np.asarray(so3.matrix_to_quat(new))[None], np.asarray(so3.matrix_to_quat(R_true))[None]
        )["heading_deg"]
        < 6.0 * 0.5
    )
    for bad in (1.2 * m, _rot([0.0, 30.0, 0.0]).T @ field):  # a magnet near (norm), steel (dip)
        assert not bool(model.prepare(space, space.make(float, orientation=R_true), P, jnp.asarray(bad)).ok)


def test_initial_orientation_from_gravity_and_field():
    R = _rot([15.0, -20.0, 70.0])
    R0 = initial_orientation(R.T @ [0.0, 0.0, 9.81], R.T @ [0.0, 22.0, -41.0])
    np.testing.assert_allclose(R0, R, atol=1e-9)
    tilt_only = initial_orientation(R.T @ [0.0, 0.0, 9.81])
    np.testing.assert_allclose(tilt_only[2], R[2], atol=1e-9)  # same vertical, heading free
    with pytest.raises(ValueError, match="accelerometer"):
        initial_orientation([0.0, 0.0, 0.0])


# --- the estimator on simulated and real data --------------------------------------------------------


def _turned(w, rate, rpy0_deg, bias, rng, acc_noise):
    """Orientations integrated from body rates ``w`` (rad/s, at ``rate`` Hz) from ``rpy0_deg``, and
    the gyroscope (biased, 0.003 rad/s noise) and accelerometer samples of a sensor turning in place."""
    R = [_rot(rpy0_deg)]
    for k in range(1, len(w)):
        R.append(R[-1] @ np.asarray(so3.exp(0.5 * (w[k - 1] + w[k]) / rate)))
    R = np.stack(R)
    gyr = w + bias + 0.003 * rng.standard_normal(w.shape)
    acc = np.einsum("nji,j->ni", R, [0.0, 0.0, 9.81]) + acc_noise * rng.standard_normal(w.shape)
    return R, gyr, acc


def _simulated(seconds=20.0, rate=100.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    w = np.stack([0.8 * np.sin(0.9 * t), 0.6 * np.cos(0.7 * t), 0.5 * np.sin(0.4 * t + 1.0)], 1)
    w[t < 1.0] = 0.0  # a second at rest, as recordings start
    bias = np.array([0.01, -0.008, 0.012])
    R, gyr, acc = _turned(w, rate, [10.0, 20.0, 30.0], bias, rng, 0.05)
    mag = np.einsum("nji,j->ni", R, [0.0, 20.0, -40.0]) + 0.2 * rng.standard_normal(w.shape)
    return t, gyr, acc, mag, R, bias


@pytest.mark.slow
def test_estimator_recovers_a_simulated_rotation_and_gyro_bias():
    """Pure rotation, no linear acceleration: both accelerometer models converge, the quasi-static
    one faster (it has no motion to tell gravity from); the gyroscope bias is found."""
    t, gyr, acc, mag, R, bias = _simulated()
    q_true = np.asarray(so3.matrix_to_quat(jnp.asarray(R)))
    res = estimate_orientation(t, gyr, acc, mag)
    e = orientation_errors(res.quat, q_true, t > 10.0)
    assert e["total_deg"] < 0.4 and e["inclination_deg"] < 0.25, e
    assert np.abs(res.gyro_bias[-1] - bias).max() < 1e-3
    assert res.mag_refused < 0.05 * len(t)
    assert np.all(np.isfinite(res.orientation_std)) and res.orientation_std[-1].max() < math.radians(2.0)
    still = OrientationParams(linear=False, acc_noise=0.5, acceleration_gain=3.0)
    quasi = estimate_orientation(t, gyr, acc, mag, params=still)
    assert orientation_errors(quasi.quat, q_true, t > 2.0)["total_deg"] < 0.25
    six = estimate_orientation(t, gyr, acc)
    assert orientation_errors(six.quat, q_true, t > 10.0)["inclination_deg"] < 0.3


@pytest.mark.slow
def test_a_late_magnetometer_is_read_at_the_time_its_samples_describe():
    """A magnetometer whose samples describe the sensor 5 samples (50 ms) before their stamps, as
    BROAD's IMU's describe it 4-5 samples before (docs/concepts/orientation.md): read on time, the
    heading lags the turn and the dip check refuses samples; with ``mag_delay`` it is as good as an
    on-time magnetometer's (measured: heading 1.04 -> 0.38 deg, on time 0.40; 176 -> 0 refused)."""
    t, gyr, acc, mag, R, _ = _simulated(seconds=12.0)
    late = np.concatenate([np.repeat(mag[:1], 5, axis=0), mag[:-5]])
    q_true = np.asarray(so3.matrix_to_quat(jnp.asarray(R)))
    runs = {
        "on time": estimate_orientation(t, gyr, acc, mag),
        "late": estimate_orientation(t, gyr, acc, late),
        "late, delay": estimate_orientation(t, gyr, acc, late, params=OrientationParams(mag_delay=0.05)),
    }
    e = {k: orientation_errors(r.quat, q_true, t > 6.0)["heading_deg"] for k, r in runs.items()}
    assert e["late"] > 2.0 * e["late, delay"], e
    assert e["late, delay"] < 1.1 * e["on time"] + 0.02, e
    assert runs["late"].mag_refused > 50 and runs["late, delay"].mag_refused == 0


@pytest.mark.slow
def test_a_magnet_on_the_sensor_is_found_and_taken_off_and_one_in_the_room_is_not(tmp_path, capsys):
    """A magnet fixed to the sensor from 5 s (20 % of the field, along the sensor's z): the samples
    fail the norm check until the last 10 s fit a sphere of the field's norm about it; its centre is
    then taken off and the magnetometer holds the heading again (measured after 16 s: 0.31 deg
    without, 0.07 with, 0.11 clean). A field added in the room (along the vertical, 5-15 s) is not a
    sphere of the field's norm, and a window holding its end and clean samples fits no one sphere
    in both halves (with the second before's fit as the check instead of the halves, such a window
    gave a wrong offset for 2 s and the heading 1.1 deg off): no offset."""
    t, gyr, acc, mag, R, _ = _simulated(seconds=30.0)
    q_true = np.asarray(so3.matrix_to_quat(jnp.asarray(R)))
    magnet = np.array([0.0, 0.0, 9.0])
    attached = mag + np.where((t >= 5.0)[:, None], magnet, 0.0)
    room = mag + np.where(((t >= 5.0) & (t < 15.0))[:, None], np.einsum("nji,j->ni", R, [0.0, 0.0, 8.0]), 0.0)
    off = OrientationParams(hard_iron_window=0.0)
    runs = {
        "clean": estimate_orientation(t, gyr, acc, mag),
        "attached": estimate_orientation(t, gyr, acc, attached),
        "attached, off": estimate_orientation(t, gyr, acc, attached, params=off),
        "room": estimate_orientation(t, gyr, acc, room),
    }
    heading = {k: orientation_errors(r.quat, q_true, t > 16.0)["heading_deg"] for k, r in runs.items()}
    found = np.linalg.norm(runs["attached"].mag_offset, axis=1) > 0
    assert 15.0 <= t[found][0] <= 16.0, t[found][0]  # once the window holds the magnet only
    assert np.all(found[t > 17.0])
    np.testing.assert_allclose(runs["attached"].mag_offset[-1], magnet, atol=0.2)
    assert heading["attached"] < 0.6 * heading["attached, off"], heading
    assert heading["attached"] < 1.2 * heading["clean"], heading
    for name in ("clean", "room", "attached, off"):
        assert not runs[name].mag_offset.any(), name
    assert runs["room"].mag_refused > 0  # the room's field was refused by the checks instead
    assert estimate_orientation(t[:200], gyr[:200], acc[:200]).mag_offset is None
    # the command line says for how long it took a magnet off
    csv = tmp_path / "imu.csv"
    columns = {"t": t}
    for name, samples in (("gyr", gyr), ("acc", acc), ("mag", attached)):
        columns.update({f"{name}_{a}": samples[:, i] for i, a in enumerate("xyz")})
    write_table(csv, Table(columns))
    assert main(["--no-cache", "orient", str(csv), "--mag", "--out", str(tmp_path / "q.csv")]) == 0
    printed = capsys.readouterr().out
    found_for = r"refused .* samples; a magnet on the sensor taken off the field for ([\d.]+) s; at rest"
    seconds = float(re.search(found_for, printed).group(1))
    assert seconds == pytest.approx(t[-1] - t[found][0], abs=0.05), printed


def test_the_magnet_on_a_real_board_is_found_from_its_field():
    """BROAD's attached-magnet trial (tests/data/broad/35_attached_magnet_field.csv: its field from
    3 s before the magnet is fixed to the board, every 4th sample): the offset is found once the
    last 10 s hold the magnet only (measured: from 17.0 s, 19 % of the field along the sensor's -z,
    as at the full rate), and the field less it has the undisturbed norm again (within 5 % on 98.6 %
    of those samples, against 29 % as measured)."""
    rows = np.loadtxt(DATA / "broad" / "35_attached_magnet_field.csv", delimiter=",", skiprows=1)
    t, mag = rows[:, 0], rows[:, 1:]
    norm = float(np.median(np.linalg.norm(mag[t <= 0.5], axis=1)))
    offsets = hard_iron_offsets(t, mag, norm)
    found = np.linalg.norm(offsets, axis=1) > 0
    assert not found[t < 13.0].any()  # no window holds the magnet only before 3 + 10 s
    assert 13.0 <= t[found][0] <= 19.0 and found[t > 19.0].all(), t[found][0]
    b = offsets[-1] / norm
    assert 0.15 < np.linalg.norm(b) < 0.22 and b[2] < -0.95 * np.linalg.norm(b), b
    off = lambda m: np.abs(np.linalg.norm(m, axis=1) / norm - 1) > 0.05  # noqa: E731
    assert off(mag[found] - offsets[found]).mean() < 0.05 and off(mag[found]).mean() > 0.5


def _rest_rotation_rest(seed=0):
    """6 s at rest, 8 s turning about every axis, 8 s at rest; 100 Hz, the gyroscope biased on
    every axis, its bias about the sensor's z axis (vertical at rest) as large as the others."""
    rng = np.random.default_rng(seed)
    rate = 100.0
    t = np.arange(int(22 * rate)) / rate
    moving = (t >= 6.0) & (t < 14.0)
    s = np.sin(np.pi * (t - 6.0) / 8.0) ** 2 * moving  # smooth start and stop
    w = s[:, None] * np.stack([0.8 * np.sin(1.3 * t), 0.6 * np.cos(0.9 * t), 0.7 * np.sin(0.5 * t)], 1)
    bias = np.array([0.006, -0.005, 0.008])
    R, gyr, acc = _turned(w, rate, [5.0, -8.0, 40.0], bias, rng, 0.03)
    return t, gyr, acc, R, bias, moving


def test_rest_is_found_only_after_the_sensor_has_been_still_for_its_minimum_time():
    t, gyr, acc, _, bias, moving = _rest_rotation_rest()
    rest = rest_samples(t, gyr, acc)  # 1.5 s still, the default
    assert not rest[t < 1.5].any() and rest[(t > 1.6) & (t < 5.9)].all()
    turning = np.linalg.norm(gyr - bias, axis=1) > math.radians(3.0)
    assert turning[moving].mean() > 0.8 and not rest[turning].any()
    assert not rest[moving & (t > 7.0)].any()  # the slow start is rest for as long as it is slow
    settled = t[np.argmax(rest & (t > 14.0))]  # the first rest sample after the motion
    last_turn = t[turning].max()
    assert last_turn + 1.5 <= settled < last_turn + 2.5  # 1.5 s still, once the slow end is still
    assert rest[t > 17.0].all()


@pytest.mark.slow
def test_rest_pins_the_gyroscope_bias_about_the_vertical_without_a_magnetometer():
    """6D (no magnetometer): where the sensor rests, a zero-rate update (``rest_noise``) makes
    the gyroscope's reading its bias on every axis. Without it the bias about the vertical cannot
    be seen before the sensor turns: through the first rest the heading drifts by that bias
    (0.008 rad/s, 0.46 deg/s), and the motion starts with it unknown."""
    t, gyr, acc, R, bias, _ = _rest_rotation_rest()
    q_true = np.asarray(so3.matrix_to_quat(jnp.asarray(R)))
    on = estimate_orientation(t, gyr, acc)  # the default: on
    off = estimate_orientation(t, gyr, acc, params=OrientationParams(rest_noise=0.0))
    a, b = np.searchsorted(t, [2.0, 5.99])  # within the first rest, once it is found

    def drift(res):  # deg of heading gained against the truth
        e = _quat_heading(res.quat, q_true)
        return abs(e[b] - e[a])

    np.testing.assert_array_equal(on.at_rest, rest_samples(t, gyr, acc))
    assert on.at_rest[a:b].all() and not off.at_rest.any()
    assert np.abs(on.gyro_bias[b] - bias).max() < 1e-3, on.gyro_bias[b]
    assert abs(off.gyro_bias[b][2] - bias[2]) > 4e-3, off.gyro_bias[b]  # not seen yet
    assert drift(on) < 0.1 and drift(off) > 1.0, (drift(on), drift(off))
    incl = [orientation_errors(r.quat, q_true)["inclination_deg"] for r in (on, off)]
    assert incl[0] < 0.15 and incl[1] > 2 * incl[0], incl  # measured 0.09 and 0.32 deg


def _quat_heading(q_est, q_ref):
    """The signed heading error (deg) of ``q_est conj(q_ref)``, per sample."""
    from estimator.core.orientation import _quat_multiply

    e = _quat_multiply(np.asarray(q_est), np.asarray(q_ref) * np.array([1, -1, -1, -1]))
    return np.degrees(2 * np.arctan(e[:, 3] / e[:, 0]))


def _excerpt():
    from sensors.session import RAW_IMU_SCHEMA, read_table

    table = read_table(EXCERPT, RAW_IMU_SCHEMA)
    truth = np.array([[float(c) if c else np.nan for c in table.extra[f"true_q{a}"]] for a in "wxyz"]).T
    moving = np.array([c == "1" for c in table.extra["movement"]])
    return table, truth, moving


@pytest.fixture(scope="module")
def broad():
    table, truth, moving = _excerpt()
    gyr, acc, mag = (table.stack(f"{s}_x", f"{s}_y", f"{s}_z") for s in ("gyr", "acc", "mag"))
    # this IMU's timing (docs/concepts/orientation.md, the BROAD benchmark)
    params = OrientationParams(gyro_delay=0.0035, mag_delay=0.0157)
    runs = {
        "9D": estimate_orientation(table["t"], gyr, acc, mag, params=params),
        "9D smoothed": estimate_orientation(table["t"], gyr, acc, mag, smooth=True, params=params),
        "6D": estimate_orientation(table["t"], gyr, acc, params=params),
        "9D float32": estimate_orientation(table["t"], gyr, acc, mag, params=params, dtype=jnp.float32),
    }
    return {k: orientation_errors(r.quat, truth, moving) for k, r in runs.items()}, runs


@pytest.mark.slow
def test_real_fast_rotation_excerpt_is_tracked_within_a_degree(broad):
    """The first seven seconds of BROAD's fast rotation (up to 25 rad/s), the filter started from
    one second of rest: about a degree, as the published VQF filter over the whole trial (0.96 deg
    inclination, 1.71 deg total; armtrack's whole-trial figures are in the user guide (docs/))."""
    errors, _ = broad
    assert errors["9D"]["samples"] > 1500
    assert errors["9D"]["inclination_deg"] < 1.25, errors
    assert errors["9D"]["total_deg"] < 2.0, errors
    assert errors["6D"]["inclination_deg"] < 1.25, errors
    assert errors["9D smoothed"]["inclination_deg"] <= errors["9D"]["inclination_deg"], errors
    assert errors["9D smoothed"]["total_deg"] <= errors["9D"]["total_deg"], errors


@pytest.mark.slow
def test_float32_agrees_with_float64_on_the_excerpt(broad):
    errors, runs = broad
    a, b = runs["9D"].quat, runs["9D float32"].quat
    diff = orientation_errors(b, a)["total_deg"]
    assert diff < 0.05, diff  # the user guide's documented tolerance
    assert abs(errors["9D float32"]["total_deg"] - errors["9D"]["total_deg"]) < 0.05


def test_estimator_refuses_bad_input_with_the_sample_named():
    t, gyr, acc, mag, _, _ = _simulated(seconds=1.0)
    with pytest.raises(ValueError, match="sample 3 .* is not after"):
        estimate_orientation(np.r_[t[:3], t[2], t[4:]], gyr, acc)
    bad = gyr.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="gyr: sample 5 is not finite"):
        estimate_orientation(t, bad, acc)
    with pytest.raises(ValueError, match=r"mag: expected shape \(100, 3\)"):
        estimate_orientation(t, gyr, acc, mag[:50])
    with pytest.raises(ValueError, match="unknown orientation parameter.*acc_nois"):
        OrientationParams().replace(acc_nois=1.0)


# --- the command line ----------------------------------------------------------------------------------


@pytest.mark.slow
def test_orient_command_writes_unit_quaternions_and_refuses_bad_files(tmp_path, capsys):
    table, truth, moving = _excerpt()
    out = tmp_path / "orient.csv"
    argv = ["--no-cache", "orient", str(EXCERPT), "--mag", "--gyro-delay", "0.0035"]
    argv += ["--mag-delay", "0.0157", "--out", str(out)]
    assert main(argv) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "t,qw,qx,qy,qz" and len(lines) == len(table) + 1
    q = np.array([[float(c) for c in line.split(",")[1:]] for line in lines[1:]])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    assert orientation_errors(q, truth, moving)["total_deg"] < 2.0
    printed = capsys.readouterr().out
    assert "refused" in printed and "at rest 0.0 s" in printed  # the excerpt rests 1 s, under the 1.5 s

    six = tmp_path / "six.csv"
    six.write_text("t,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0,0,0,0,0,0,9.8\n0.01,0,0,0,0,0,9.8\n")
    before = out.read_bytes()
    for argv, message in (
        ([str(six), "--mag"], "six.csv:1: --mag needs the columns mag_x,mag_y,mag_z"),
        ([str(tmp_path / "none.csv")], "none.csv: file not found"),
    ):
        assert main(["orient", *argv, "--out", str(out)]) == 2
        assert message in capsys.readouterr().err
    back = tmp_path / "back.csv"
    back.write_text("t,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0,0,0,0,0,0,9.8\n0,0,0,0,0,0,9.8\n")
    assert main(["orient", str(back), "--out", str(out)]) == 2
    assert "back.csv:3: column 't': time must increase" in capsys.readouterr().err
    params = tmp_path / "p.json"
    params.write_text('{"acc_nois": 1}')
    assert main(["orient", str(EXCERPT), "--params", str(params), "--out", str(out)]) == 2
    assert "unknown orientation parameter(s) acc_nois" in capsys.readouterr().err
    assert main(["orient", str(EXCERPT), "--mag", "--mag-delay", "nan", "--out", str(out)]) == 2
    assert "--mag-delay: orientation parameter mag_delay: expected a number" in capsys.readouterr().err
    assert out.read_bytes() == before  # nothing already written was touched
