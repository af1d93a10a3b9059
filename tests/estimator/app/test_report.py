"""The therapist's report, progress page and exports (estimator.app.report; `armtrack report`,
`armtrack progress`, `armtrack export`)."""

from __future__ import annotations

import csv
import datetime as dt
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from estimator.analysis import measures as M
from estimator.app.cli import main
from estimator.app.report import Assessment, progress_trends
from sensors.mocap.readers import read_c3d, read_trc
from sensors.session import Table, read_session, write_table

# the filters' maths on the simulator's ideal arm: modes by name start from IDEAL_ARM (tests/conftest.py)
IDEAL_ARM_SIMULATOR = True


def _csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    return {k: np.array([float(r[k]) if r[k] else np.nan for r in rows]) for k in rows[0]}


@pytest.fixture(scope="module")
def reported(tmp_path_factory):
    """A 12 s simulated elbow-flexion session (the ideal arm) with a date, and `armtrack report` run
    on it once."""
    folder = tmp_path_factory.mktemp("report") / "s1"
    assert (
        main(
            [
                "simulate",
                str(folder),
                "--seconds",
                "12",
                "--exercise",
                "elbow_flexion",
                "--no-video",
                "--seed",
                "2",
                "--date",
                "2026-03-02",
                "--ideal-arm",
            ]
        )
        == 0
    )
    assert main(["report", str(folder), "--samples", "30"]) == 0
    return folder


@pytest.mark.slow
def test_report_page_is_self_contained_and_holds_the_measures(reported):
    from html.parser import HTMLParser

    from tests.ideal import simulate

    page = (reported / "report.html").read_text()

    class External(HTMLParser):  # script contents are CDATA: only real tags are seen
        found: list = []

        def handle_starttag(self, tag, attrs):
            a = dict(attrs)
            inline_img = tag == "img" and a.get("src", "data:").startswith("data:")
            if (
                (tag == "script" and "src" in a)
                or (tag == "link" and "href" in a)
                or (tag == "img" and not inline_img)
            ):
                self.found.append((tag, a))

    parser = External()
    parser.feed(page)
    assert parser.found == []  # opens with no network: nothing is loaded from elsewhere
    assert "Plotly.newPlot" in page or "newPlot" in page
    assert "2026-03-02" in page and "mode <b>rts</b>" in page
    table = _csv(reported / "measures_rts.csv")
    n = len(table["repetition"])
    true_count = simulate(seconds=12, exercise="elbow_flexion", video=False, seed=2).repetition_count()
    assert table["returned"].sum() == true_count >= 2  # repetitions back at rest
    assert page.count("<tr><td>") == n  # one table row per repetition
    for name in ("movement_time_s", "sparc", "elbow_rom_deg"):
        v, lo, hi = (table[name + s] for s in ("", "_lo", "_hi"))
        assert np.all(lo <= v + 1e-9) and np.all(v <= hi + 1e-9)
    rom = table["elbow_rom_deg"]
    assert np.all((rom > 80) & (rom < 140))  # the exercise sweeps the elbow by ~110 deg
    # the intervals are held to real arms: each measure says how often its interval held the truth
    # there, a measure without a margin is shown without one (the speed peaks' count)
    from estimator.analysis.measures import REAL_ARM_INTERVALS

    held = REAL_ARM_INTERVALS["coverage"]["elbow_rom_deg"]["validation"]
    assert f"interval held {100 * held:.0f} % on real arms" in page
    assert "no interval: not held to real arms" in page and "90 % interval" in page
    assert np.isnan(table["speed_peaks_lo"]).all() and np.isfinite(table["elbow_rom_deg_lo"]).all()
    margin = REAL_ARM_INTERVALS["margins"]["elbow_rom_deg"]
    assert np.all(table["elbow_rom_deg_hi"] - table["elbow_rom_deg_lo"] >= 2 * margin - 1e-9)


def _browser():
    for name in ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("CI"):
        pytest.fail("no Chromium in CI: .ci/run installs chromium-headless-shell")
    pytest.skip("no Chromium here (apt-get install chromium-headless-shell)")


