"""Validate the clinical measures: each measure from an estimate against the same measure from the
truth, on simulated sessions and on real arm motion (motion-capture trials with virtual sensors).

    python examples/measures_validation.py --out measures-validation
    python examples/measures_validation.py --ue-adl ../shared/data/ue-adl --out measures-validation

Simulated: the exercises reach, elbow_flexion and abduction, ``--seeds`` seeds each, 30 s, camera
pixels from the projected band with the simulator's noise. Real: every trial of a UE_ADL-style
folder (``examples/mocap_validation.py`` describes it) imported with virtual sensors; the filters
run with ``examples/params/real_arms.json`` there (the library's defaults), reported for the
data set's tuning and validation subjects apart.

A truth repetition is matched to the estimate's repetition with the nearest onset (within 1 s).
Per mode the script prints: sessions where the count of completed repetitions (back at rest) is
exact; and, over matched
repetitions, the mean (and 90th percentile) of |elbow range error| (deg), |SPARC error| (% of the
truth's), |movement time error| (ms), |peak speed error| (%), |largest elevation error| (deg).
Writes ``results.json`` with every repetition's pair of values.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import estimator
from estimator.analysis import measures as M
from estimator.fusion.inputs import setup_parts
from estimator.modes import get_mode
from estimator.replay import replay
from sensors.session import read_session

EXERCISES = ("reach", "elbow_flexion", "abduction")
ERRORS = {  # name -> (measure, kind, unit)
    "elbow range": ("elbow_rom_deg", "abs", "deg"),
    "SPARC": ("sparc", "rel", "%"),
    "movement time": ("movement_time_s", "abs_ms", "ms"),
    "peak speed": ("peak_speed_m_s", "rel", "%"),
    "elevation max": ("elevation_max_deg", "abs", "deg"),
}


def match(truth: M.Measures, est: M.Measures, within: float = 1.0):
    """``(truth row, estimate row)`` pairs, one to one: the closest onsets first (within ``within``
    s), each repetition in at most one pair (an estimate that joins two movements into one is
    matched to one of them, not to both); in the truth's order."""
    gaps = sorted(
        (abs(q["onset_s"] - r["onset_s"]), i, j)
        for i, r in enumerate(truth.rows)
        for j, q in enumerate(est.rows)
        if abs(q["onset_s"] - r["onset_s"]) < within
    )
    used_t, used_e, pairs = set(), set(), []
    for _, i, j in gaps:
        if i not in used_t and j not in used_e:
            used_t.add(i)
            used_e.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def compare(session, modes, params) -> dict:
    truth = M.measure_session(M.trajectory_from_table(session.truth))
    out = {"truth_count": truth.completed, "truth_reps": truth.count, "modes": {}}
    for name in modes:
        mode = get_mode(name, **(params if name != "geometric" else {}))
        start = time.perf_counter()
        result = replay(session, mode).result
        est = M.measure_session(M.trajectory_from_result(result, setup_parts(session)[0].upper_arm_length))
        pairs = match(truth, est)
        out["modes"][name] = {
            "count": est.completed,
            "seconds": time.perf_counter() - start,
            "pairs": [{k: (truth.rows[i][k], est.rows[j][k]) for k in M.MEASURES} for i, j in pairs],
        }
    return out


def error(kind, t, e):
    if not (np.isfinite(t) and np.isfinite(e)):
        return np.nan
    if kind == "rel":
        return abs(e / t - 1) * 100
    if kind == "abs_ms":
        return abs(e - t) * 1000
    return abs(e - t)


def table(results, modes, title):
    print(f"\n{title}: {len(results)} sessions")
    head = f"{'mode':<10}{'count exact':>12}" + "".join(f"{k + ' ' + ERRORS[k][2]:>22}" for k in ERRORS)
    print(head)
    for m in modes:
        exact = sum(r["modes"][m]["count"] == r["truth_count"] for r in results)
        line = f"{m:<10}{f'{exact}/{len(results)}':>12}"
        for _, (measure, kind, _) in ERRORS.items():
            errs = np.array(
                [error(kind, *p[measure]) for r in results for p in r["modes"][m]["pairs"]], float
            )
            errs = errs[np.isfinite(errs)]
            cell = f"{errs.mean():.1f} (p90 {np.percentile(errs, 90):.1f})" if errs.size else "-"
            line += f"{cell:>22}"
        print(line)
    reps = sum(r["truth_reps"] for r in results)
    matched = {m: sum(len(r["modes"][m]["pairs"]) for r in results) for m in modes}
    print(f"truth repetitions {reps}; matched per mode: {matched}; mean (p90) over matched repetitions")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("measures-validation"))
    p.add_argument("--modes", default="geometric,ekf,rts")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--ue-adl", type=Path, help="a UE_ADL-style folder of motion-capture trials")
    p.add_argument("--params", type=Path, default=Path(__file__).parent / "params" / "real_arms.json")
    p.add_argument("--skip-simulated", action="store_true")
    args = p.parse_args(argv)
    estimator.configure()
    modes = args.modes.split(",")
    args.out.mkdir(parents=True, exist_ok=True)
    report = {}
    if not args.skip_simulated:
        from sensors.simulate import simulate

        sim_results = []
        jobs = [(ex, s) for ex in EXERCISES for s in range(args.seeds)]
        for ex, seed in tqdm(jobs, desc="simulated", unit="session"):
            sim = simulate(seconds=args.seconds, exercise=ex, seed=seed, video=False)
            r = compare(sim.session, modes, {})
            r.update(exercise=ex, seed=seed, simulator_count=sim.repetition_count())
            sim_results.append(r)
        report["simulated"] = sim_results
        table(sim_results, modes, "simulated (reach, elbow_flexion, abduction)")
        exact = sum(r["truth_count"] == r["simulator_count"] for r in sim_results)
        print(f"the truth's own count equals the simulator's on {exact}/{len(sim_results)} sessions")
    if args.ue_adl:
        from sensors.datasets import DATASETS, mocap_trials
        from sensors.mocap import VirtualSensors, import_to_session

        params = json.loads(args.params.read_text())
        held_out = set(DATASETS["ue-adl"].validation)
        real = []
        for trial in tqdm(mocap_trials(args.ue_adl), desc="trials", unit="trial"):
            folder = args.out / "ue-adl" / trial.path.stem
            virtual = VirtualSensors(seed=0)
            import_to_session(trial.path, trial.static, trial.side, folder, virtual=virtual, overwrite=True)
            r = compare(read_session(folder), modes, params)
            r.update(trial=trial.path.stem, task=trial.task, subject=trial.subject)
            real.append(r)
        report["ue_adl"] = real
        for label, rows in (
            ("tuning subjects", [r for r in real if r["subject"] not in held_out]),
            ("validation subjects", [r for r in real if r["subject"] in held_out]),
        ):
            if rows:
                table(rows, modes, f"real arm motion (UE-ADL, virtual sensors), {label}")
    (args.out / "results.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    print(f"\nwrote {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
