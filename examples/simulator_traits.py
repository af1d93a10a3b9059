"""The real arm's traits that the 4-DOF model leaves out, measured on real motion beside the simulator's.

    python examples/simulator_traits.py ../shared/data/ue-adl [--subjects ADL001,ADL002,ADL003]
        [--seeds 3] [--ideal-arm] [--errors [--real-page docs/results/real-arms.md]]

Per trial of the motion-capture folder (the dataset's tuning subjects unless ``--subjects``) and per
simulated session (every exercise but ``calibration``, 20 s, ``--seeds`` seeds, the simulator's
defaults or ``--ideal-arm``), in the frame the IMU gives the filters (the virtual IMU's axes on the
upper-arm cluster; the simulator's sensor with its mounting):

- *out of plane*: the forearm's angle out of the sensor's flexion plane (deg), the median's size
  (a carrying angle, or a strap turned about the humerus) and its spread within the trial (std);
- *shoulder*: the joint centre's distance from its mean place (cm), RMS and largest.

The simulator's defaults (``sensors.simulate.REAL_ARM``) are set from the real rows' medians.

``--errors`` also replays every simulated session with ``geometric``, ``ekf`` and ``rts`` (each with
its defaults) and prints their mean elbow and wrist errors (cm), over the rehabilitation exercises
and with ``extremes`` (the model's edges, not an exercise) as well; with ``--real-page`` (the page
``examples/tune_real_arms.py`` writes) beside the real arms' errors and the simulator's ratio to them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sensors.datasets import DATASETS, mocap_trials
from sensors.mocap import import_trial
from sensors.mocap.virtual import sensor_axes
from sensors.simulate import EXERCISES, IDEAL_ARM, REAL_ARM, simulate

MODES = ("geometric", "ekf", "rts")


def traits(R_SM, shoulder, elbow, wrist) -> dict:
    """One trial's traits (see the module docstring) from the sensor's orientation ``R_SM`` (T, 3, 3)
    and the joints (T, 3) in S; rows with a NaN are left out."""
    ok = ~(
        np.isnan(R_SM).any((1, 2))
        | np.isnan(shoulder).any(1)
        | np.isnan(elbow).any(1)
        | np.isnan(wrist).any(1)
    )
    R_SM, shoulder, elbow, wrist = R_SM[ok], shoulder[ok], elbow[ok], wrist[ok]
    f = wrist - elbow
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    out_of_plane = np.degrees(np.arcsin(np.clip(np.einsum("ti,ti->t", R_SM[:, :, 1], f), -1.0, 1.0)))
    moved = 100 * np.linalg.norm(shoulder - shoulder.mean(0), axis=1)
    return {
        "out_of_plane_deg": float(abs(np.median(out_of_plane))),
        "out_of_plane_std_deg": float(out_of_plane.std()),
        "shoulder_rms_cm": float(np.sqrt(np.mean(moved**2))),
        "shoulder_max_cm": float(moved.max()),
    }


def real_traits(root: Path, subjects: list[str]) -> dict[str, dict]:
    rows = {}
    for trial in mocap_trials(root):
        if trial.subject not in subjects:
            continue
        imported = import_trial(trial.path, trial.static, trial.side)
        R = imported.fits["upper_arm"].R @ sensor_axes(imported, "epicondyles")
        rows[trial.path.stem] = traits(R, imported.shoulder, imported.elbow, imported.wrist)
    return rows


def simulations(seeds: int, overrides: dict):
    """Every exercise but ``calibration``, 20 s, seeds 0 to ``seeds - 1``: ``(name, Simulation)``."""
    for exercise in EXERCISES:
        if exercise == "calibration":
            continue
        for seed in range(seeds):
            yield (
                f"{exercise} seed {seed}",
                simulate(seed=seed, exercise=exercise, video=False, seconds=20.0, **overrides),
            )


def simulated_traits(sims) -> dict[str, dict]:
    rows = {}
    for name, sim in sims:
        truth = sim.session.truth
        joints = [truth.stack(*(f"{j}_{a}" for a in "xyz")) for j in ("shoulder", "elbow", "wrist")]
        t = np.asarray(truth["t"])
        R = (sim.R_true @ (np.eye(3) if sim.mounting is None else sim.mounting))[
            np.clip(np.searchsorted(sim.imu_t, t), 0, len(sim.imu_t) - 1)
        ]
        rows[name] = traits(R, *joints)
    return rows


def simulated_errors(sims) -> dict[str, dict[str, tuple[float, float]]]:
    """Per session, per mode of ``MODES`` (its defaults): the mean elbow and wrist error (cm)."""
    from estimator import replay

    rows = {}
    for name, sim in sims:
        metrics = {mode: replay(sim.session, mode).metrics for mode in MODES}
        rows[name] = {m: (v["elbow"]["mean_cm"], v["wrist"]["mean_cm"]) for m, v in metrics.items()}
    return rows


def real_errors(page: Path) -> dict[tuple[str, str], tuple[float, float]]:
    """``(data, mode) -> (elbow, wrist)`` of the exact set-up's rows in the real-arms page's first
    table (``| data | set-up | mode | trials | elbow | wrist | ...``, eleven columns)."""
    rows = {}
    for line in page.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 11 and cells[1] == "exact" and cells[2] in MODES:
            try:
                rows.setdefault((cells[0], cells[2]), (float(cells[4]), float(cells[5])))
            except ValueError:
                continue
    if not rows:
        raise SystemExit(f"{page}: no row of the exact set-up's {', '.join(MODES)}")
    return rows


def error_table(rows: dict[str, dict], real: dict | None) -> list[str]:
    """Mean over the sessions, the rehabilitation exercises and with ``extremes``; with ``real``, the
    ratio of each to each real data set's (tuning, validation) elbow / wrist."""
    groups = {
        "the exercises": [r for name, r in rows.items() if not name.startswith("extremes")],
        "with extremes": list(rows.values()),
    }
    datas = sorted({d for d, _ in real}) if real else []
    out = [
        "| simulated sessions | n | mode | elbow | wrist | x geometric |"
        + "".join(f" x {d} (elbow / wrist) |" for d in datas),
        "|---|---|---|---|---|---|" + "---|" * len(datas),
    ]
    for title, group in groups.items():
        mean = {m: np.mean([r[m] for r in group], axis=0) for m in MODES}
        for m in MODES:
            ratios = "".join(
                f" {mean[m][0] / real[(d, m)][0]:.2f} / {mean[m][1] / real[(d, m)][1]:.2f} |" for d in datas
            )
            out.append(
                f"| {title} | {len(group)} | {m} | {mean[m][0]:.2f} | {mean[m][1]:.2f} | "
                f"{mean[m][1] / mean['geometric'][1]:.2f}x |{ratios}"
            )
    if real:
        out += ["", "| real arms, exact set-up | mode | elbow | wrist |", "|---|---|---|---|"]
        out += [f"| {d} | {m} | {e:.2f} | {w:.2f} |" for (d, m), (e, w) in sorted(real.items())]
    return out


