"""Motion-capture import: readers, segments from markers, the shoulder frame, virtual sensors, and
scoring against truth. Real data: a UE_ADL excerpt under tests/data/ue-adl (see its SOURCES.md)."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import numpy as np
import pytest

from estimator.analysis.evaluate import EST_SCHEMA, evaluate
from estimator.app.cli import main
from sensors.mocap import (
    MarkerData,
    MocapError,
    VirtualSensors,
    import_to_session,
    import_trial,
    read_c3d,
    read_markers,
    read_trc,
    read_vicon_csv,
    virtual_session,
    write_trc,
)
from sensors.mocap.convert import LANDMARKS, UE_ADL_MAP, MarkerMap
from sensors.mocap.segments import (
    cluster_reference,
    fit_cluster,
    hinge_axis,
    joint_centre,
    landmarks_in_cluster,
)
from sensors.rotations import kabsch, rotvec_to_matrix
from sensors.session import TRUTH_SCHEMA, Table, read_session, read_table
from tests.paths import DATA as _DATA

DATA = _DATA / "ue-adl"
STATIC = DATA / "ADL001_static.csv"
RIGHT = DATA / "ADL001DR1_excerpt.csv"
LEFT = DATA / "ADL001DL1_excerpt.csv"


@pytest.fixture(scope="module")
def right():
    return import_trial(RIGHT, STATIC, "R")


@pytest.fixture(scope="module")
def left():
    return import_trial(LEFT, STATIC, "L")


# --- readers ---------------------------------------------------------------------------------------


def test_vicon_csv_reads_the_real_export():
    m = read_vicon_csv(RIGHT)
    assert m.subject == "ADL001"  # prefix stripped from 'ADL001:RSHO1', kept here
    assert m.names[0] == "RSHO1" and len(m.names) == 24
    assert len(m) == 300 and m.rate_hz == 100.0
    np.testing.assert_allclose(np.diff(m.t), 0.01, atol=1e-12)
    np.testing.assert_allclose(m["RSHO1"][0], [0.127093002, -0.276935394, 0.354727570], atol=1e-9)  # mm -> m


def _vicon_text(rows: list[str], units="mm") -> str:
    head = [
        "Trajectories",
        "100",
        ",,S1:A,,,S1:B,,,S1:C,,",
        "Frame,Sub Frame,X,Y,Z,X,Y,Z,X,Y,Z",
        ",," + ",".join([units] * 9),
    ]
    return "\ufeff" + "\n".join(head + rows) + "\n"


def test_vicon_gaps_empty_cells_zeros_and_short_rows(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text(
        _vicon_text(["1,0,1,2,3,4,5,6,7,8,9", "2,0,,,,4,5,6,0,0,0", "3,0,1,2,3,4,5,6"]), encoding="utf-8"
    )
    m = read_vicon_csv(path)
    assert m.subject == "S1" and m.names == ["A", "B", "C"]
    np.testing.assert_allclose(m["C"][0], [0.007, 0.008, 0.009])
    assert np.isnan(m["A"][1]).all()  # empty cells
    assert np.isnan(m["C"][1]).all()  # (0, 0, 0) is a gap, not a marker at the origin
    assert np.isnan(m["C"][2]).all()  # trailing empty cells trimmed by the exporter
    np.testing.assert_allclose(m["B"][:, 0], 0.004)


@pytest.mark.parametrize(
    "rows, expect",
    [
        (["1,0,1,2,x,4,5,6,7,8,9"], "t.csv:6: column 'A Z': expected a number, got 'x'"),
        (["1,0,1,2,3,4,5,6,7,8,9", "1,0,1,2,3,4,5,6,7,8,9"], "t.csv:7: frame numbers must increase"),
        ([], "t.csv:6: no frames after the header"),
        ([",0,1,2,3,4,5,6,7,8,9"], "t.csv:6: column 'Frame' is empty"),
    ],
)
def test_vicon_errors_name_file_and_line(tmp_path, rows, expect):
    path = tmp_path / "t.csv"
    path.write_text(_vicon_text(rows), encoding="utf-8")
    with pytest.raises(MocapError) as err:
        read_vicon_csv(path)
    assert expect in str(err.value) and "\n" not in str(err.value)


def test_vicon_unknown_units_and_not_vicon(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text(_vicon_text(["1,0,1,2,3,4,5,6,7,8,9"], units="in"), encoding="utf-8")
    with pytest.raises(MocapError, match=r"t.csv:5: column 3: unknown length unit 'in'"):
        read_vicon_csv(path)
    path.write_text("t,u,v\n0,1,2\n", encoding="utf-8")
    with pytest.raises(MocapError, match=r"t.csv:1: expected a 'Trajectories' section"):
        read_markers(path)
    with pytest.raises(MocapError, match=r"unknown motion-capture format '.txt'"):
        read_markers(tmp_path / "x.txt")


def test_trc_round_trip_keeps_positions_and_gaps(tmp_path):
    m = read_vicon_csv(STATIC)
    m.xyz[3, 2] = np.nan  # a gap
    back = read_trc(write_trc(m, tmp_path / "static.trc"))
    assert back.names == m.names and back.rate_hz == m.rate_hz
    np.testing.assert_allclose(back.xyz, m.xyz, atol=1e-8)  # 5 decimals of mm
    assert np.isnan(back.xyz[3, 2]).all() and not np.isnan(back.xyz[3, 1]).any()
    text = (tmp_path / "static.trc").read_text().splitlines()
    text[2] = text[2].replace("100", "fast", 1)
    (tmp_path / "bad.trc").write_text("\n".join(text))
    with pytest.raises(MocapError, match=r"bad.trc:3: column 'DataRate': expected a number, got 'fast'"):
        read_trc(tmp_path / "bad.trc")


def test_c3d_points_with_negative_residual_are_gaps(tmp_path):
    c3d = pytest.importorskip("c3d")
    writer = c3d.Writer(point_rate=100.0, point_units="mm  ")
    frames = []
    for k in range(5):
        pts = np.zeros((2, 5), np.float32)
        pts[:, :3] = [[100.0 + k, 200.0, 300.0], [10.0, 20.0, 30.0 + k]]
        pts[1, 3] = -1.0 if k == 2 else 0.5  # not seen in frame 2
        frames.append((pts, np.zeros((0, 0), np.float32)))
    writer.add_frames(frames)
    writer.set_point_labels(["S1:M1", "S1:M2"])
    with open(tmp_path / "t.c3d", "wb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the package warns that there is no analog data
        writer.write(handle)
    m = read_c3d(tmp_path / "t.c3d")
    assert m.names == ["M1", "M2"] and m.subject == "S1" and m.rate_hz == 100.0
    np.testing.assert_allclose(m["M1"][:, 0], 0.1 + 0.001 * np.arange(5), atol=1e-6)
    assert np.isnan(m["M2"][2]).all() and not np.isnan(m["M2"][3]).any()
    (tmp_path / "junk.c3d").write_bytes(b"not a c3d file at all" * 40)
    with pytest.raises(MocapError, match="junk.c3d: not a readable C3D file"):
        read_c3d(tmp_path / "junk.c3d")


# --- segments --------------------------------------------------------------------------------------


def test_kabsch_recovers_a_motion_and_rejects_an_outlier_marker():
    rng = np.random.default_rng(1)
    local = rng.normal(scale=0.05, size=(4, 3))
    local -= local.mean(0)
    R = rotvec_to_matrix(rng.normal(size=(20, 3)))
    p = rng.normal(size=(20, 3))
    world = np.einsum("tij,kj->tki", R, local) + p[:, None]
    world[5, 1] = np.nan  # three markers left: still a pose
    world[7, 2] += [0.04, 0.0, 0.0]  # a swapped / ghost marker: 4 cm off
    markers = MarkerData(["a", "b", "c", "d"], world, 100.0, np.arange(20.0), "synthetic")
    fit = fit_cluster(markers, ["a", "b", "c", "d"], local)
    np.testing.assert_allclose(fit.R, R, atol=1e-9)
    np.testing.assert_allclose(fit.p, p, atol=1e-9)
    assert fit.rejected == {"c": 1} and not fit.used[7, 2] and fit.used[7].sum() == 3
    R2, p2, rms = kabsch(local[:2], world[:, :2])  # two markers: no pose
    assert np.isnan(R2).all() and np.isnan(rms).all()


def _segments(rng, n, joint_a, joint_b, hinge=None, local=None):
    """Two clusters moving about a shared ball joint (or a hinge about ``hinge`` in a's frame);
    ``local``: the clusters' marker layout (default: a random one)."""
    if local is None:
        local = rng.normal(scale=0.04, size=(4, 3))
        local -= local.mean(0)
    Ra = rotvec_to_matrix(rng.normal(scale=0.4, size=(n, 3)))
    pa = rng.normal(scale=0.05, size=(n, 3))
    if hinge is None:
        rel = rotvec_to_matrix(rng.normal(scale=0.6, size=(n, 3)))
    else:
        rel = rotvec_to_matrix(np.outer(rng.uniform(0, 2.0, n), hinge))
    Rb = Ra @ rel
    centre = np.einsum("tij,j->ti", Ra, joint_a) + pa
    pb = centre - np.einsum("tij,j->ti", Rb, joint_b)

    def make(R, p):
        return MarkerData(
            list("abcd"), np.einsum("tij,kj->tki", R, local) + p[:, None], 100.0, np.arange(n), "s"
        )

    a, b = make(Ra, pa), make(Rb, pb)
    return fit_cluster(a, list("abcd"), local), fit_cluster(b, list("abcd"), local), centre


def test_score_finds_the_shared_centre_and_sara_the_hinge():
    rng = np.random.default_rng(2)
    ja, jb = np.array([0.02, -0.15, 0.01]), np.array([0.0, 0.12, 0.03])
    fa, fb, centre = _segments(rng, 200, ja, jb)
    jc = joint_centre(fa, fb)
    np.testing.assert_allclose(jc.local_a, ja, atol=1e-9)
    np.testing.assert_allclose(jc.local_b, jb, atol=1e-9)
    np.testing.assert_allclose(jc.world(fa, fb), centre, atol=1e-9)
    assert jc.rms_m < 1e-9
    axis = np.array([0.3, 0.9, 0.2]) / np.linalg.norm([0.3, 0.9, 0.2])
    fa, fb, _ = _segments(rng, 200, ja, jb, hinge=axis)
    h = hinge_axis(fa, fb)
    assert abs(abs(h.direction_a @ axis) - 1) < 1e-9 and h.rms_m < 1e-9
    off = np.cross(h.point_a - ja, axis)  # the point lies on the axis through the centre
    assert np.linalg.norm(off) < 1e-8
    fa, fb, _ = _segments(rng, 200, ja, jb, hinge=axis * 0.05)  # 6 deg of motion: not enough
    with pytest.raises(MocapError, match="turns by .* deg only"):
        joint_centre(fa, fb)


def test_trials_pooled_locate_a_centre_that_no_single_trial_determines():
    """Each trial turns the joint about one axis only (a hinge: its centre is anywhere on that
    axis); two trials about different axes, pooled, locate it exactly (issue 35, part 4)."""
    rng = np.random.default_rng(4)
    ja, jb = np.array([0.02, -0.15, 0.01]), np.array([0.0, 0.12, 0.03])
    local = rng.normal(scale=0.04, size=(4, 3))
    local -= local.mean(0)
    first = _segments(rng, 150, ja, jb, hinge=np.array([1.0, 0.0, 0.0]), local=local)
    second = _segments(rng, 150, ja, jb, hinge=np.array([0.0, 0.6, 0.8]), local=local)
    alone = joint_centre(first[0], first[1])
    pooled = joint_centre(first[0], first[1], more=[second[:2]])
    assert alone.condition > 1e6 and np.linalg.norm(alone.local_a - ja) > 1e-3  # not determined
    assert pooled.condition < 100 and pooled.frames == 300
    np.testing.assert_allclose(pooled.local_a, ja, atol=1e-9)
    np.testing.assert_allclose(pooled.local_b, jb, atol=1e-9)


def test_import_pools_the_subjects_trials_for_the_joint_centres():
    """The drinking and combing excerpts of one subject: alone, their shoulder centres put the upper
    arm at 27.98 and 26.86 cm; pooled, both trials give 28.50 and 28.46 cm, with a better
    conditioned fit (19.6 against 51.8 and 32.4), and the report keeps the single trial's fit."""
    alone = [import_trial(t, STATIC, "R") for t in (RIGHT, COMBING)]
    pooled = [
        import_trial(RIGHT, STATIC, "R", functional=[COMBING]),
        import_trial(COMBING, STATIC, "R", functional=[RIGHT]),
    ]
    ua = lambda t: t.report["upper_arm_length_m"]  # noqa: E731
    assert abs(ua(alone[0]) - ua(alone[1])) > 0.008
    assert abs(ua(pooled[0]) - ua(pooled[1])) < 0.001
    for one, both in zip(alone, pooled, strict=True):
        assert both.report["glenohumeral_condition"] < 0.7 * one.report["glenohumeral_condition"]
        single = both.report["single_trial"]
        assert single["upper_arm_length_m"] == pytest.approx(ua(one), abs=1e-9)
        assert single["glenohumeral_condition"] == pytest.approx(one.report["glenohumeral_condition"])
        assert single["shoulder_centre_shift_mm"] > 20.0
        assert len(both.report["functional_trials"]) == 2
    with pytest.raises(MocapError, match="nope.csv"):
        import_trial(RIGHT, STATIC, "R", functional=[DATA / "nope.csv"])


def test_import_mocap_warns_of_a_poorly_determined_centre_and_pools_on_request(tmp_path, capsys, monkeypatch):
    import sensors.mocap.segments as segments

    args = ["import-mocap", str(RIGHT), "--static", str(STATIC), "--side", "R", "--out", str(tmp_path / "s")]
    assert main(args) == 0
    out = capsys.readouterr()
    assert "(condition 52)" in out.out and "poorly determined" not in out.err  # under the threshold (60)
    monkeypatch.setattr(segments, "POORLY_DETERMINED_CONDITION", 40.0)
    assert main(args + ["--overwrite"]) == 0
    err = capsys.readouterr().err
    assert "the shoulder's centre is poorly determined by this trial alone (condition 52 > 40)" in err
    assert "--functional" in err and len(err.strip().splitlines()) == 1
    assert main(args + ["--overwrite", "--functional", str(COMBING)]) == 0
    out = capsys.readouterr()
    assert "2 trials pooled" in out.out and "this trial alone: upper arm 28.0 cm, condition 52" in out.out
    assert "poorly determined" not in out.err
    report = json.loads((tmp_path / "s" / "mocap.json").read_text())
    assert report["upper_arm_length_m"] == pytest.approx(0.2850, abs=5e-4)


@pytest.mark.parametrize("side", ["R", "L"])
def test_carried_landmarks_reproduce_the_static_markers(side):
    static = read_vicon_csv(STATIC)
    clusters, landmarks = UE_ADL_MAP.names(side)
    for lm, name in landmarks.items():
        names = clusters[LANDMARKS[lm]]
        fit = fit_cluster(static, names, cluster_reference(static, names))
        local = landmarks_in_cluster(static, fit, [name])[name]
        err = np.linalg.norm(fit.to_world(local) - static[name], axis=-1)
        assert np.median(err) < 1e-3, (name, np.median(err))  # under 1 mm


# --- the imported trial ----------------------------------------------------------------------------


def test_truth_in_the_shoulder_frame(right):
    ok = right.valid
    assert ok.all() and len(ok) == 300
    np.testing.assert_allclose(right.shoulder[0], 0.0, atol=1e-12)  # origin: initial glenohumeral centre
    A = np.array(right.report["lab_to_shoulder_axes"])
    np.testing.assert_allclose(A @ A.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(A) > 0 and A[2, 2] == 1.0  # z up, a proper rotation for a right arm
    m = read_vicon_csv(RIGHT)
    centroid = lambda side: np.nanmean(m.take([f"{side}SHO{i}" for i in range(1, 5)]), 1)[:10].mean(0)  # noqa: E731
    d = (centroid("L") - centroid("R")) @ A.T
    assert d[1] > 0.25 and abs(d[0]) < 1e-9  # y: towards the other shoulder (first 10 frames)
    # Seated drinking: elbow below the shoulder, the hand in front.
    assert right.elbow[0, 2] < -0.2 and right.wrist[:, 0].mean() > 0.1
    report = right.report
    assert 0.25 < report["upper_arm_length_m"] < 0.32 and 0.22 < report["forearm_length_m"] < 0.28
    assert report["glenohumeral_residual_mm"] < 10.0
    fl = np.linalg.norm(right.wrist - right.elbow, axis=-1)
    assert fl.std() < 0.006  # the forearm's length holds to a few mm (4.9 mm here: skin motion)
    assert report["rejected_markers"] == {}


COMBING = DATA / "ADL001CR1_excerpt.csv"


def test_the_functional_elbow_centre_holds_the_forearm_length_where_the_cluster_slides(tmp_path, capsys):
    """Hair combing, deep flexion: the upper-arm cluster slides, so the epicondyles' midpoint it
    carries moves against the forearm by cm and |elbow - wrist| swings (9.9 mm std); the point of
    the functional flexion axis nearest that midpoint is held by both segments (3.1 mm)."""
    epi = import_trial(COMBING, STATIC, "R")
    fun = import_trial(COMBING, STATIC, "R", elbow_centre="functional")
    std = lambda tr: 1000 * np.linalg.norm(tr.wrist - tr.elbow, axis=-1).std()  # noqa: E731
    assert std(epi) > 8.0 and std(fun) < 3.5
    assert fun.report["upper_arm_length_std_mm"] < 3.0  # the upper arm's length holds too
    assert fun.report["elbow_centre"] == "functional" and epi.report["elbow_centre"] == "epicondyles"
    by = fun.report["forearm_length_std_mm_by_elbow_centre"]
    assert by == epi.report["forearm_length_std_mm_by_elbow_centre"]
    assert abs(by["functional"] - std(fun)) < 1e-9 and abs(by["epicondyles"] - std(epi)) < 1e-9
    # Only the elbow moves, by 1-4 cm, onto the axis as both clusters see it.
    np.testing.assert_array_equal(fun.wrist, epi.wrist)
    np.testing.assert_array_equal(fun.shoulder, epi.shoulder)
    shift = np.linalg.norm(fun.elbow - epi.elbow, axis=-1)
    assert 0.01 < np.median(shift) < 0.04
    assert abs(1000 * np.median(shift) - fun.report["elbow_centre_shift_mm"]) < 1e-9
    ax = fun.elbow_axis
    local = fun.fits["upper_arm"].to_local(fun.elbow)  # the elbow, in the upper-arm frame, is on the axis
    off = np.cross(local - ax.point_a, ax.direction_a)
    assert np.median(np.linalg.norm(off, axis=-1)) < 1.5 * ax.rms_m
    np.testing.assert_allclose(np.cross(fun.elbow_local - ax.point_a, ax.direction_a), 0.0, atol=1e-12)
    # The virtual IMU's x axis follows the chosen centre.
    from sensors.mocap.virtual import sensor_axes

    M = sensor_axes(fun, "functional")
    x = fun.elbow_local - fun.glenohumeral.local_b
    np.testing.assert_allclose(M[:, 0], x / np.linalg.norm(x), atol=1e-12)
    # The command: --elbow-centre writes that truth and says so; a wrong name is refused.
    out = tmp_path / "s"
    argv = ["import-mocap", str(COMBING), "--static", str(STATIC), "--side", "R", "--out", str(out)]
    assert main(argv + ["--elbow-centre", "functional"]) == 0
    assert "elbow at the functional" in capsys.readouterr().out
    truth = read_table(out / "truth.csv", TRUTH_SCHEMA)
    np.testing.assert_allclose(truth.stack("elbow_x", "elbow_y", "elbow_z"), fun.elbow, atol=1e-6)
    assert json.loads((out / "mocap.json").read_text())["elbow_centre"] == "functional"
    with pytest.raises(MocapError, match="elbow centre 'bone': expected one of epicondyles, functional"):
        import_trial(COMBING, STATIC, "R", elbow_centre="bone")


def test_left_arm_is_mirrored_into_the_right_arm_convention(right, left):
    """A left arm recorded in a mirrored lab is the right arm: importing it as L gives the right
    arm's truth exactly; and the real left trial looks like a right arm (elbow lateral, -y)."""
    m = read_vicon_csv(RIGHT)
    swap = {"R": "L", "L": "R"}
    names = [swap[n[0]] + n[1:] for n in m.names]
    mirrored = MarkerData(names, m.xyz * [1.0, -1.0, 1.0], m.rate_hz, m.frame, "mirrored")
    static = read_vicon_csv(STATIC)
    static_m = MarkerData(
        [swap[n[0]] + n[1:] for n in static.names], static.xyz * [1.0, -1.0, 1.0], 100.0, static.frame, "s"
    )
    as_left = import_trial(mirrored, static_m, "L")
    assert as_left.report["mirrored"] and np.linalg.det(as_left.report["lab_to_shoulder_axes"]) < 0
    for joint in ("shoulder", "elbow", "wrist"):
        np.testing.assert_allclose(getattr(as_left, joint), getattr(right, joint), atol=1e-9)
    assert left.report["mirrored"] and left.elbow[:, 1].mean() < 0 and left.wrist[:, 0].mean() > 0.1
    assert abs(left.report["upper_arm_length_m"] - right.report["upper_arm_length_m"]) < 0.01


def test_marker_map_file(tmp_path):
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"clusters": {"upper_arm": ["{S}UAR1", "{S}UAR2", "{S}UAR3"]}}))
    mm = MarkerMap.from_json(path)
    clusters, landmarks = mm.names("L")
    assert clusters["upper_arm"] == ("LUAR1", "LUAR2", "LUAR3") and landmarks["radial_styloid"] == "LSPR"
    assert import_trial(RIGHT, STATIC, "R", mm).valid.all()  # three upper-arm markers are enough
    path.write_text(json.dumps({"clusters": {"thigh": ["A", "B", "C"]}}))
    with pytest.raises(MocapError, match=r"map.json: field 'clusters.thigh': unknown cluster"):
        MarkerMap.from_json(path)
    path.write_text(json.dumps({"clusters": {"forearm": ["RLAR1", "NOPE", "RLAR3"]}}))
    with pytest.raises(MocapError, match=r"ADL001DR1_excerpt.csv: marker\(s\) NOPE not in the file"):
        import_trial(RIGHT, STATIC, "R", MarkerMap.from_json(path))


