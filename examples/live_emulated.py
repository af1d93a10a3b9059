"""Live fusion without hardware: an emulated Xsens device and a video file standing in for the
camera, the online ekf at sensor rate, then the recorded session replayed offline.

    python examples/live_emulated.py [OUT_DIR]

What a real set-up changes: `open_imu("/dev/ttyUSB0")` instead of the emulator's pseudo-terminal, and
`VideoSource.open(0)` (a camera index) instead of the file; `setup` is a calibrated session.json.
"""

import io
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from estimator import configure
from estimator.app.live import live_fusion, run_live
from estimator.fusion.inputs import prepare
from estimator.modes import get_mode
from sensors.emulators import XbusEmulator
from sensors.record import open_imu
from sensors.session import read_session
from sensors.simulate import simulate, write_simulation
from sensors.video import VideoSource

configure()  # the XLA settings armtrack uses, before any JAX computation

out_dir = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="armtrack-live-"))
sim = simulate(seconds=5.0, seed=3, exercise="elbow_flexion")
source_folder = write_simulation(sim, out_dir / "source")
setup = json.loads((source_folder / "session.json").read_text())  # subject, camera pose

estimates = io.StringIO()
fusion = live_fusion(setup, get_mode("ekf"), estimates)  # compile before streaming
with XbusEmulator(sim.session.imu) as device:  # an MTi on a pseudo-terminal, in real time
    # one clock for both streams (the fusion's, counting from the end of its compilation)
    camera = VideoSource.open(source_folder / "video.avi", clock=fusion.clock, realtime=True)
    imu = open_imu(device.path)  # GoToConfig, output configuration, GoToMeasurement
    roi = tuple(setup["simulation"]["band_roi"])
    _, stats = run_live(fusion, setup, imu, iter(camera), roi, record_dir=out_dir / "recorded")
    camera.close()

s = fusion.report.summary()
print(f"live: {fusion.rows} estimates from {stats.imu_samples} IMU samples and {stats.frames} frames")
print(f"latency: mean {s['mean_latency_ms']:.1f} ms, p95 {s['p95_latency_ms']:.1f} ms")

rows = np.array([[float(x) for x in line.split(",")] for line in estimates.getvalue().splitlines()[1:]])
replayed = get_mode("ekf").run(prepare(read_session(out_dir / "recorded")))
diff = np.abs(np.asarray(replayed.wrist) - rows[:, 4:7]).max()
print(f"replay of the recording: largest wrist difference {diff:.2e} m")
print(f"recorded session: {out_dir / 'recorded'}")