def _chromium(page: Path, *args):
    cmd = [
        _browser(),
        "--no-sandbox",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--virtual-time-budget=15000",
        "--window-size=1200,900",
        *args,
        page.as_uri(),
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_report_renders_in_a_headless_browser_without_script_errors(reported, tmp_path):
    from PIL import Image

    page = reported / "report.html"
    dom = _chromium(page, "--dump-dom").stdout
    body = dom[dom.index("<body") :][:300]
    assert 'data-errors=""' in body, body
    assert 'data-rendered="plotly-3d"' in body, body  # every figure laid out, the 3D one with a canvas
    shot, no_gl = tmp_path / "report.png", tmp_path / "no_webgl.png"
    _chromium(page, f"--screenshot={shot}")
    _chromium(page, f"--screenshot={no_gl}", "--disable-3d-apis")  # the control: a browser without WebGL
    assert 'data-rendered="plotly-no-webgl"' in _chromium(page, "--dump-dom", "--disable-3d-apis").stdout

    def arm_pixels(path):
        """Pixels of the truth's arm (#222) in the 3D view's region, below the headings."""
        a = np.asarray(Image.open(path).convert("RGB").crop((24, 150, 1160, 700)), int)
        return int((np.abs(a - 34).max(-1) < 25).sum())

    assert arm_pixels(shot) > 150  # the arm is drawn
    assert arm_pixels(no_gl) < 10  # and the check would see a 3D view that failed


@pytest.mark.slow
def test_static_report_without_plotly_figures(reported, tmp_path):
    out = tmp_path / "static.html"
    csv = tmp_path / "m.csv"
    assert (
        main(
            [
                "report",
                str(reported),
                "--mode",
                "geometric",
                "--static",
                "--samples",
                "0",
                "--out",
                str(out),
                "--measures",
                str(csv),
            ]
        )
        == 0
    )
    page = out.read_text()
    assert "data:image/png;base64," in page and "plotly" not in page.lower()
    assert "setAttribute('data-rendered', 'static')" in page
    cols = csv.read_text().splitlines()[0].split(",")
    assert "sparc" in cols and "sparc_lo" not in cols  # no intervals from a deterministic mode


@pytest.mark.slow
def test_posterior_draws_spread_like_the_smoother_covariance(reported):
    from estimator.fusion.inputs import prepare
    from estimator.modes import get_mode
    from estimator.modes.filters import posterior_samples
    from estimator.replay import replay

    session = read_session(reported)
    mode = get_mode("rts")
    res = replay(session, mode).result
    _, W = posterior_samples(mode, prepare(session, setup=True), 30, seed=1)  # the report's 30: compiled once
    spread = np.sqrt(W.var(0).sum(-1))
    ratio = np.median(spread / np.asarray(res.wrist_std))
    assert 0.8 < ratio < 1.2
    # and the truth lies within the draws' 95 % band most of the time
    truth = session.truth
    tw = np.stack([np.interp(np.asarray(res.t), truth["t"], truth[f"wrist_{c}"]) for c in "xyz"], -1)
    lo, hi = np.percentile(W, 2.5, 0), np.percentile(W, 97.5, 0)
    assert np.mean((tw >= lo) & (tw <= hi)) > 0.8


def _fake(date, rows):
    m = M.Measures(rows, [], 0.1, np.zeros(3), 30.0, dict(M.DEFAULTS))
    return Assessment("s", "ekf", None, {}, m, M.summarise(m), date=date)


def test_progress_trend_is_the_change_per_week():
    def rows(mt):
        return [
            {
                **{n: np.nan for n in M.MEASURES},
                "repetition": k + 1,
                "onset_s": 0.0,
                "returned": True,
                "movement_time_s": x,
            }
            for k, x in enumerate(mt)
        ]

    d0 = dt.datetime(2026, 3, 2)
    sessions = [
        _fake(d0, rows([3.0, 3.2])),
        _fake(d0 + dt.timedelta(days=14), rows([2.4, 2.6])),
        _fake(d0 + dt.timedelta(days=7), rows([2.7, 2.9])),
    ]
    trends = progress_trends(sessions)
    assert trends["movement_time_s"] == pytest.approx(-0.3)  # 3.1 -> 2.8 -> 2.5 s over two weeks
    assert np.isnan(trends["sparc"])


@pytest.mark.slow
def test_progress_page_over_dated_sessions_and_a_session_without_a_date(reported, tmp_path, capsys):
    from sensors.session import update_session_json

    second = tmp_path / "s2"
    shutil.copytree(reported, second)
    update_session_json(second, lambda meta: {**meta, "date": "2026-03-16"})
    out, csv = tmp_path / "progress.html", tmp_path / "progress.csv"
    assert (
        main(
            [
                "progress",
                str(second),
                str(reported),
                "--mode",
                "geometric",
                "--out",
                str(out),
                "--csv",
                str(csv),
            ]
        )
        == 0
    )
    lines = csv.read_text().splitlines()
    assert lines[0].startswith("date,session,repetitions") and len(lines) == 3
    assert lines[1].startswith("2026-03-02") and lines[2].startswith("2026-03-16")  # date order
    assert "2 sessions" in out.read_text()
    undated = tmp_path / "s3"
    shutil.copytree(reported, undated)
    update_session_json(undated, lambda meta: {k: v for k, v in meta.items() if k != "date"})
    capsys.readouterr()
    assert main(["progress", str(undated), "--mode", "geometric", "--out", str(tmp_path / "p.html")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "session.json: no date" in err[0]
    assert main(["simulate", str(tmp_path / "x"), "--date", "yesterday", "--no-video"]) == 2


def _estimate(folder: Path, irregular=False) -> Path:
    t = np.arange(60) / 30.0
    if irregular:
        t[30:] += 0.011
    elbow = np.stack([0.1 * np.sin(t), 0 * t, -0.3 + 0 * t], -1)
    wrist = elbow + np.array([0.27, 0.0, 0.0])
    wrist[10:13] = np.nan  # frames without an estimate
    data = {
        "t": t,
        **{f"elbow_{a}": elbow[:, i] for i, a in enumerate("xyz")},
        **{f"wrist_{a}": wrist[:, i] for i, a in enumerate("xyz")},
    }
    path = folder / "est.csv"
    write_table(path, Table(data))
    return path


def test_export_trc_c3d_and_csv_keep_the_positions_and_the_gaps(tmp_path, capsys):
    est = _estimate(tmp_path)
    table = _csv(est)
    elbow = np.stack([table[f"elbow_{a}"] for a in "xyz"], -1)
    for fmt, reader in (("trc", read_trc), ("c3d", read_c3d)):
        out = tmp_path / f"arm.{fmt}"
        # the origin moved off 0,0,0, which marker files take for a missing marker
        assert (
            main(
                [
                    "export",
                    str(tmp_path),
                    "--estimate",
                    str(est),
                    "--format",
                    fmt,
                    "--out",
                    str(out),
                    "--origin",
                    "0,0,1",
                ]
            )
            == 0
        )
        m = reader(out)
        assert m.names == ["shoulder", "elbow", "wrist"] and m.rate_hz == pytest.approx(30.0)
        np.testing.assert_allclose(m["elbow"], elbow + [0, 0, 1], atol=2e-5)  # written in mm
        np.testing.assert_allclose(m["shoulder"], np.tile([0, 0, 1.0], (60, 1)), atol=1e-9)
        assert np.isnan(m["wrist"][10:13]).all() and not np.isnan(m["wrist"][13]).any()
        np.testing.assert_allclose(m.t, np.arange(60) / 30.0, atol=1e-6)
    out = tmp_path / "arm.csv"
    assert main(["export", str(tmp_path), "--estimate", str(est), "--format", "csv", "--out", str(out)]) == 0
    head = out.read_text().splitlines()[0].split(",")
    assert head == ["t"] + [f"{j}_{a}" for j in ("shoulder", "elbow", "wrist") for a in "xyz"]
    # C3D has no time column: irregular frames are refused, with one line and status 2
    bad = _estimate(tmp_path / "..", irregular=True)
    capsys.readouterr()
    assert (
        main(
            [
                "export",
                str(tmp_path),
                "--estimate",
                str(bad),
                "--format",
                "c3d",
                "--out",
                str(tmp_path / "bad.c3d"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not regular" in err[0] and not (tmp_path / "bad.c3d").exists()


@pytest.mark.slow
def test_measures_json_is_plain_json(reported):
    from estimator.app.report import assess, measures_json

    a = assess(read_session(reported), "geometric", samples=0)
    text = json.dumps(measures_json(a), allow_nan=False)
    back = json.loads(text)
    assert back["mode"] == "geometric" and len(back["repetitions"]) == a.measures.count
    assert back["date"].startswith("2026-03-02")


@pytest.mark.slow
def test_measures_from_the_smoothed_estimate_match_the_truths_on_seeded_sessions():
    """The issue's validation targets on the simulator, for rts: the repetition count exact, and on
    the session's repetitions mean |elbow range error| < 3 deg, |SPARC error| < 5 %, |movement
    time error| < 50 ms (examples/measures_validation.py measures 12 sessions and every mode)."""
    from estimator.replay import replay
    from tests.ideal import simulate

    rom, sparc, mt = [], [], []
    for exercise, seed in (("reach", 0), ("abduction", 1)):
        sim = simulate(seconds=20, exercise=exercise, seed=seed, video=False)
        truth = M.measure_session(M.trajectory_from_table(sim.session.truth))
        est = M.measure_session(M.trajectory_from_result(replay(sim.session, "rts").result))
        assert est.completed == truth.completed == sim.repetition_count() >= 3
        done = [(t, e) for t, e in zip(truth.rows, est.rows, strict=False) if t["returned"]]
        assert len(done) == truth.completed
        for t, e in done:
            assert abs(t["onset_s"] - e["onset_s"]) < 0.3
            rom.append(abs(e["elbow_rom_deg"] - t["elbow_rom_deg"]))
            sparc.append(abs(e["sparc"] / t["sparc"] - 1))
            mt.append(abs(e["movement_time_s"] - t["movement_time_s"]))
    assert np.mean(rom) < 3.0 and np.mean(sparc) < 0.05 and np.mean(mt) < 0.05, (rom, sparc, mt)


@pytest.mark.slow
def test_a_session_with_no_estimate_to_measure_exits_2(reported, tmp_path, capsys):
    from sensors.session import CAMERA_SCHEMA, read_table

    folder = tmp_path / "lost"
    shutil.copytree(reported, folder)
    cam = read_table(folder / "camera.csv", CAMERA_SCHEMA)
    cam.data["u"][:] = np.nan  # the band lost on every frame
    cam.data["v"][:] = np.nan
    write_table(folder / "camera.csv", cam)
    before = sorted(p.name for p in folder.iterdir())
    capsys.readouterr()
    assert main(["report", str(folder), "--mode", "geometric"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("armtrack:")]
    assert len(err) == 1 and str(folder) in err[0] and "cannot be measured" in err[0]  # no traceback
    assert sorted(p.name for p in folder.iterdir()) == before  # nothing half-written