# --- virtual sensors --------------------------------------------------------------------------------


@pytest.mark.slow
def test_virtual_sensors_agree_with_the_motion(right):
    quiet = VirtualSensors(
        imu_noise_deg=0.0,
        heading_drift_deg_per_s=0.0,
        heading_random_walk_deg=0.0,
        gyro_noise_rad_s=0.0,
        acc_noise_m_s2=0.0,
        pixel_noise_px=0.0,
        magnetometer=True,
        mag_noise=0.0,
    )
    session, floors = virtual_session(right, quiet)
    from sensors.rotations import euler_to_matrix

    imu = session.imu
    R = euler_to_matrix(np.radians(imu.stack("roll", "pitch", "yaw")))
    truth = session.truth
    # The IMU's x axis runs from the glenohumeral centre to the elbow (to skin motion).
    ua = truth.stack("elbow_x", "elbow_y", "elbow_z") - truth.stack("shoulder_x", "shoulder_y", "shoulder_z")
    cosang = np.sum(R[:, :, 0] * ua, -1) / np.linalg.norm(ua, axis=-1)
    assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).mean() < 3.0
    # Gyro = derivative of the orientation: integrate it and land on the orientation.
    dt = np.diff(imu["t"])
    gyr = imu.stack("gyr_x", "gyr_y", "gyr_z")
    Rk = R[0]
    for k in range(len(dt)):
        Rk = Rk @ rotvec_to_matrix(0.5 * (gyr[k] + gyr[k + 1]) * dt[k])
    drift = np.degrees(np.arccos(np.clip((np.trace(R[-1].T @ Rk) - 1) / 2, -1, 1)))
    assert drift < 2.0, drift
    # Accelerometer: gravity dominates (the arm moves slowly), seen along the sensor's axes.
    acc = imu.stack("acc_x", "acc_y", "acc_z")
    g_M = np.einsum("tji,j->ti", R, [0.0, 0.0, 9.81])
    assert np.abs(acc - g_M).mean() < 0.6 and abs(np.linalg.norm(acc, axis=-1).mean() - 9.81) < 0.3
    # Magnetometer: a unit field of 60 deg dip with north along S's +y, seen along the sensor's axes;
    # the other signals are those of a virtual IMU without one.
    mag = imu.stack("mag_x", "mag_y", "mag_z")
    field = np.array([0.0, np.cos(np.radians(60.0)), -np.sin(np.radians(60.0))])
    np.testing.assert_allclose(mag, np.einsum("tji,j->ti", R, field), atol=1e-6)
    plain, _ = virtual_session(right, dataclasses.replace(quiet, magnetometer=False, imu_noise_deg=1.0))
    noisy, _ = virtual_session(right, dataclasses.replace(quiet, imu_noise_deg=1.0))
    assert "mag_x" not in plain.imu
    np.testing.assert_array_equal(plain.imu["roll"], noisy.imu["roll"])
    # Camera: the true wrist, projected by the session's own camera.
    from models.camera import project

    cam = session.camera
    ok = ~np.isnan(cam["u"])
    assert ok.mean() > 0.9
    w = np.stack([np.interp(cam["t"], truth["t"], truth[f"wrist_{a}"]) for a in "xyz"], -1)
    px = np.asarray(project(session.camera_model, w))
    np.testing.assert_allclose(cam.stack("u", "v")[ok], px[ok], atol=1e-6)
    # Floors: the model's arc misses the real wrist by cm; the fitted plane less than the anatomical one.
    assert 0 < floors["arc_distance_fitted_mean_cm"] < floors["arc_distance_epicondyles_mean_cm"] < 10


