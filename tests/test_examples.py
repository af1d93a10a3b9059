import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.paths import EXAMPLES, ROOT


def _run_example(name: str, tmp_path: Path, out: str) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), str(tmp_path / out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    return proc


@pytest.mark.slow
def test_quickstart_runs_and_reports_paper_level_errors(tmp_path):
    proc = _run_example("quickstart.py", tmp_path, "s")
    m = re.search(r"geometric: elbow ([\d.]+) cm, wrist ([\d.]+) cm", proc.stdout)
    assert m, proc.stdout
    assert float(m.group(1)) <= 2.0 and float(m.group(2)) <= 6.0
    assert (tmp_path / "s" / "camera.csv").exists()


@pytest.mark.slow
def test_live_example_replays_to_the_same_estimates(tmp_path):
    proc = _run_example("live_emulated.py", tmp_path, "out")
    m = re.search(r"largest wrist difference ([\d.e+-]+) m", proc.stdout)
    assert m and float(m.group(1)) < 1e-4, proc.stdout  # float32 here: the CLI's default precision
    assert re.search(r"live: 150 estimates from 500 IMU samples and 150 frames", proc.stdout), proc.stdout


@pytest.mark.slow
def test_the_elbow_marker_example_is_a_sensor_in_one_file_used_by_every_filter_mode(tmp_path):
    """examples/elbow_marker.py: a user's sensor (a marker on the elbow, its model, its columns and
    their synthesis) in one file; on a simulated abduction every filter mode and the batch solver
    fuse it, and each is closer at the elbow with it (measured: ekf 0.369 -> 0.360 cm, rts 0.293 ->
    0.266, batch 0.285 -> 0.260) and no worse at the wrist; replay_many gives replay's estimates."""
    proc = _run_example("elbow_marker.py", tmp_path, "out")
    rows = re.findall(
        r"(\w+): elbow ([\d.]+) cm, wrist ([\d.]+) cm with the elbow marker; "
        r"without: elbow ([\d.]+) cm, wrist ([\d.]+) cm",
        proc.stdout,
    )
    assert {r[0] for r in rows} == {"ekf", "ukf", "rts", "batch"}, proc.stdout
    for name, elbow, wrist, elbow_without, wrist_without in rows:
        assert float(elbow) < float(elbow_without), (name, proc.stdout)
        assert float(wrist) <= float(wrist_without) + 0.002, (name, proc.stdout)
        if name in ("rts", "batch"):  # the smoothers gain most (measured: 9 %)
            assert float(elbow) < 0.95 * float(elbow_without), (name, proc.stdout)
    m = re.search(r"largest wrist difference from replay ([\d.e+-]+) m", proc.stdout)
    assert m and float(m.group(1)) < 1e-5, proc.stdout
    header = (tmp_path / "out" / "camera.csv").read_text().splitlines()[0]
    assert header.split(",")[-2:] == ["elbow_u", "elbow_v"]


@pytest.mark.slow
def test_mocap_validation_example_scores_a_real_trial(tmp_path):
    """examples/mocap_validation.py on a UE_ADL-style folder holding the committed excerpt."""
    import shutil

    data = ROOT / "tests" / "data" / "ue-adl"
    (tmp_path / "root" / "ADL001").mkdir(parents=True)
    shutil.copy(data / "ADL001_static.csv", tmp_path / "root" / "ADL001" / "ADL001_static.csv")
    shutil.copy(data / "ADL001DR1_excerpt.csv", tmp_path / "root" / "ADL001" / "ADL001DR1.csv")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "mocap_validation.py"), "root", "--out", "out"]
        + ["--modes", "geometric", "--video", "--page", "page.md"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    m = re.search(r"drink\s+1\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)/([\d.]+)\s+([\d.]+)/([\d.]+)", proc.stdout)
    assert m, proc.stdout
    shoulder, arc, elbow, _, wrist, _ = (float(x) for x in m.groups())
    assert 0.3 < shoulder < 3.0 and 1.0 < arc < 15.0  # the real arm is not the 4-DOF model
    assert elbow < 5.0 and wrist < 8.0  # geometric on 3 s of real drinking motion
    assert (tmp_path / "out" / "ADL001DR1" / "truth.csv").exists()
    # --video: the trial rendered, tracked and fused from the tracked pixels, beside the virtual ones
    page = (tmp_path / "page.md").read_text()
    assert "ADL001 (tuning)" in page and "python examples/mocap_validation.py root" in page
    row = next(line for line in page.splitlines() if line.startswith("| drink | 1 |"))
    within, tracked, virtual, ratio = re.search(
        r"\| ([\d.]+) % \|.*\| ([\d.]+) / ([\d.]+); ([\d.]+)x", row
    ).groups()
    assert float(within) >= 95.0 and float(ratio) == pytest.approx(float(tracked) / float(virtual), abs=0.01)
    assert float(ratio) < 1.25  # geometric from the tracked band within 1.25x of the virtual pixels


def test_the_minimal_hand_written_session_reads_and_fuses():
    """examples/sessions/minimal: the smallest valid session; the elbow flexes at 45 deg/s."""
    import numpy as np

    from estimator import replay
    from sensors.session import read_session

    session = read_session(ROOT / "examples" / "sessions" / "minimal")
    rep = replay(session, "geometric")
    t = np.asarray(rep.result.t)
    flexion = np.degrees(np.asarray(rep.result.flexion))
    assert np.isnan(flexion[np.isclose(t, 0.75)]).all()  # the frame where the band was lost
    late = (t > 0.5) & ~np.isnan(flexion)
    np.testing.assert_allclose(flexion[late], 45.0 * t[late], atol=1.0)


def test_the_own_recording_steps_walk_through_on_the_minimal_example(tmp_path, capsys):
    """docs/tutorials/own-recording.md's five steps on examples/sessions/minimal: `new-session`;
    the IMU's and the camera's tables (copied from the example: what `import-xbus` and `track`
    write); the example's pose, written as `calibrate-pose` writes it (which also retires the
    placeholder's `"pose": "uncalibrated"`); `check`; `replay --plot`; then `report`."""
    import json
    import shutil

    import numpy as np

    from estimator.app.cli import main
    from sensors.calibration import update_session_camera
    from tests.figures import assert_figure

    example, mine = ROOT / "examples" / "sessions" / "minimal", tmp_path / "mine"
    given = json.loads((example / "session.json").read_text())
    assert main(["new-session", str(mine), "--upper-arm", "0.30", "--forearm", "0.26"]) == 0  # 1.
    assert json.loads((mine / "session.json").read_text())["camera"]["pose"] == "uncalibrated"
    for name in ("imu.csv", "camera.csv"):  # 2. and 3.
        shutil.copy(example / name, mine / name)
    capsys.readouterr()
    assert main(["check", str(mine), "--strict"]) == 2  # the placeholder pose is worth a warning
    assert "'camera.pose' is 'uncalibrated'" in capsys.readouterr().err
    pose = {k: given["camera"][k] for k in ("K", "dist", "R", "t")}
    update_session_camera(mine, pose, {"method": "by hand"})  # 4.
    assert "pose" not in json.loads((mine / "session.json").read_text())["camera"]
    assert main(["check", str(mine), "--strict"]) == 0  # 5.
    assert main(["replay", str(mine), "--mode", "geometric", "--plot", str(mine / "geometric.png")]) == 0
    assert_figure(mine / "geometric.png", min_size=(600, 400), colours=1)
    rows = np.genfromtxt(mine / "est_geometric.csv", delimiter=",", names=True)
    late = (rows["t"] > 0.5) & np.isfinite(rows["elbow_flexion"])
    np.testing.assert_allclose(rows["elbow_flexion"][late], 45.0 * rows["t"][late], atol=1.0)  # the example's
    assert main(["report", str(mine), "--mode", "geometric", "--static"]) == 0
    page = (mine / "report.html").read_text()
    assert "uncalibrated" not in page and "<html" in page.lower()


def test_the_real_arm_tuning_solves_the_model_error_that_makes_the_nees_one():
    """examples/tune_real_arms.py's arithmetic: errors drawn with a covariance 3 mm per axis wider
    than the filter states have a NEES/dof above 2, and the model error it solves for (3 mm)
    restores 1, within the sampling's spread; with the elbow 1 cm per axis off beyond its stated
    uncertainty and that carried along the camera's ray to the wrist, it finds the 1 cm and the
    wrist's own 3 mm."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("tune_real_arms", EXAMPLES / "tune_real_arms.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    rng = np.random.default_rng(0)
    rows = []
    for _ in range(5):
        stated = np.diag([1e-6, 4e-6, 9e-6])  # m², what the filter says
        true = stated + 0.003**2 * np.eye(3)
        err = rng.multivariate_normal(np.zeros(3), true, size=4000)
        rows.append({"error": err, "cov": np.broadcast_to(stated, (4000, 3, 3))})
    assert tool.nees_per_dof(rows[0]) > 2.0  # overconfident
    assert abs(tool.nees_per_dof(rows[0], 0.003) - 1.0) < 0.05
    assert abs(tool.model_error_for(rows) - 0.3) < 0.03  # cm
    # the elbow's excess error (1 cm per axis) is the arm's model error; carried along the camera's
    # ray to the wrist, it leaves the wrist's own (3 mm) to solve for
    from models.geometry import ray_point_covariance

    wrist, elbow, centre = (
        np.array([0.3, 0.0, -0.3]),
        np.array([0.05, 0.05, -0.28]),
        np.array([2.0, 0.3, 0.0]),
    )
    along = np.asarray(ray_point_covariance(wrist, elbow, centre, 0.01**2, 0.003**2))
    for row in rows:
        row["elbow_error"] = rng.multivariate_normal(np.zeros(3), stated + 0.01**2 * np.eye(3), size=4000)
        row["elbow_cov"] = row["cov"]
        row["error"] = rng.multivariate_normal(np.zeros(3), stated + along, size=4000)
        row["wrist_at"], row["elbow_at"], row["centre"] = (
            np.tile(wrist, (4000, 1)),
            np.tile(elbow, (4000, 1)),
            centre,
        )
    assert abs(tool.elbow_model_error_for(rows) - 1.0) < 0.05  # cm
    assert abs(tool.model_error_for(rows, elbow_cm=1.0) - 0.3) < 0.05  # cm
    assert tool.nees_per_dof(rows[0], 0.003, 0.01) == pytest.approx(1.0, abs=0.06)
    # what stands in the way: a wrist error that is the elbow's carried along the ray is all along
    # the ray and all explained by it; an error across the ray is neither
    d = (wrist - centre) / np.linalg.norm(wrist - centre)
    n = (wrist - elbow) / np.linalg.norm(wrist - elbow)
    row = rows[0]
    row["error"] = np.outer(row["elbow_error"] @ n / (n @ d), d)
    share, explained = tool.along_the_ray(row)
    assert share == pytest.approx(1.0) and explained == pytest.approx(1.0)
    row["error"] = np.outer(row["elbow_error"][:, 0], np.cross(d, n) / np.linalg.norm(np.cross(d, n)))
    share, explained = tool.along_the_ray(row)
    assert share < 1e-12 and explained < 0.0
    # one factor on every covariance divides every NEES by it: a spread of at most 4 fits the band
    # whole, a wider one leaves the far trials out whatever the factor
    c, n = tool.best_common_scale([0.3, 0.6, 1.2])
    assert n == 3 and all(0.5 <= x / c <= 2.0 for x in (0.3, 0.6, 1.2))
    assert tool.best_common_scale([0.2, 0.5, 1.0, 3.0, 9.0])[1] == 2  # no factor-4 window holds three
    assert tool.best_common_scale([0.7, 1.3])[1] == 2


def test_the_broad_script_reports_tuning_and_validation_trials_apart(tmp_path):
    """examples/orientation_broad.py reads VQF's figures and each trial's role from the data's
    SOURCES.md: the table after "Validation trials" holds the trials no parameter was chosen on."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("orientation_broad", EXAMPLES / "orientation_broad.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    (tmp_path / "SOURCES.md").write_text(
        "| trial | total | heading | incl | incl 6D |\n|---|---|---|---|---|\n"
        "| 02_undisturbed_slow_rotation_B | 1.01 | 0.97 | 0.31 | 0.31 |\n\n"
        "**Validation trials** (report these separately)\n\n"
        "| trial | total | heading | incl | incl 6D |\n|---|---|---|---|---|\n"
        "| 05_undisturbed_slow_rotation_with_breaks_B | 0.63 | 0.57 | 0.27 | 0.28 |\n",
        encoding="utf-8",
    )
    ref = tool.vqf_reference(tmp_path)
    assert ref["02_undisturbed_slow_rotation_B"] == {
        "total": 1.01,
        "heading": 0.97,
        "inclination": 0.31,
        "inclination_6d": 0.31,
        "role": "tuning",
    }
    assert ref["05_undisturbed_slow_rotation_with_breaks_B"]["role"] == "validation"
    assert ref["05_undisturbed_slow_rotation_with_breaks_B"]["inclination_6d"] == 0.28


def test_the_interval_calibration_is_the_file_the_coverage_script_writes_and_its_arithmetic():
    """estimator.analysis.measures.REAL_ARM_INTERVALS is examples/params/interval_margins.json (what
    examples/interval_coverage.py chose on the tuning subjects), and the split conformal margin it
    chooses holds the truth at its level on draws it was not chosen on."""
    import importlib.util
    import json

    from estimator.analysis.measures import REAL_ARM_INTERVALS

    chosen = json.loads((EXAMPLES / "params" / "interval_margins.json").read_text())
    assert chosen == REAL_ARM_INTERVALS
    # the validation coverage the guide quotes for the three measures
    for name in ("elbow_rom_deg", "movement_time_s", "reach_extent_m"):
        assert chosen["coverage"][name]["validation"] >= 0.8
    spec = importlib.util.spec_from_file_location("interval_coverage", EXAMPLES / "interval_coverage.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    rng = np.random.default_rng(0)
    scores = np.abs(rng.normal(size=4000))  # how far outside its interval each truth fell
    margin = tool.conformal_margin(scores[:200], 0.9)
    assert abs((scores[200:] <= margin).mean() - 0.9) < 0.04
    assert tool.conformal_margin(scores[:5], 0.9) == float("inf")  # too few to choose from
    row = {"lo": 1.0, "hi": 2.0, "truth": 2.5}
    assert tool.outside(row) == 0.5 and tool.outside({**row, "truth": 1.5}) == 0.0


def test_simulator_traits_example_measures_the_real_arm_beside_the_simulators(tmp_path):
    """examples/simulator_traits.py on the committed excerpts: the real forearm leaves the IMU's
    flexion plane by 18-21 deg on these excerpts (the whole trials: 14.0, 10.0, 17.8) and the shoulder
    moves by centimetres; the simulator's default arm is of the same size, its ideal arm has neither."""
    import shutil

    data = ROOT / "tests" / "data" / "ue-adl"
    (tmp_path / "root" / "ADL001").mkdir(parents=True)
    shutil.copy(data / "ADL001_static.csv", tmp_path / "root" / "ADL001" / "ADL001_static.csv")
    for trial in ("ADL001CR1", "ADL001DL1", "ADL001DR1"):
        shutil.copy(data / f"{trial}_excerpt.csv", tmp_path / "root" / "ADL001" / f"{trial}.csv")
    rows = {}
    for flags in ([], ["--ideal-arm"]):
        proc = subprocess.run(
            [sys.executable, str(ROOT / "examples" / "simulator_traits.py"), "root", "--subjects", "ADL001"]
            + ["--seeds", "1", "--per-trial", *flags],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=tmp_path,
        )
        assert proc.returncode == 0, proc.stderr
        for name, *values in re.findall(
            r"^(\w[\w ]*?) ([\d.]+) ([\d.]+) ([\d.]+) ([\d.]+)$", proc.stdout, re.M
        ):
            rows[(name, bool(flags))] = [float(v) for v in values]
    for trial in ("ADL001CR1", "ADL001DL1", "ADL001DR1"):
        out_of_plane, _, shoulder_rms, _ = rows[(trial, False)]
        assert 7.0 < out_of_plane < 22.0 and 0.3 < shoulder_rms < 4.0, (trial, rows[(trial, False)])
    simulated = [v for (name, ideal), v in rows.items() if "seed" in name and not ideal]
    ideal = [v for (name, ideal), v in rows.items() if "seed" in name and ideal]
    assert len(simulated) == len(ideal) == 5
    # the simulated joint moves by the real arms' rhythm: 1.2-3.8 cm RMS over the exercises (measured;
    # abduction lifts the arm sideways, where the rhythm takes the joint 5.5 cm back)
    assert all(10.0 < v[0] < 20.0 and 0.5 < v[2] < 4.0 for v in simulated), simulated
    assert all(v == [0.0, 0.0, 0.0, 0.0] for v in ideal), ideal


@pytest.mark.slow
def test_simulator_traits_compares_each_modes_simulated_errors_with_the_real_arms_page(
    tmp_path, monkeypatch, capsys
):
    """examples/simulator_traits.py --errors: the real arms' errors are read from the page's first
    table (the exact set-up's rows; a later table with the same first cells is not read), the
    exercises are averaged without and with ``extremes``, and each ratio is the simulator's over
    the real data's; the command prints them (``--errors``, here on one short session), and a page
    without those rows stops it before anything is simulated."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("simulator_traits", EXAMPLES / "simulator_traits.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    head = "| data | set-up | mode | trials | elbow | wrist | p95 | x geo | elbow > IMU | worse | NEES |"
    rows = [
        f"| {data} | {setup} | {mode} | 28 | {e} | {w} | 9 | 1 |  |  |  |"
        for data, offset in (("tuning", 0.0), ("validation", 1.0))
        for setup in ("exact", "realistic")
        for mode, e, w in (("geometric", 2.0, 4.0), ("ekf", 1.0, 2.0), ("rts", 1.0, 1.0))
        for e, w in [(e + offset, w + offset) if setup == "exact" else (9.0, 9.0)]
    ]
    later = "| tuning | exact | ekf | 28 | 11.8 | 20 | 21 (1.02) |"  # the NEES table's row
    page = tmp_path / "page.md"
    page.write_text("\n".join([head, "|---|" * 11, *rows, "", later]) + "\n")
    real = tool.real_errors(page)
    assert real[("tuning", "ekf")] == (1.0, 2.0) and real[("validation", "rts")] == (2.0, 2.0)
    assert len(real) == 6
    sims = {
        "reach seed 0": {"geometric": (2.0, 4.0), "ekf": (1.5, 3.0), "rts": (1.5, 2.0)},
        "extremes seed 0": {"geometric": (5.0, 7.0), "ekf": (1.5, 6.0), "rts": (1.5, 5.0)},
    }
    table = tool.error_table(sims, real)
    exercises_ekf = next(line for line in table if line.startswith("| the exercises | 1 | ekf |"))
    assert exercises_ekf == "| the exercises | 1 | ekf | 1.50 | 3.00 | 0.75x | 1.50 / 1.50 | 0.75 / 1.00 |"
    extremes_rts = next(line for line in table if line.startswith("| with extremes | 2 | rts |"))
    assert extremes_rts == "| with extremes | 2 | rts | 1.50 | 3.50 | 0.64x | 1.50 / 3.50 | 0.75 / 1.75 |"
    empty = tmp_path / "empty.md"
    empty.write_text(later + "\n")
    with pytest.raises(SystemExit, match="empty.md: no row"):
        tool.real_errors(empty)
    # the command's --errors path, on one short session (the real traits' part stubbed)
    from sensors.simulate import simulate

    short = ("reach seed 0", simulate(seconds=2.0, seed=0, exercise="reach", video=False))
    monkeypatch.setattr(tool, "simulations", lambda seeds, overrides: iter([short]))
    monkeypatch.setattr(tool, "real_traits", lambda root, subjects: tool.simulated_traits([short]))
    assert tool.main([str(tmp_path), "--errors", "--real-page", str(page), "--per-trial"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("| the exercises | 1 | rts |"))
    rts_elbow, rts_wrist = (float(v) for v in line.split("|")[4:6])
    assert 0.0 < rts_elbow < 5.0 and 0.0 < rts_wrist < 6.0, line
    assert re.search(
        r"^reach seed 0 geometric [\d.]+ [\d.]+ ekf [\d.]+ [\d.]+ rts [\d.]+ [\d.]+$", out, re.M
    ), out
    monkeypatch.setattr(tool, "simulations", lambda *a: pytest.fail("simulated before the page was read"))
    with pytest.raises(SystemExit, match="empty.md: no row"):
        tool.main([str(tmp_path), "--errors", "--real-page", str(empty)])
