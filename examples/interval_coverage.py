"""How often the clinical measures' intervals hold the truth on real arm motion, and the margins
that make them hold: chosen on the tuning subjects, reported on the validation subjects.

    python examples/interval_coverage.py ../shared/data/ue-adl [--draws 100] [--write PATH.json]

Every trial of a UE_ADL-style folder is imported with virtual sensors (``armtrack import-mocap
--virtual-sensors``, seed 0), fused by ``rts`` with its defaults, measured, and given a
``--level`` (90 %) interval per measure from ``--draws`` posterior draws
(:func:`estimator.analysis.measures.measure_intervals`). Each truth repetition is matched to the
estimate's with the nearest onset (within 1 s), and an interval *covers* it when the truth's value
lies inside.

The posterior knows only the errors its model has (the fixed shoulder, the forearm's arc): on real
arms its intervals are too narrow. The margin that widens a measure's interval is chosen on the
tuning subjects' repetitions by split conformal calibration: the ``level`` quantile (rank
``ceil((n + 1) level)`` of ``n``) of how far outside its interval each truth fell (0 inside); the
widened intervals' coverage is then measured on the validation subjects, which the choice never
saw. A measure with fewer than ``--min-reps`` tuning repetitions gets no margin (its interval is
not shown). ``--write`` stores the margins (``estimator.analysis.measures.REAL_ARM_MARGINS`` holds
the library's copy; a test checks they agree).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# the measures a clinician reads as amounts (a count of speed peaks has no interval worth a margin)
CALIBRATED = (
    "movement_time_s",
    "peak_speed_m_s",
    "peak_speed_time_s",
    "path_length_m",
    "straightness",
    "sparc",
    "ldlj",
    "elbow_rom_deg",
    "elbow_max_deg",
    "elevation_range_deg",
    "elevation_max_deg",
    "elevation_plane_deg",
    "reach_extent_m",
)


def trial_rows(session, draws: int, level: float, seed: int = 0) -> list[dict]:
    """Per matched repetition and measure: the truth, the estimate and its interval (a truth
    repetition matched to the estimate's with the nearest onset, as measures_validation.py does)."""
    from measures_validation import match  # (this folder's script)

    from estimator.analysis import measures as M
    from estimator.fusion.inputs import prepare, setup_parts
    from estimator.modes import get_mode
    from estimator.modes.filters import posterior_samples
    from estimator.replay import replay

    mode = get_mode("rts")
    rep = replay(session, mode)
    traj = M.trajectory_from_result(rep.result, setup_parts(session)[0].upper_arm_length)
    est = M.measure_session(traj)
    truth = M.measure_session(M.trajectory_from_table(session.truth))
    if not est.count or not truth.count:
        return []
    E, W = posterior_samples(mode, prepare(session, setup=True), draws, seed)
    samples = [M.Trajectory(traj.t, traj.shoulder, E[k], W[k], traj.moving_shoulder) for k in range(len(E))]
    intervals = M.measure_intervals(est, samples, level)
    rows = []
    for i, j in match(truth, est):
        for name in CALIBRATED:
            lo, hi = intervals[j][name]
            t, e = truth.rows[i][name], est.rows[j][name]
            if all(math.isfinite(v) for v in (lo, hi, t, e)):
                rows.append({"measure": name, "truth": t, "estimate": e, "lo": lo, "hi": hi})
    return rows


def outside(row) -> float:
    """How far the truth lies outside the interval (0 inside)."""
    return max(row["lo"] - row["truth"], row["truth"] - row["hi"], 0.0)


def conformal_margin(scores, level: float) -> float:
    """Split conformal: the ``ceil((n + 1) level)``-th smallest score (inf when n is too small)."""
    s = np.sort(np.asarray(scores, float))
    k = math.ceil((len(s) + 1) * level)
    return float(s[k - 1]) if 0 < k <= len(s) else math.inf


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--level", type=float, default=0.9)
    ap.add_argument("--min-reps", type=int, default=10)
    ap.add_argument("--write", type=Path, help="store the margins (JSON)")
    args = ap.parse_args(argv)

    from estimator.app.runtime import configure_xla

    configure_xla()
    from sensors.datasets import DATASETS, mocap_trials
    from sensors.mocap import VirtualSensors, import_to_session
    from sensors.session import read_session

    ue = DATASETS["ue-adl"]
    trials = mocap_trials(args.root)
    if not trials:
        raise SystemExit(f"{args.root}: no UE_ADL trial (<SUBJECT>/<SUBJECT><TASK><SIDE><k>.csv) found")
    rows = {"tuning": [], "validation": []}
    with tempfile.TemporaryDirectory() as tmp:
        for trial in tqdm(trials, unit="trial", file=sys.stderr, disable=None):
            role = "validation" if trial.subject in ue.validation else "tuning"
            folder = Path(tmp) / trial.path.stem
            import_to_session(
                trial.path, trial.static, trial.side, folder, virtual=VirtualSensors(seed=0), overwrite=True
            )
            rows[role] += trial_rows(read_session(folder), args.draws, args.level)

    margins, coverage = {}, {}
    print(
        f"{args.level:.0%} intervals of rts on real repetitions (tuning: {', '.join(ue.tuning)}; "
        f"validation: {', '.join(ue.validation)})"
    )
    print(
        f"{'measure':<22}{'n tune/val':>12}{'posterior tune':>16}{'posterior val':>15}"
        f"{'margin':>10}{'widened val':>13}"
    )
    for name in CALIBRATED:
        tune = [r for r in rows["tuning"] if r["measure"] == name]
        val = [r for r in rows["validation"] if r["measure"] == name]
        cover = lambda rs, m=0.0: np.mean([outside(r) <= m for r in rs]) if rs else math.nan  # noqa: E731
        margin = (
            conformal_margin([outside(r) for r in tune], args.level)
            if len(tune) >= args.min_reps
            else math.inf
        )
        if math.isfinite(margin):
            margins[name] = float(f"{margin:.3g}")
            coverage[name] = {
                "posterior_tuning": round(float(cover(tune)), 3),
                "posterior_validation": round(float(cover(val)), 3),
                "validation": round(float(cover(val, margins[name])), 3),
                "repetitions": [len(tune), len(val)],
            }
        print(
            f"{name:<22}{len(tune):>6}/{len(val):<5}{cover(tune):>16.0%}{cover(val):>15.0%}"
            f"{margin:>10.3g}{cover(val, margin):>13.0%}"
        )
    if args.write:
        out = {"level": args.level, "draws": args.draws, "margins": margins, "coverage": coverage}
        args.write.write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {args.write}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