def test_virtual_session_seeded_and_taped(right):
    a, _ = virtual_session(right, VirtualSensors(seed=3, taped_lengths_cm=1.5))
    b, _ = virtual_session(right, VirtualSensors(seed=3, taped_lengths_cm=1.5))
    np.testing.assert_array_equal(a.imu["roll"], b.imu["roll"])
    measured = right.report["forearm_length_m"]
    assert 0 < abs(a.meta["subject"]["forearm_length"] - measured) <= 0.015
    # Resampled to 50 Hz: every other frame's orientation; camera gaps of a quarter of the frames.
    c, _ = virtual_session(right, VirtualSensors(seed=3, imu_rate_hz=50.0, gap_fraction=0.25))
    assert c.meta["imu"]["rate_hz"] == 50.0 and len(c.imu) == (len(a.imu) + 1) // 2
    np.testing.assert_allclose(np.diff(c.imu["t"]), 0.02, atol=1e-9)
    lost = np.isnan(c.camera["u"]).mean() - np.isnan(a.camera["u"]).mean()
    assert 0.2 < lost < 0.45 and c.meta["virtual_sensors"]["gap_frames"]
    with pytest.raises(MocapError, match="flexion axis 'elbowish'"):
        virtual_session(right, VirtualSensors(flexion_axis="elbowish"))


