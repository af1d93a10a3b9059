"""Hostile sessions through the filters: do the numerical invariants hold? (issue 17, part 4)

Each session is :func:`sensors.simulate.hostile_session` (one to three of: a huge time gap, the IMU
stopping, the camera lost or lost for a span, microsecond steps, the arm held still for minutes,
the arm straight down and straight up with the elbow at its limits, absurd pixels, the camera at
5 fps, the camera starting long before the IMU, Unix-time stamps). Every replay is checked by
:func:`estimator.analysis.robustness.problems` (finite estimates, flexion within the limits, symmetric
positive semi-definite position covariances); a sample of the sessions also runs in float32 and is
compared with float64. CI runs 1,000 short sessions through ekf
(``tests/estimator/analysis/test_robustness.py``); this script runs more, and longer:

    python examples/robustness.py --sessions 10000 --modes ekf,ukf,rts --still-seconds 180
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from estimator.analysis.robustness import problems, replay_hostile

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", type=int, default=1000)
    p.add_argument("--modes", default="ekf", help="comma-separated filter modes (ekf, ukf, rts)")
    p.add_argument("--seconds", type=float, default=1.0, help="length of the moving sessions (s)")
    p.add_argument("--still-seconds", type=float, default=60.0, help="length of the still-arm sessions (s)")
    p.add_argument("--float32", type=int, default=64, help="sessions also run in float32 and compared")
    p.add_argument("--chunk", type=int, default=64)
    p.add_argument("--json", type=Path, help="write the figures here")
    args = p.parse_args(argv)
    out = {
        "sessions": args.sessions,
        "seconds": args.seconds,
        "still_seconds": args.still_seconds,
        "modes": {},
    }
    for mode in args.modes.split(","):
        start = time.perf_counter()
        sessions, reps = replay_hostile(
            range(args.sessions), mode, args.seconds, args.still_seconds, args.chunk
        )
        wall = time.perf_counter() - start
        failed = [(s.meta["hostile"], problems(s, r)) for s, r in zip(sessions, reps, strict=True)]
        failed = [f for f in failed if f[1]]
        kinds = collections.Counter(k for s in sessions for k in s.meta["hostile"])
        reinit = [r.metrics.get("camera_reinitialized", 0) for r in reps]
        events = sum(len(s.imu) + len(s.camera) for s in sessions)
        row = {
            "failed": len(failed),
            "wall_s": round(wall, 1),
            "events": events,
            "reinitialized_sessions": int(np.sum(np.asarray(reinit) > 0)),
            "kinds": dict(kinds),
        }
        print(
            f"{mode}: {len(sessions)} sessions ({events} events), {len(failed)} broke an invariant, "
            f"{row['reinitialized_sessions']} re-initialised from the camera; {wall:.0f} s"
        )
        for k, probs in failed[:10]:
            print(f"  {k}: {'; '.join(probs)}")
        if args.float32 and mode == args.modes.split(",")[0]:
            m = min(args.float32, args.sessions)
            s32, r32 = replay_hostile(
                range(m), mode, args.seconds, args.still_seconds, args.chunk, jnp.float32
            )
            diffs = []
            for a, b in zip(reps[:m], r32, strict=True):
                d = np.linalg.norm(
                    np.asarray(a.result.wrist, float) - np.asarray(b.result.wrist, float), axis=1
                )
                diffs.append(np.nanmax(d) if np.isfinite(d).any() else 0.0)
            diffs = 100 * np.asarray(diffs)
            f32 = [problems(s, r) for s, r in zip(s32, r32, strict=True)]
            row["float32"] = {
                "sessions": m,
                "failed": sum(bool(x) for x in f32),
                "max_wrist_diff_cm": {
                    "median": float(np.median(diffs)),
                    "p95": float(np.percentile(diffs, 95)),
                    "max": float(diffs.max()),
                },
            }
            print(
                f"  float32 against float64 ({m} sessions): largest wrist difference per session "
                f"median {np.median(diffs):.4f} cm, p95 {np.percentile(diffs, 95):.4f} cm, "
                f"max {diffs.max():.3f} cm; "
                f"{row['float32']['failed']} broke an invariant"
            )
        out["modes"][mode] = row
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    broken = any(r["failed"] or r.get("float32", {}).get("failed") for r in out["modes"].values())
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())
