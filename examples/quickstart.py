"""Quickstart: simulate a session, fuse it with the paper's geometric method, print the errors.

python examples/quickstart.py [OUT_DIR]
"""

import sys
import tempfile
from pathlib import Path

from estimator import available_modes, configure, replay
from sensors.session import read_session
from sensors.simulate import simulate, write_simulation

configure()  # the XLA settings armtrack uses, before any JAX computation

out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp()) / "session"

# 10 s of elbow flexion exercise; camera.csv comes from the projected wrist with 1.5 px noise.
sim = simulate(seconds=10.0, seed=1, exercise="elbow_flexion", video=False)
write_simulation(sim, out)

session = read_session(out)  # any folder that follows the session contract works here
for mode in available_modes():
    m = replay(session, mode).metrics
    print(
        f"{mode:>10}: elbow {m['elbow']['mean_cm']:.2f} cm, wrist {m['wrist']['mean_cm']:.2f} cm "
        f"(p95 {m['wrist']['p95_cm']:.2f} cm) over {m['frames']} frames"
    )
print(f"session written to {out}")
