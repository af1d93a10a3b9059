"""Every fusion mode on every exercise over several seeds: mean elbow and wrist errors (cm).

    python examples/evaluate_modes.py [--seeds 3] [--ideal-arm] [--unmodelled-errors]
        [--camera-model ray_sphere]

Sessions are simulated without video (camera pixels: the projected band with the tracker's error on a
real arm; with ``--ideal-arm`` 1.5 px of white noise), 20 s each,
on the simulator's real arm (its default) or, with ``--ideal-arm``, on the arm the 4-DOF model
describes.
"""

import argparse
import time

import numpy as np

from estimator import available_modes, configure, get_mode, replay
from sensors.simulate import EXERCISES, IDEAL_ARM, UNMODELLED_ERRORS, simulate

configure()  # the XLA settings armtrack uses, before any JAX computation

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--seeds", type=int, default=3)
parser.add_argument("--ideal-arm", action="store_true", help="without the real arm's traits")
parser.add_argument("--unmodelled-errors", action="store_true")
parser.add_argument("--camera-model", default=None, help="pixel or ray_sphere (filter modes)")
args = parser.parse_args()
extra = {**(IDEAL_ARM if args.ideal_arm else {}), **(UNMODELLED_ERRORS if args.unmodelled_errors else {})}

print(f"{'exercise':<14}{'mode':<11}{'elbow mean':>11}{'wrist mean':>11}{'wrist p95':>10}{'s/session':>10}")
for exercise in EXERCISES:
    for name in available_modes():
        params = {"camera_model": args.camera_model} if args.camera_model and name != "geometric" else {}
        rows, times = [], []
        for seed in range(args.seeds):
            sim = simulate(seed=seed, exercise=exercise, video=False, **extra)
            start = time.perf_counter()
            m = replay(sim.session, get_mode(name, **params)).metrics
            times.append(time.perf_counter() - start)
            rows.append((m["elbow"]["mean_cm"], m["wrist"]["mean_cm"], m["wrist"]["p95_cm"]))
        e, w, p = np.mean(rows, axis=0)
        print(f"{exercise:<14}{name:<11}{e:>11.2f}{w:>11.2f}{p:>10.2f}{np.median(times):>10.2f}")