# --- evaluate ---------------------------------------------------------------------------------------


def _estimate_from(truth: Table, rotvec, shift, lag, noise, rng) -> Table:
    """An estimate in another frame and on another clock: truth(t + lag) = R est(t) + p."""
    R = rotvec_to_matrix(np.asarray(rotvec))
    t = np.arange(truth["t"][0] + 0.5, truth["t"][-1] - 0.5, 1 / 30)
    cols = {"t": t}
    for joint in ("elbow", "wrist", "shoulder"):
        X = np.stack([np.interp(t + lag, truth["t"], truth[f"{joint}_{a}"]) for a in "xyz"], -1)
        X = (X - shift) @ R + rng.normal(scale=noise, size=X.shape)  # R^T (X - p)
        cols.update({f"{joint}_{a}": X[:, i] for i, a in enumerate("xyz")})
    return Table(cols)


def test_evaluate_recovers_a_rigid_motion_and_a_clock_offset(right):
    truth = right.truth_table()
    rng = np.random.default_rng(4)
    est = _estimate_from(truth, [0.05, -0.1, 0.2], np.array([0.3, -0.1, 0.05]), 0.23, 0.002, rng)
    plain = evaluate(est, truth, "none")
    rigid = evaluate(est, truth, "rigid+lag")
    assert plain["wrist"]["mean_cm"] > 10
    assert abs(rigid["alignment"]["lag_s"] - 0.23) < 0.01
    assert abs(rigid["alignment"]["rotation_deg"] - math.degrees(np.linalg.norm([0.05, -0.1, 0.2]))) < 0.3
    assert rigid["wrist"]["mean_cm"] < 0.5 and rigid["elbow"]["mean_cm"] < 0.5  # the 2 mm noise
    assert rigid["elbow_flexion"]["mean_abs_deg"] < 2.0
    same = _estimate_from(truth, [0, 0, 0], np.zeros(3), 0.0, 0.0, rng)
    same.data["elbow_flexion"] = (
        np.interp(same["t"], truth["t"], np.asarray(truth.extra["elbow_flexion_deg"], float)) + 3.0
    )
    out = evaluate(same, truth, "none")
    assert out["wrist"]["mean_cm"] < 1e-6
    assert abs(out["elbow_flexion"]["bias_deg"] - 3.0) < 1e-2  # what a clinician reads: 3 deg too much