def table(title: str, rows: dict[str, dict]) -> list[str]:
    keys = list(next(iter(rows.values())))
    a = np.array([[r[k] for k in keys] for r in rows.values()])
    lo, med, hi = np.percentile(a, [10, 50, 90], axis=0)
    return [
        f"| {title} | {len(rows)} | "
        + " | ".join(f"{m:.1f} ({x:.1f}-{y:.1f})" for m, x, y in zip(med, lo, hi, strict=True))
        + " |"
    ]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path, help="a motion-capture folder (../shared/data/ue-adl)")
    p.add_argument("--subjects", default=",".join(DATASETS["ue-adl"].tuning))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--ideal-arm", action="store_true", help="the simulator without the real arm's traits")
    p.add_argument("--per-trial", action="store_true")
    p.add_argument("--errors", action="store_true", help="also each mode's errors on the simulated sessions")
    p.add_argument("--real-page", type=Path, help="with --errors: the real-arms page to compare them with")
    args = p.parse_args(argv)
    page = real_errors(args.real_page) if args.real_page else None  # a bad page fails before the work
    real = real_traits(args.root, args.subjects.split(","))
    if not real:
        raise SystemExit(f"{args.root}: no trial of {args.subjects}")
    sims = list(simulations(args.seeds, IDEAL_ARM if args.ideal_arm else REAL_ARM))
    sim = simulated_traits(sims)
    print("median (10th-90th percentile) over trials\n")
    print("| data | trials | out of plane (deg) | its std (deg) | shoulder RMS (cm) | shoulder max (cm) |")
    print("|---|---|---|---|---|---|")
    print("\n".join(table(f"real, {args.subjects}", real)))
    print("\n".join(table("simulator, ideal arm" if args.ideal_arm else "simulator, defaults", sim)))
    if args.per_trial:
        for name, r in {**real, **sim}.items():
            print(name, " ".join(f"{v:.1f}" for v in r.values()))
    if args.errors:
        errors = simulated_errors(sims)
        print("\nmean error (cm) of each mode with its defaults\n")
        print("\n".join(error_table(errors, page)))
        if args.per_trial:
            for name, r in errors.items():
                print(name, " ".join(f"{m} {e:.2f} {w:.2f}" for m, (e, w) in r.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
