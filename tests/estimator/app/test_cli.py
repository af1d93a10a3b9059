import csv
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from estimator.app.cli import main
from sensors.simulate import simulate
from tests.figures import assert_figure
from tests.paths import ROOT

EST_COLUMNS = [
    "t", "elbow_x", "elbow_y", "elbow_z", "wrist_x", "wrist_y", "wrist_z",
    "roll", "pitch", "yaw", "elbow_flexion",
]  # fmt: skip


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli") / "s"
    assert main(["simulate", str(folder), "--seconds", "3", "--no-video", "--seed", "4"]) == 0
    return folder


@pytest.mark.slow
def test_replay_writes_the_contract_files(sim_folder, tmp_path, capsys):
    est, met, plot = tmp_path / "EST.csv", tmp_path / "M.json", tmp_path / "p.png"
    argv = ["replay", str(sim_folder), "--mode", "geometric", "--out", str(est), "--metrics", str(met)]
    assert main(argv + ["--plot", str(plot)]) == 0
    rows = _rows(est)
    assert rows[0] == EST_COLUMNS
    assert len(rows) - 1 == len(_rows(sim_folder / "camera.csv")) - 1
    m = json.loads(met.read_text())
    assert m["mode"] == "geometric" and m["frames"] == len(rows) - 1
    assert set(m["wrist"]) >= {"mean_cm", "rmse_cm", "p95_cm", "max_cm", "rmse_xyz_cm"}
    assert 0.1 < m["elbow"]["mean_cm"] < 6.0 and 0.1 < m["wrist"]["mean_cm"] < 8.0  # sane, not a target
    assert_figure(plot, min_size=(1000, 700))  # the mode's line drawn
    assert "geometric" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--params", "{tmp}"], "is a folder; expected a JSON file"),
        (["--out", "{tmp}"], "--out {tmp}: is a folder; expected a file name"),
        (["--plot", "{tmp}"], "--plot {tmp}: is a folder; expected a file name"),
    ],
)
def test_bad_output_paths_exit_2_before_any_fusion(sim_folder, tmp_path, capsys, monkeypatch, extra, message):
    import importlib

    def no_fusion(*args, **kwargs):
        raise AssertionError("the fusion ran before the paths were checked")

    monkeypatch.setattr(importlib.import_module("estimator.replay"), "replay", no_fusion)
    argv = ["replay", str(sim_folder), "--mode", "geometric"] + [a.format(tmp=tmp_path) for a in extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message.format(tmp=tmp_path) in err and len(err.splitlines()) == 1


def test_plot_into_a_missing_folder_is_created(sim_folder, tmp_path):
    plot = tmp_path / "new" / "deeper" / "p.png"
    argv = ["replay", str(sim_folder), "--mode", "geometric", "--out", str(tmp_path / "e.csv")]
    assert main(argv + ["--metrics", str(tmp_path / "m.json"), "--plot", str(plot)]) == 0
    assert_figure(plot, min_size=(1000, 700))  # the mode's line drawn


@pytest.mark.slow
def test_replay_on_a_session_this_project_did_not_write(tmp_path):
    """Columns in another order, extra columns, CRLF lines, irregular 50 Hz IMU, 15 Hz camera with
    lost frames, no truth.csv: EST.csv has one row per camera row, empty where no estimate."""
    sim = simulate(seconds=3.0, seed=8, video=False, imu_rate_hz=50.0, camera_rate_hz=15.0)
    folder = tmp_path / "foreign"
    folder.mkdir()
    meta = dict(sim.session.meta)
    meta.pop("simulation")
    meta["camera"] = {k: v for k, v in meta["camera"].items() if k != "rate_hz"}
    meta["camera"]["dist"] = meta["camera"]["dist"][:4]  # a 4-coefficient calibration
    (folder / "session.json").write_text(json.dumps(meta, indent=4))
    imu = sim.session.imu
    t = imu["t"] + np.random.default_rng(0).uniform(0, 0.004, len(imu))
    lines = ["yaw,t,pitch,roll,battery"] + [
        f"{imu['yaw'][k]:.4f},{t[k]:.5f},{imu['pitch'][k]:.4f},{imu['roll'][k]:.4f},97"
        for k in range(len(imu))
    ]
    (folder / "imu.csv").write_text("\r\n".join(lines) + "\r\n")
    cam = sim.session.camera
    cam_lines = ["t,v,u"]
    for k in range(len(cam)):
        cells = ("", "") if k % 7 == 3 else (f"{cam['v'][k]:.2f}", f"{cam['u'][k]:.2f}")
        cam_lines.append(f"{cam['t'][k]:.4f},{cells[0]},{cells[1]}")
    (folder / "camera.csv").write_text("\n".join(cam_lines) + "\n")
    assert main(["replay", str(folder), "--mode", "geometric"]) == 0
    rows = _rows(folder / "est_geometric.csv")
    assert rows[0] == EST_COLUMNS
    body = rows[1:]
    assert len(body) == len(cam)
    lost_rows = [r for k, r in enumerate(body) if k % 7 == 3]
    assert all(r[4] == "" and r[1] != "" for r in lost_rows)  # no wrist, but an elbow
    m = json.loads((folder / "metrics_geometric.json").read_text())
    assert "wrist" not in m and m["frames"] == len(cam)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["replay", "{missing}", "--mode", "geometric"], "not a session folder"),
        (
            ["replay", "{sim}", "--mode", "kalman"],
            "unknown mode 'kalman'; available: geometric, ekf, ukf, rts, batch",
        ),
        (
            ["replay", "{sim}", "--mode", "geometric", "--camera-model", "pixel"],
            "has no parameter 'camera_model'",
        ),
        (["track", "{sim}"], "field 'video': missing"),
        (["track", "{sim}", "--roi", "1,2,3"], "expected X,Y,W,H"),
        (["simulate", "{sim}", "--no-video"], "already holds a session"),
        (["simulate", "{tmp}/x", "--exercise", "yoga"], "exercise 'yoga' unknown"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, needle, sim_folder, tmp_path, capsys):
    subst = {"{missing}": str(tmp_path / "nope"), "{sim}": str(sim_folder), "{tmp}": str(tmp_path)}
    argv = [subst.get(a, a.replace("{tmp}", str(tmp_path))) for a in argv]
    before = {p.name: p.read_bytes() for p in sim_folder.iterdir()}
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert {p.name: p.read_bytes() for p in sim_folder.iterdir()} == before  # nothing touched


