import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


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


def test_quickstart_runs_and_reports_paper_level_errors(tmp_path):
    proc = _run_example("quickstart.py", tmp_path, "s")
    m = re.search(r"geometric: elbow ([\d.]+) cm, wrist ([\d.]+) cm", proc.stdout)
    assert m, proc.stdout
    assert float(m.group(1)) <= 2.0 and float(m.group(2)) <= 6.0
    assert (tmp_path / "s" / "camera.csv").exists()


def test_live_example_replays_to_the_same_estimates(tmp_path):
    proc = _run_example("live_emulated.py", tmp_path, "out")
    m = re.search(r"largest wrist difference ([\d.e+-]+) m", proc.stdout)
    assert m and float(m.group(1)) < 1e-4, proc.stdout  # float32 here: the CLI's default precision
    assert re.search(r"live: 150 estimates from 500 IMU samples and 150 frames", proc.stdout), proc.stdout


def test_custom_measurement_example_adds_a_model_and_a_block_without_touching_the_library(tmp_path):
    """examples/custom_measurement.py: a shoulder colour target (a new measurement model) and a
    shoulder-position block, through ekf, rts and batch; on a session whose shoulder lifts by up
    to 5 cm the elbow error must drop well below the 4-DOF model's in every mode."""
    proc = _run_example("custom_measurement.py", tmp_path, "unused")
    rows = re.findall(
        r"(ekf|rts|batch): elbow ([\d.]+) cm, wrist ([\d.]+) cm with the shoulder target; "
        r"4-DOF: elbow ([\d.]+) cm, wrist ([\d.]+) cm",
        proc.stdout,
    )
    assert {r[0] for r in rows} == {"ekf", "rts", "batch"}, proc.stdout
    for name, elbow, wrist, elbow_4dof, wrist_4dof in rows:
        assert float(elbow) < 0.6 * float(elbow_4dof), (name, proc.stdout)
        assert float(wrist) < float(wrist_4dof), (name, proc.stdout)
        assert float(elbow) < 2.0, (name, proc.stdout)