# --- command line -----------------------------------------------------------------------------------


def test_import_mocap_and_evaluate_commands(tmp_path, capsys):
    out = tmp_path / "s"
    args = ["import-mocap", str(LEFT), "--static", str(STATIC), "--side", "L", "--out", str(out)]
    assert main(args + ["--virtual-sensors", "--seed", "1"]) == 0
    session = read_session(out)
    assert session.meta["mocap"]["mirrored"] is True and "floors" in session.meta["mocap"]
    assert {"shoulder_x", "shoulder_y", "shoulder_z"} <= set(session.truth.data)
    before = (out / "truth.csv").read_bytes()
    capsys.readouterr()
    assert main(args + ["--virtual-sensors"]) == 2  # nothing is replaced without --overwrite
    err = capsys.readouterr().err.strip()
    assert "truth.csv: exists; pass --overwrite" in err and len(err.splitlines()) == 1
    assert (out / "truth.csv").read_bytes() == before
    # An estimate scored by the command (the truth itself, shifted by 1 cm in x).
    truth = read_table(out / "truth.csv", EST_SCHEMA)
    truth.data["elbow_x"] = truth["elbow_x"] + 0.01
    truth.data["wrist_x"] = truth["wrist_x"] + 0.01
    from sensors.session import write_table

    write_table(
        tmp_path / "est.csv",
        Table({k: truth[k] for k in ("t", *[f"{j}_{a}" for j in ("elbow", "wrist") for a in "xyz"])}),
    )
    assert (
        main(
            ["evaluate", str(tmp_path / "est.csv"), str(out / "truth.csv"), "--out", str(tmp_path / "e.json")]
        )
        == 0
    )
    e = json.loads((tmp_path / "e.json").read_text())
    assert abs(e["wrist"]["mean_cm"] - 1.0) < 1e-6 and abs(e["elbow"]["mean_cm"] - 1.0) < 1e-6
    (tmp_path / "bad.csv").write_text("t,elbow_x\n0,1\n")
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "bad.csv"), str(out / "truth.csv")]) == 2
    assert "bad.csv:1: missing column(s) elbow_y" in capsys.readouterr().err
    assert (
        main(
            [
                "import-mocap",
                str(tmp_path / "none.csv"),
                "--static",
                str(STATIC),
                "--side",
                "R",
                "--out",
                str(tmp_path / "x"),
            ]
        )
        == 2
    )
    assert "none.csv: file not found" in capsys.readouterr().err