def test_corrupt_session_exits_2_from_the_console_entry_point(sim_folder, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in ("session.json", "camera.csv"):
        (bad / name).write_bytes((sim_folder / name).read_bytes())
    (bad / "imu.csv").write_text("t,roll,pitch,yaw\n0,1,2,3\n0.01,1,two,3\n")
    proc = subprocess.run(
        [sys.executable, "-m", "estimator", "replay", str(bad), "--mode", "geometric"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert (
        proc.stderr.strip()
        == f"armtrack: error: {bad / 'imu.csv'}:3: column 'pitch': expected a number, got 'two' "
        "(--on-bad-rows drop skips such rows and reports them)"
    )
    assert not (bad / "est_geometric.csv").exists()


@pytest.mark.slow
def test_demo_prints_the_table_and_writes_both_files(tmp_path, capsys):
    """The demo pipeline (reach, seed 0, the simulator's real arm, rendered and tracked; 8 s instead
    of the default 20 s to keep the suite short): the paper's wrist accuracy (4-6 cm), the elbow as
    the IMU alone gives it on real arms (geometric 2.4-2.9 cm on the shared trials; measured here
    3.0; the paper's 2 cm holds on the ideal arm)."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--seconds", "8"]) == 0
    text = capsys.readouterr().out
    assert "geometric" in text and "wrist mean" in text
    metrics = json.loads((out / "metrics.json").read_text())
    (geo,) = [m for m in metrics["modes"] if m["mode"] == "geometric"]
    assert geo["elbow"]["mean_cm"] <= 3.5 and geo["wrist"]["mean_cm"] <= 6.0
    assert metrics["tracking"]["lost"] == 0 and metrics["tracking"]["median_px"] < 4.0
    assert_figure(out / "comparison.png", min_size=(1000, 700), colours=4)  # the modes, one colour each
    assert (out / "session" / "camera.csv").exists()


@pytest.mark.slow
@pytest.mark.parametrize("camera_model", ["pixel", "ray_sphere"])
def test_replay_filter_modes_write_std_columns(sim_folder, tmp_path, camera_model):
    est = tmp_path / "EST.csv"
    argv = ["replay", str(sim_folder), "--mode", "ukf", "--camera-model", camera_model, "--out", str(est)]
    assert main(argv + ["--metrics", str(tmp_path / "m.json")]) == 0
    rows = _rows(est)
    assert rows[0] == EST_COLUMNS + ["wrist_std", "elbow_std"]
    std = np.array([[float(r[-2]), float(r[-1])] for r in rows[1:]])
    assert np.all(std > 0) and np.all(std < 0.05)  # metres
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["mode"] == "ukf" and m["camera_rejected"] >= 0


def test_simulate_realistic_setup_writes_its_errors(tmp_path):
    from sensors.simulate import REALISTIC_SETUP

    folder = tmp_path / "real"
    argv = ["simulate", str(folder), "--seconds", "2", "--no-video", "--realistic-setup"]
    assert main(argv) == 0
    meta = json.loads((folder / "session.json").read_text())
    for key, value in REALISTIC_SETUP.items():
        assert meta["simulation"][key] == pytest.approx(value), key
    assert meta["subject"]["forearm_length"] != 0.27  # taped, not the truth


def test_simulate_has_the_real_arm_by_default_and_the_ideal_arm_on_request(tmp_path):
    from sensors.simulate import IDEAL_ARM, REAL_ARM

    for flags, arm in (([], REAL_ARM), (["--ideal-arm"], IDEAL_ARM)):
        folder = tmp_path / f"arm{len(flags)}"
        assert main(["simulate", str(folder), "--seconds", "1", "--no-video", *flags]) == 0
        meta = json.loads((folder / "session.json").read_text())["simulation"]
        assert {k: meta[k] for k in arm} == pytest.approx(arm), flags


def test_replay_without_a_mode_smooths_and_one_parameter_file_drives_every_mode(sim_folder, tmp_path, capsys):
    """`replay` with no --mode runs the recommended rts with the real-arm defaults; the real-arm
    file given to geometric is listed, not refused (one file for a side-by-side run)."""
    params = ROOT / "examples" / "params" / "real_arms.json"
    met = tmp_path / "m.json"
    assert main(["replay", str(sim_folder), "--out", str(tmp_path / "e.csv"), "--metrics", str(met)]) == 0
    m = json.loads(met.read_text())
    assert m["mode"] == "rts" and m["camera_noise_px"]["median"] >= 1.5  # the defaults' adaptation
    capsys.readouterr()
    argv = ["replay", str(sim_folder), "--mode", "geometric", "--params", str(params)]
    assert main(argv + ["--out", str(tmp_path / "g.csv"), "--metrics", str(tmp_path / "g.json")]) == 0
    err = capsys.readouterr().err
    assert "mode geometric does not use" in err and "forearm_deviation" in err and err.count("\n") == 1
    bad = tmp_path / "bad.json"
    bad.write_text('{"q_flexon": 1}')
    assert main(["replay", str(sim_folder), "--mode", "geometric", "--params", str(bad)]) == 2
    assert "no mode has a parameter 'q_flexon'" in capsys.readouterr().err


def test_every_subcommand_help_shows_an_example():
    import shlex

    from estimator.app.cli import EXAMPLES, _build_parser

    parser = _build_parser()
    for example in EXAMPLES.values():  # each example parses
        parser.parse_args(shlex.split(example)[1:])
    sub = next(a for a in parser._actions if isinstance(a, __import__("argparse")._SubParsersAction))
    for name, p in sub.choices.items():
        text = p.format_help()
        assert "example: armtrack " + name in text.replace("\n", " ").replace("  ", " "), name


def test_python_dash_m_estimator_is_the_command_line():
    proc = subprocess.run([sys.executable, "-m", "estimator"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.startswith("usage: armtrack"), proc.stderr


def test_a_bare_armtrack_prints_its_commands_once_each_by_section(capsys):
    from estimator.app.cli import HELP_SECTIONS, main

    assert main([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: armtrack [-h] [--no-cache] COMMAND ...")
    assert "{" not in out  # no brace list of every command
    listed = re.findall(r"^  ([a-z][a-z-]*)  +\S", out, flags=re.M)
    assert sorted(listed) == sorted(n for _, names in HELP_SECTIONS for n in names)
    assert len(listed) == len(set(listed)) == 26
    # the developers' commands come last, in their own section
    tail = out[out.index("developer tools:") :]
    assert all(f"  {name} " in tail for name in ("bench", "cache", "emulate-imu"))


@pytest.mark.slow
def test_comparison_plot_panels_bands_and_lost_frames():
    from estimator import replay
    from estimator.app.plot import comparison_figure

    sim = simulate(seconds=2.0, seed=3, video=False)
    s = sim.session
    s.camera.data["u"][20:30] = np.nan
    s.camera.data["v"][20:30] = np.nan
    res = {m: replay(s, m).result for m in ("geometric", "ekf")}
    fig = comparison_figure(res, s.truth, camera=s.camera)
    axes = fig.axes
    labels = [a.get_ylabel() for a in axes]
    panels = ("elbow x (cm)", "wrist z (cm)", "elbow error (cm)", "wrist error (cm)", "elbow flexion (deg)")
    for want in panels:
        assert want in labels, want
    wrist_x = axes[labels.index("wrist x (cm)")]
    styles = {line.get_label(): line.get_linestyle() for line in wrist_x.get_lines()}
    assert set(styles) == {"truth", "geometric", "ekf"} and styles["geometric"] != styles["ekf"]
    assert len(wrist_x.collections) == 1  # the ekf's ±2σ band; geometric has none
    assert sum(p.get_width() > 0 for p in wrist_x.patches) == 1  # one lost span, shaded
    legend = next(a for a in axes if a.get_legend() is not None).get_legend()
    assert "band lost by the tracker" in [t.get_text() for t in legend.get_texts()]
    no_truth = comparison_figure(res, None)
    assert "wrist error (cm)" not in [a.get_ylabel() for a in no_truth.axes]


def test_on_bad_rows_drop_fuses_what_is_left_and_reports_what_was_dropped(sim_folder, tmp_path, capsys):
    """A NaN cell, a duplicated row, a repeated time and a truncated last row in imu.csv, a
    backward time in camera.csv: `error` exits 2 at the first file's first row check and writes
    nothing; `drop` fuses the rest, names
    each file's dropped rows on stderr and in the metrics, and the estimate is the clean one's
    within a millimetre (the dropped IMU rows are interpolated over)."""
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in ("session.json", "truth.csv"):
        (bad / name).write_bytes((sim_folder / name).read_bytes())
    imu = (sim_folder / "imu.csv").read_text().splitlines()
    cells = imu[40].split(",")
    imu[40] = ",".join([cells[0], "nan"] + cells[2:])  # line 41
    imu.insert(80, imu[80])  # line 82 repeats line 81
    cells = imu[120].split(",")
    imu.insert(121, ",".join([cells[0], str(float(cells[1]) + 30.0)] + cells[2:]))  # line 122: time of 121
    imu.append(imu[-1].rsplit(",", 1)[0])  # a truncated last row
    (bad / "imu.csv").write_text("\n".join(imu) + "\n")
    cam = (sim_folder / "camera.csv").read_text().splitlines()
    cam.insert(31, "0.5" + cam[31][cam[31].index(",") :])  # line 32: back in time
    (bad / "camera.csv").write_text("\n".join(cam) + "\n")

    argv = ["replay", str(bad), "--mode", "geometric"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(
        f"armtrack: error: {bad / 'imu.csv'}:{len(imu)}: 3 cells; expected 4 as in the header"
    )
    assert err.endswith("(--on-bad-rows drop skips such rows and reports them)") and "np." not in err
    assert sorted(p.name for p in bad.iterdir()) == ["camera.csv", "imu.csv", "session.json", "truth.csv"]

    assert main(argv + ["--on-bad-rows", "drop"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    n_imu = len(imu) - 1
    assert err == [
        f"armtrack: warning: {bad / 'imu.csv'}: dropped 4 of {n_imu} rows (1 non-finite number, "
        f"1 duplicate row, 1 repeated time, 1 wrong cell count; line(s) 41, 82, 122, {n_imu + 1})",
        f"armtrack: warning: {bad / 'camera.csv'}: dropped 1 of {len(cam) - 1} rows "
        "(1 time out of order; line(s) 32)",
    ]
    m = json.loads((bad / "metrics_geometric.json").read_text())
    assert m["dropped_rows"]["imu.csv"]["dropped"] == 4
    assert m["dropped_rows"]["camera.csv"] == {
        "dropped": 1, "rows": len(cam) - 1, "reasons": {"time out of order": 1}, "lines": [32]
    }  # fmt: skip
    assert len(_rows(bad / "est_geometric.csv")) == len(cam) - 1  # one estimate row per kept frame
    assert main(["replay", str(sim_folder), "--mode", "geometric", "--out", str(tmp_path / "clean.csv"),
                 "--metrics", str(tmp_path / "clean.json")]) == 0  # fmt: skip
    clean = json.loads((tmp_path / "clean.json").read_text())
    assert "dropped_rows" not in clean
    assert abs(m["wrist"]["mean_cm"] - clean["wrist"]["mean_cm"]) < 0.1
    assert abs(m["elbow"]["mean_cm"] - clean["elbow"]["mean_cm"]) < 0.1


def test_evaluate_refuses_to_align_a_truth_in_the_estimates_own_frame(tmp_path, capsys):
    """A simulated (or virtual-sensor) session's truth is in the estimate's frame S: a rigid fit
    would take real errors away, so --align is a usage error there; a truth in a frame of its own
    (a file outside such a session) is aligned as asked."""
    import shutil

    from estimator.app.cli import main
    from sensors.simulate import simulate, write_simulation

    folder = write_simulation(simulate(seconds=1.0, seed=0, video=False), tmp_path / "s")
    est = tmp_path / "est.csv"
    with open(folder / "truth.csv") as f:
        rows = list(csv.reader(f))
    cols = ["t"] + [f"{j}_{a}" for j in ("elbow", "wrist") for a in "xyz"]
    idx = [rows[0].index(c) for c in cols]
    with open(est, "w", newline="") as f:
        csv.writer(f).writerows([cols] + [[r[i] for i in idx] for r in rows[1:]])
    capsys.readouterr()
    assert main(["evaluate", str(est), str(folder / "truth.csv"), "--align", "rigid"]) == 2
    err = capsys.readouterr().err
    assert (
        "shares the estimate's frame S" in err and "'simulation' block" in err and len(err.splitlines()) == 1
    )
    assert main(["evaluate", str(est), str(folder / "truth.csv")]) == 0  # unaligned: as it is
    lab = shutil.copy(folder / "truth.csv", tmp_path / "lab_truth.csv")  # a frame of its own
    assert main(["evaluate", str(est), str(lab), "--align", "rigid"]) == 0
    assert "aligned: rotation 0.00 deg" in capsys.readouterr().out


def test_plot_draws_estimates_from_their_files_against_the_truth(sim_folder, tmp_path, capsys):
    """`armtrack plot SESSION EST.csv...`: one line per file (named by --label or the file), the
    truth in black; a label count that does not match, or a missing file, is a one-line error."""
    est = tmp_path / "est_geometric.csv"
    argv = ["replay", str(sim_folder), "--mode", "geometric", "--out", str(est)]
    assert main(argv + ["--metrics", str(tmp_path / "m.json")]) == 0
    with open(est) as f:
        rows = list(csv.reader(f))
    shifted = tmp_path / "shifted.csv"  # the same estimate 3 cm higher: a second line of its own
    iz = rows[0].index("wrist_z")
    with open(shifted, "w", newline="") as f:
        csv.writer(f).writerows(
            [rows[0]]
            + [r[:iz] + [repr(float(r[iz]) + 0.03) if r[iz] else ""] + r[iz + 1 :] for r in rows[1:]]
        )
    out = tmp_path / "cmp.png"
    capsys.readouterr()
    assert main(["plot", str(sim_folder), str(est), str(shifted), "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert_figure(out, min_size=(1000, 900), colours=2)  # geometric and the shifted copy
    assert main(["plot", str(sim_folder), str(est), "--label", "a", "--label", "b"]) == 2
    assert "--label: 2 given for 1 EST.csv files" in capsys.readouterr().err
    assert main(["plot", str(sim_folder), str(tmp_path / "none.csv"), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "none.csv: file not found" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.png").exists()