def test_import_truth_into_a_recorded_session(tmp_path):
    """A lab's own recording (IMU and camera) gets the truth and says so in its session.json."""
    session, _ = virtual_session(import_trial(RIGHT, STATIC, "R"))
    session.truth = None
    session.meta.pop("mocap")
    from sensors.session import write_session

    write_session(session, tmp_path)
    imu_before = (tmp_path / "imu.csv").read_bytes()
    _, report, written = import_to_session(RIGHT, STATIC, "R", tmp_path)
    again = read_session(tmp_path)
    assert again.meta["mocap"]["side"] == "R" and again.truth is not None
    assert (tmp_path / "imu.csv").read_bytes() == imu_before
    assert sorted(p.name for p in written) == ["mocap.json", "session.json", "truth.csv"]


@pytest.mark.slow
def test_forearm_deviation_lets_the_filter_follow_a_real_forearm(right):
    """Real drinking motion, virtual sensors: the forearm leaves the sensor's flexion plane by
    centimetres. The 4-DOF ekf fits that plane to both sensors and loses to the paper's rule, its
    gate refusing a third of the frames; with the forearm's deviation in the state it follows the
    camera, gates nothing, and is no worse than the rule (measured: 6.3 -> 1.8 cm, geometric 2.0)."""
    from estimator import get_mode, replay
    from estimator.modes.filters import IDEAL_ARM

    session, _ = virtual_session(right, VirtualSensors(seed=0))
    geo = replay(session, "geometric").metrics
    plain = replay(session, get_mode("ekf", **IDEAL_ARM)).metrics  # the settings before real arms
    dev = replay(session, get_mode("ekf", **{**IDEAL_ARM, "forearm_deviation": True})).metrics
    assert plain["wrist"]["mean_cm"] > 1.5 * geo["wrist"]["mean_cm"]
    assert plain["camera_rejected"] > 0.2 * plain["frames"]
    assert dev["wrist"]["mean_cm"] <= 1.0 * geo["wrist"]["mean_cm"]
    assert dev["wrist"]["mean_cm"] < 0.5 * plain["wrist"]["mean_cm"]
    assert dev["elbow"]["mean_cm"] < 0.5 * plain["elbow"]["mean_cm"]
    assert dev["camera_rejected"] <= 0.05 * dev["frames"]
    assert 0.5 <= dev["camera_mean_nis"] / 2 <= 2.0  # per degree of freedom


def test_datasets_says_what_to_fetch_and_checks_a_folder(tmp_path, capsys):
    """`armtrack datasets`: each public data set's source, licence, layout and split, fetching
    nothing; on a folder, which subjects are there and which of them are for reporting."""
    import shutil

    from estimator.app.cli import main

    assert main(["datasets"]) == 0
    out = capsys.readouterr().out
    assert "MiaH-kin/UE_ADLdatabase" in out and "dlaidig/broad" in out and "CC-BY-4.0" in out
    assert "report on: ADL004, ADL005" in out and "report on: 05, 12, 15, 27, 31, 35" in out
    for subject in ("ADL001", "ADL004"):
        (tmp_path / "ue" / subject).mkdir(parents=True)
        shutil.copy(STATIC, tmp_path / "ue" / subject / f"{subject}_static.csv")
    shutil.copy(RIGHT, tmp_path / "ue" / "ADL001" / "ADL001DR1.csv")
    assert main(["datasets", str(tmp_path / "ue")]) == 0
    out = capsys.readouterr().out
    assert "ue-adl: 1 trial file(s)" in out and "choose settings on: ADL001\n" in out
    assert "report on (validation): ADL004" in out and "missing: ADL004/: no task trial" in out
    from sensors.datasets import mocap_trials  # what the validation scripts iterate over

    (found,) = mocap_trials(tmp_path / "ue")  # the static trials are not task trials
    assert (found.subject, found.task, found.side, found.path.name) == ("ADL001", "D", "R", "ADL001DR1.csv")
    assert found.static == tmp_path / "ue" / "ADL001" / "ADL001_static.csv"
    assert main(["datasets", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "neither data set's layout" in err and len(err.strip().splitlines()) == 1
