"""Choose the filters' real-arm defaults on some subjects' motion capture, report them on others.

    python examples/tune_real_arms.py ../shared/data/ue-adl --out real-arms \\
        --write examples/params/real_arms.json --page docs/results/real-arms.md

Every trial of a UE_ADL-style folder (``<SUBJECT>/<SUBJECT>_static.csv`` and
``<SUBJECT><TASK><SIDE><k>.csv``) is imported with virtual sensors (``import-mocap
--virtual-sensors``: an IMU on the upper-arm cluster with 1° noise and heading drift, a camera 2 m
in front with the real lens and 1.5 px noise), once with the exact set-up and once with a realistic
one (lengths by tape measure, ±1.5 cm). The subjects named by ``--validation`` (the folder's
SOURCES.md names them: ADL004 and ADL005) are never looked at while choosing.

Choosing, on the tuning subjects' exact-set-up trials, with ``ekf``:

0. the shoulder joint's motion with the humerus (``shoulder_rhythm``): the matrix ``A`` that puts
   the truth's moving glenohumeral centre at ``A (u - u0)`` by least squares over every IMU sample
   (:func:`estimator.calibrate.rhythm.fit_shoulder_rhythm`; written to ``--write-rhythm``, the
   library's :data:`estimator.fusion.inputs.SHOULDER_RHYTHM`), used by every step below;
1. the camera's share of the heading correction (``camera_heading_gain``), the heading's starting
   uncertainty (``heading_prior_deg``), the flexion's acceleration (``q_flexion``) and the forearm's
   deviation (``deviation_std_deg``, ``deviation_time_constant``), over a small grid: among the
   settings that still follow a long session's heading drift (``DRIFT``), the setting
   whose elbow is worst against the IMU alone (``geometric``'s elbow) by the least, then the
   smallest mean wrist error against ``geometric``'s, trial by trial;
1b. the orientation's angular-acceleration density (``q_rotation``: how closely the filter's upper
   arm follows each IMU sample rather than its own constant-rate motion) over ``Q_ROTATION``, at
   step 1's winner (which the grid chose at ``START``'s value, so that the choice does not depend on
   the library's current default): the value whose elbow is worst against the IMU alone *with the
   shoulder's rhythm* (``geometric`` with it: the IMU's own elbow, the issue's target) by the least,
   to 0.1 mm, then the smallest mean wrist error against ``geometric``'s, among the values that
   follow the long session's drift at least as well as the grid's winner did (a smaller value
   smooths the upper arm more, and the heading bias then follows the drift less);
2. the model error added to the joints' reported covariances, on the errors and covariances of step
   1's winner: ``model_error_cm``, the arm's unmodelled motion, is the elbow's error beyond its
   stated uncertainty (per axis, the median over trials; the elbow gets it, and the wrist along the
   camera's ray, :func:`models.geometry.ray_point_covariance`), then ``model_error_lateral_cm``, the
   wrist's own, the value that makes the median wrist NEES per degree of freedom 1.

The settings that are not chosen here are fixed in the file: ``upper_arm_from_imu`` (the camera never
turns the upper arm), ``forearm_deviation`` and ``noise_adaptation``.
Writes ``--write`` (the parameters: the library's defaults are these, a test checks that they
agree), ``--write-rhythm`` (step 0's matrix) and ``--page`` (the results table, tuning and
validation rows apart, with the date, the commit and this command).
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

import estimator
from estimator.calibrate.rhythm import fit_shoulder_rhythm
from estimator.many import replay_many
from estimator.replay import replay
from models.camera import camera_center
from models.geometry import ray_point_covariance, ray_point_jacobian
from sensors.datasets import DATASETS, mocap_trials
from sensors.mocap import VirtualSensors, import_to_session
from sensors.session import read_session

FIXED = {"upper_arm_from_imu": True, "forearm_deviation": True, "noise_adaptation": True}
GRID = {
    "camera_heading_gain": (0.03, 0.1, 0.3, 1.0),
    "heading_prior_deg": (0.25, 0.5, 1.0),
    "q_flexion": (0.5, 3.0),
    "deviation_std_deg": (11.5, 20.0),
    "deviation_time_constant": (2.0, 10.0),
}
# the long-session heading drift a setting must still follow: a simulated 120 s reaching session
# whose IMU heading drifts 0.1 deg/s (12 deg in all), the elbow at most this fraction of geometric's
DRIFT = {"seconds": 120.0, "exercise": "reach", "heading_drift_deg_per_s": 0.1, "video": False, "seed": 0}
DRIFT_RATIO = 0.8
ZERO_MODEL_ERROR = {"model_error_cm": 0.0, "model_error_lateral_cm": 0.0}  # steps 1 and 1b: before it
# the grid's value of what step 1b chooses afterwards (the constant-rate model's value before it)
START = {"q_rotation": 5.0}
Q_ROTATION = (0.5, 1.0, 2.0, 5.0)
CONDITIONS = {"exact": {}, "realistic": {"taped_lengths_cm": 1.5}}
TASKS = {"A": "reach across", "C": "comb hair", "D": "drink", "F": "forward reach"}


def mocap_task(name: str) -> str:
    """A UE_ADL trial's task letter (``<SUBJECT><TASK><SIDE><k>``)."""
    m = re.match(r"^.+?([ACDF])[RL]\d+$", name)
    return m.group(1) if m else "?"


REPORTED = ("geometric", "geometric+rhythm", "ekf", "rts")


def import_all(root: Path, out: Path, seed: int, reuse: bool = False) -> dict:
    """``{condition: {trial: (subject, session)}}``, every trial imported with virtual sensors
    (``reuse``: read back from ``out`` where a previous run imported it)."""
    todo = [(t.subject, t.path, t.static, t.side) for t in mocap_trials(root)]
    if not todo:
        raise SystemExit(f"{root}: no <SUBJECT>/<SUBJECT>_static.csv with task trials found")
    sessions: dict = {c: {} for c in CONDITIONS}
    for (subject, path, static, side), cond in tqdm(
        list(itertools.product(todo, CONDITIONS)), desc="import", unit="trial"
    ):
        folder = out / cond / path.stem
        if not (reuse and (folder / "session.json").exists()):
            virtual = VirtualSensors(seed=seed, **CONDITIONS[cond])
            import_to_session(path, static, side, folder, virtual=virtual, overwrite=True)
        sessions[cond][path.stem] = (subject, read_session(folder))
    return sessions


def scores(sessions: list, mode) -> list[dict]:
    """Per session: elbow and wrist mean/p95 (cm) and, for a filter, at the frames with an estimate:
    the wrist's and the elbow's errors (m), covariances (m²) and estimates (m, S), and the camera's
    centre (m, S)."""
    if mode.probabilistic:
        reps = [r[0] for r in replay_many(sessions, mode)]
    else:
        reps = [replay(s, mode) for s in sessions]
    rows = []
    for s, rep in zip(sessions, reps, strict=True):
        m = rep.metrics
        row = {
            "elbow": m["elbow"]["mean_cm"],
            "wrist": m["wrist"]["mean_cm"],
            "wrist_p95": m["wrist"]["p95_cm"],
        }
        r = rep.result
        if r.wrist_cov is not None:
            t, w, tr = np.asarray(r.t), np.asarray(r.wrist), s.truth
            ok = ~np.isnan(w).any(1) & (t >= tr["t"][0]) & (t <= tr["t"][-1])
            truth = {
                j: np.stack([np.interp(t[ok], tr["t"], tr[f"{j}_{a}"]) for a in "xyz"], -1)
                for j in ("wrist", "elbow")
            }
            row["error"], row["cov"] = w[ok] - truth["wrist"], np.asarray(r.wrist_cov)[ok]
            row["wrist_at"], row["elbow_at"] = w[ok], np.asarray(r.elbow)[ok]
            row["elbow_error"], row["elbow_cov"] = (
                row["elbow_at"] - truth["elbow"],
                np.asarray(r.elbow_cov)[ok],
            )
            row["centre"] = np.asarray(camera_center(s.camera_model))
        rows.append(row)
    return rows


def nees_per_dof(row: dict, added_m: float = 0.0, elbow_m: float = 0.0) -> float:
    """The mean wrist NEES per degree of freedom with ``added_m`` (m) per axis added to the
    covariances and the elbow's ``elbow_m`` (m per axis) carried along the camera's ray, as the
    filter modes report them (:func:`models.geometry.ray_point_covariance`)."""
    if elbow_m > 0:
        extra = ray_point_covariance(row["wrist_at"], row["elbow_at"], row["centre"], elbow_m**2, added_m**2)
    else:
        extra = added_m**2 * np.eye(3)
    C = row["cov"] + np.asarray(extra)
    e = row["error"]
    return float(np.mean(np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e)) / 3.0)


def elbow_model_error_for(rows: list[dict]) -> float:
    """``model_error_cm``: the elbow's error beyond its stated uncertainty, per axis (cm, the median
    over the trials of the root of the mean squared error's excess over the stated variance)."""
    excess = [
        np.mean(np.sum(r["elbow_error"] ** 2, 1)) / 3
        - np.mean(np.trace(r["elbow_cov"], axis1=1, axis2=2)) / 3
        for r in rows
    ]
    return round(100.0 * float(np.sqrt(max(np.median(excess), 0.0))), 2)


def model_error_for(rows: list[dict], target: float = 1.0, elbow_cm: float = 0.0) -> float:
    """The wrist's own model error (cm, 0.1 mm steps; ``model_error_lateral_cm``) at which the median
    NEES/dof is ``target``, with the elbow's ``elbow_cm`` carried along the ray."""
    lo, hi = 0.0, 0.2  # m
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if np.median([nees_per_dof(r, mid, 0.01 * elbow_cm) for r in rows]) > target:
            lo = mid
        else:
            hi = mid
    return round(100.0 * hi, 2)


def along_the_ray(row: dict) -> tuple[float, float]:
    """How much of a trial's wrist error lies along the camera's ray (the share of its squared
    error), and how much of that the elbow's error explains: the wrist moved by
    :func:`models.geometry.ray_point_jacobian` times the elbow's error (along the ray, the first
    order that the reported covariance carries), as ``1 - SS(residual) / SS``."""
    d = row["wrist_at"] - row["centre"]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    J = np.asarray(ray_point_jacobian(row["wrist_at"], row["elbow_at"], row["centre"]))
    along = np.einsum("ni,ni->n", row["error"], d)
    moved = np.einsum("ni,nij,nj->n", d, J, row["elbow_error"])
    share = float(np.sum(along**2) / np.sum(row["error"] ** 2))
    return share, float(1.0 - np.sum((along - moved) ** 2) / np.sum(along**2))


def summary(rows: list[dict], geo: list[dict]) -> dict:
    def mean(key, rs):
        return float(np.mean([r[key] for r in rs]))

    out = {k: mean(k, rows) for k in ("elbow", "wrist", "wrist_p95")}
    out["x_wrist"] = float(np.mean([r["wrist"] / g["wrist"] for r, g in zip(rows, geo, strict=True)]))
    out["x_p95"] = float(np.mean([r["wrist_p95"] / g["wrist_p95"] for r, g in zip(rows, geo, strict=True)]))
    d = [r["elbow"] - g["elbow"] for r, g in zip(rows, geo, strict=True)]
    out["elbow_worse"] = int(sum(x > 0 for x in d))
    out["elbow_worst_cm"] = float(max(d))
    out["wrist_10pc_worse"] = int(sum(r["wrist"] > 1.1 * g["wrist"] for r, g in zip(rows, geo, strict=True)))
    if "cov" in rows[0]:
        nees = [nees_per_dof(r) for r in rows]
        out["nees_median"], out["nees_min"], out["nees_max"] = (
            float(np.median(nees)),
            float(min(nees)),
            float(max(nees)),
        )
        out["nees_in_band"] = int(sum(0.5 <= x <= 2.0 for x in nees))
        out["rows_nees"] = nees
        out["along"] = [along_the_ray(r) for r in rows]
    out["trials"] = len(rows)
    out["rows_elbow"] = [r["elbow"] for r in rows]
    out["rows_wrist"] = [r["wrist"] for r in rows]
    out["rows_x"] = [r["wrist"] / g["wrist"] for r, g in zip(rows, geo, strict=True)]
    return out


def best_common_scale(nees: list[float]) -> tuple[float, int]:
    """The factor c on every trial's covariance that puts the most trials' NEES/dof (which goes as
    1 / c) within [0.5, 2], and how many it puts there: a spread (max / min) above 4 leaves some
    trial out whatever the factor."""
    best = (1.0, 0)
    for c in sorted({x / 2.0 for x in nees} | {x / 0.5 for x in nees} | {1.0}):
        n = sum(0.5 <= x / c <= 2.0 for x in nees)
        if n > best[1]:
            best = (c, n)
    return best


RHYTHM_SCALES = (0.5, 1.0)


def rhythm_across_subjects(named: dict, split: dict) -> list[tuple]:
    """The shoulder's rhythm on subjects it was not fitted on (``geometric`` with it, so that
    nothing else changes): fitted on all but one tuning subject and scored on that one, each in
    turn, and fitted on the tuning subjects and scored on the validation ones, at each of
    :data:`RHYTHM_SCALES` of its size. Rows ``(fitted on, scored on, scale, wrist ratios to
    geometric's, elbow differences to geometric's (cm))``; ``named``: ``{trial: (subject, session)}``."""

    subjects = sorted({named[n][0] for n in split["tuning"]})
    tuning = split["tuning"]
    folds = [  # (fitted on, scored on): each tuning subject in turn, then the validation subjects
        ([n for n in tuning if named[n][0] != held], [n for n in tuning if named[n][0] == held])
        for held in subjects
    ] + [(tuning, split["validation"])]
    ratios = {scale: [([], []) for _ in folds] for scale in RHYTHM_SCALES}
    for k, (fit_names, test_names) in enumerate(folds):  # one fit and one geometric run per fold
        spec = fit_shoulder_rhythm([named[n][1] for n in fit_names]).spec()
        test = [named[n][1] for n in test_names]
        geo = scores(test, estimator.get_mode("geometric"))
        for scale in RHYTHM_SCALES:
            sized = {**spec, "matrix": (scale * np.asarray(spec["matrix"])).tolist()}
            moved = scores(test, estimator.get_mode("geometric", shoulder_rhythm=sized))
            ratios[scale][k][0].extend(m["wrist"] / g["wrist"] for m, g in zip(moved, geo, strict=True))
            ratios[scale][k][1].extend(m["elbow"] - g["elbow"] for m, g in zip(moved, geo, strict=True))
    out = []
    for scale, per_fold in ratios.items():
        held_x = [v for x, _ in per_fold[:-1] for v in x]
        held_d = [v for _, d in per_fold[:-1] for v in d]
        out.append(("the other tuning subjects", "each tuning subject", scale, held_x, held_d))
        out.append(("the tuning subjects", "the validation subjects", scale, *per_fold[-1]))
    return out


def drift_case():
    """The simulated long session (``DRIFT``, on the model's arm: the drift alone) and a function
    of a filter's settings giving its elbow over ``geometric``'s there, the shoulder fixed."""
    from sensors.simulate import IDEAL_ARM, simulate

    drift = simulate(**DRIFT, **IDEAL_ARM).session
    geo = replay(drift, "geometric").metrics["elbow"]["mean_cm"]

    def ratio(**settings) -> float:
        mode = estimator.get_mode("ekf", **settings, shoulder_rhythm=False)
        return replay(drift, mode).metrics["elbow"]["mean_cm"] / geo

    return ratio


def choose(tuning: list, geo: list, rhythm, drift_ratio) -> tuple[dict, list]:
    """The grid's winner on the tuning sessions (see the module docstring) with the shoulder's
    ``rhythm`` (3x3, m) and the candidates' scores. A setting that does not follow the simulated
    long-session drift (``drift_ratio``, :func:`drift_case`) is not eligible."""
    table = []
    for values in tqdm(list(itertools.product(*GRID.values())), desc="grid", unit="setting"):
        setting = dict(zip(GRID, values, strict=True))
        kw = {**FIXED, **START, **setting, **ZERO_MODEL_ERROR}
        rows = scores(tuning, estimator.get_mode("ekf", **kw, shoulder_rhythm=rhythm))
        s = summary(rows, geo)
        s["drift_ratio"] = drift_ratio(**kw)
        table.append((setting, s, rows))
    eligible = [c for c in table if c[1]["drift_ratio"] <= DRIFT_RATIO]
    if not eligible:
        best = min(c[1]["drift_ratio"] for c in table)
        print(
            f"no setting follows the drift to {DRIFT_RATIO:g}x geometric's elbow (the best: {best:.2f}x); "
            "choosing among all of them",
            file=sys.stderr,
        )
        eligible = table
    best = min(eligible, key=lambda c: (round(max(0.0, c[1]["elbow_worst_cm"]), 2), c[1]["x_wrist"]))
    return best, table


def choose_rotation(
    tuning: list, geo: list, moving: list, setting: dict, rhythm, drift_ratio, drift_bar: float
) -> tuple[tuple, list]:
    """Step 1b: ``q_rotation`` over ``Q_ROTATION`` at the grid's winner ``setting``; ``moving``:
    the scores of ``geometric`` with the ``rhythm`` (the IMU alone); ``drift_bar``: the grid
    winner's ``drift_ratio`` (:func:`drift_case`), which an eligible value must not exceed. Returns
    the winner and the candidates, each ``(value, summary, rows)`` (the summary's
    ``imu_worst_cm``, ``imu_worse``: the elbow against the IMU alone, worst trial and count;
    ``drift_ratio`` as in the grid)."""
    table = []
    for q in tqdm(Q_ROTATION, desc="q_rotation", unit="value"):
        kw = {**FIXED, **setting, **ZERO_MODEL_ERROR, "q_rotation": q}
        rows = scores(tuning, estimator.get_mode("ekf", **kw, shoulder_rhythm=rhythm))
        s = summary(rows, geo)
        d = [r["elbow"] - m["elbow"] for r, m in zip(rows, moving, strict=True)]
        s["imu_worst_cm"], s["imu_worse"] = float(max(d)), int(sum(x > 0 for x in d))
        s["drift_ratio"] = drift_ratio(**kw)
        table.append((q, s, rows))
    eligible = [c for c in table if c[1]["drift_ratio"] <= drift_bar + 1e-9]
    best = min(eligible, key=lambda c: (round(max(0.0, c[1]["imu_worst_cm"]), 2), c[1]["x_wrist"]))
    return best, table


def commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "-uno"], capture_output=True, text=True
        ).stdout
        return out.stdout.strip() + (" (with uncommitted changes)" if dirty.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def page(params, results, grid, subjects, command, tasks, fit, rotation=(), names=None, across=()) -> str:
    """The results page; ``tasks``: ``{data: {task: [row indices]}}``; ``rotation``: step 1b's
    candidates (:func:`choose_rotation`); ``names``: ``{data: [trial]}`` in the rows' order;
    ``across``: :func:`rhythm_across_subjects`' rows."""
    tuning, validation = subjects
    lines = [
        "# Real arms: the defaults and how they hold",
        "",
        f"Generated {datetime.date.today().isoformat()} at commit `{commit()}` by",
        "",
        f"    {command}",
        "",
        "Real arm motion (UE_ADL motion capture; virtual IMU and camera synthesised from the markers, as",
        "`armtrack import-mocap --virtual-sensors` makes them). The filters' defaults were chosen on the",
        f"**tuning** subjects ({', '.join(tuning)}) and are reported on the **validation** subjects",
        f"({', '.join(validation)}), which the choice never saw. *exact*: the set-up as measured;",
        "*realistic*: lengths by tape measure (±1.5 cm). Errors in cm: per trial mean and p95, averaged",
        "over trials; x geometric: the ratio to the paper's rule (`geometric`), trial by trial, averaged;",
        "elbow > IMU: trials where the elbow is worse than the IMU alone gives it (`geometric`'s elbow),",
        "and by how much at worst; NEES: the wrist's normalised estimation error squared per degree of",
        "freedom (1 when the reported uncertainty is right), median and range over trials.",
        "",
        "The defaults (`examples/params/real_arms.json`, the library's own values):",
        "",
        "```json",
        json.dumps(params, indent=2),
        "```",
        "",
        "`shoulder_rhythm: true` is the shoulder joint moving with the humerus direction u the IMU",
        "gives, at `A (u - u0)` from where it was at the first sample (`models.arm`), with A fitted",
        f"by least squares on the tuning subjects' {fit.sessions} trials ({fit.samples} IMU samples; the",
        f"truth's joint {fit.rms_before_cm:.2f} cm RMS from S's origin, {fit.rms_after_cm:.2f} cm from"
        " A (u - u0);",
        "`examples/params/shoulder_rhythm.json`, `estimator.fusion.inputs.SHOULDER_RHYTHM`; rows S's x",
        "forward, y towards the other shoulder, z up; m per unit of u):",
        "",
        "```json",
        json.dumps(fit.spec()),
        "```",
        "",
        "(`lower`, `upper`: each component of u is held to the range the trials covered, so the",
        "rhythm is not extrapolated beyond the directions it was fitted on.)",
        "",
        "`geometric` is the paper's rule (the fixed shoulder); `geometric+rhythm` the same rule with the",
        "moving shoulder, i.e. what the rhythm alone does. elbow > IMU counts trials against the IMU",
        "alone with the fixed shoulder (`geometric`'s elbow), and, after the semicolon, against the",
        "IMU alone with the moving shoulder.",
        "",
        "| data | set-up | mode | trials | elbow | wrist | wrist p95 | x geometric (mean / p95) "
        "| elbow > IMU | wrist >10 % worse | NEES/dof |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (data, cond, mode), s in results.items():
        nees = (
            f"{s['nees_median']:.2f} ({s['nees_min']:.2f}–{s['nees_max']:.2f}), "
            f"{s['nees_in_band']} in [0.5, 2]"
            if "nees_median" in s
            else ""
        )
        ratio = "1" if mode == "geometric" else f"{s['x_wrist']:.2f}x / {s['x_p95']:.2f}x"
        moving = s["imu_rhythm_worse"]
        worse = (
            ""
            if mode == "geometric"
            else f"{s['elbow_worse']} (+{max(0.0, s['elbow_worst_cm']):.2f}); "
            f"{sum(d > 0 for d in moving)} (+{max(0.0, max(moving)):.2f})"
        )
        bad = "" if mode == "geometric" else str(s["wrist_10pc_worse"])
        lines.append(
            f"| {data} | {cond} | {mode} | {s['trials']} | {s['elbow']:.2f} | {s['wrist']:.2f} | "
            f"{s['wrist_p95']:.2f} | {ratio} | {worse} | {bad} | {nees} |"
        )
    if names is not None:
        lines += _in_the_way(results, names, across)
    lines += [
        "",
        "What stands in the way of the wrist's gain over the paper's rule, per task (exact set-up, `rts`):",
        "the share of the wrist's squared error that lies along the camera's ray, and how much of that",
        "the elbow's error explains (the wrist moves along the ray by `n·δ / n·d` for an elbow error δ,",
        "n the forearm's direction, d the ray's; 1 - residual / total, median over the task's trials;",
        "below 0 where that first-order motion overshoots: rays that graze the sphere, near the face).",
        "Where the elbow explains it, the filters' wrist is the IMU's elbow error carried along the ray,",
        "as `geometric`'s is: no camera model moves it, only a better elbow (a shoulder target, a",
        "shoulder that the IMU holds in place).",
        "",
        "| data | task | trials | rts wrist | x geometric | along the ray | explained by the elbow |",
        "|---|---|---|---|---|---|---|",
    ]
    for (data, cond, mode), s in results.items():
        if mode != "rts" or cond != "exact":
            continue
        for task, idx in tasks[data].items():
            share = np.median([s["along"][i][0] for i in idx])
            explained = np.median([s["along"][i][1] for i in idx])
            wrist = np.mean([s["rows_wrist"][i] for i in idx])
            ratio = np.mean([s["rows_x"][i] for i in idx])
            lines.append(
                f"| {data} | {task} | {len(idx)} | {wrist:.2f} | {ratio:.2f}x | {100 * share:.0f} % | "
                f"{100 * explained:.0f} % |"
            )
    lines += [
        "",
        "The grid (tuning subjects, exact set-up, `ekf`, before the model error). drift: the elbow",
        f"against `geometric`'s on a simulated {DRIFT['seconds']:g} s session (the ideal arm) whose",
        f"IMU heading drifts {DRIFT['heading_drift_deg_per_s']:g} deg/s; a setting above",
        f"{DRIFT_RATIO:g} is not eligible"
        + (
            "."
            if any(c[1]["drift_ratio"] <= DRIFT_RATIO for c in grid)
            else f", but none reached it (the best: {min(c[1]['drift_ratio'] for c in grid):.2f}), so the"
            " choice was made among all of them: the defaults follow such a drift only a little."
        ),
        "",
        "| " + " | ".join(GRID) + " | elbow | wrist | x geometric | elbow > IMU (worst) | drift |",
        "|" + "---|" * (len(GRID) + 5),
    ]
    for setting, s, _ in grid:
        lines.append(
            "| "
            + " | ".join(f"{v:g}" for v in setting.values())
            + f" | {s['elbow']:.2f} | {s['wrist']:.2f} | {s['x_wrist']:.3f} | {s['elbow_worse']}"
            f" (+{max(0.0, s['elbow_worst_cm']):.2f}) | {s['drift_ratio']:.2f} |"
        )
    if rotation:
        lines += [
            "",
            f"Then `q_rotation` (rad²/s³; the grid's was {START['q_rotation']:g}), at the grid's winner",
            "(tuning subjects, exact set-up, `ekf`, before the model error): how closely the filter's",
            "upper arm follows each IMU sample rather than its own constant-rate motion. Chosen by the",
            "elbow's worst trial against the IMU alone with the shoulder's rhythm (`geometric+rhythm`'s",
            "elbow), to 0.1 mm, then the wrist against `geometric`'s, among the values whose drift (as",
            "in the grid) is no higher than the grid's winner's: a smaller value smooths the upper arm",
            "more and the heading bias then follows the drift less.",
            "",
            "| q_rotation | elbow | wrist | x geometric (mean / p95) | elbow > IMU with the rhythm (worst) "
            "| drift |",
            "|---|---|---|---|---|---|",
        ]
        for q, s, _ in rotation:
            lines.append(
                f"| {q:g} | {s['elbow']:.2f} | {s['wrist']:.2f} | {s['x_wrist']:.3f} / {s['x_p95']:.3f} "
                f"| {s['imu_worse']} (+{max(0.0, s['imu_worst_cm']):.3f}) | {s['drift_ratio']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def _in_the_way(results, names, across) -> list[str]:
    """The page's section on the per-trial targets that are missed: which trials, the rhythm on
    subjects it was not fitted on, and the NEES's spread."""
    geo = results[("validation", "exact", "geometric")]
    moved = results[("validation", "exact", "geometric+rhythm")]
    filters = {m: results[("validation", "exact", m)] for m in ("ekf", "rts")}
    lines = [
        "",
        "What stands in the way of the per-trial targets (no trial's wrist more than 10 % worse than",
        "`geometric`'s, the elbow no worse than the IMU alone's, the NEES/dof within [0.5, 2] on every",
        "trial). The validation trials (exact set-up) on which `ekf` or `rts` misses one of the first",
        "two, with the IMU alone's elbow (`geometric`: the fixed shoulder) and the rhythm's",
        "(`geometric+rhythm`):",
        "",
        "| trial | elbow: geometric / geometric+rhythm / ekf / rts "
        "| wrist x geometric: geometric+rhythm / ekf / rts |",
        "|---|---|---|",
    ]
    missed = both = 0
    for i, name in enumerate(names["validation"]):
        g = geo["rows_elbow"][i]
        if not any(f["rows_x"][i] > 1.1 or f["rows_elbow"][i] > g for f in filters.values()):
            continue
        missed += 1
        both += moved["rows_x"][i] > 1.1 or moved["rows_elbow"][i] > g
        elbows = " / ".join(f"{r['rows_elbow'][i]:.2f}" for r in (geo, moved, *filters.values()))
        ratios = " / ".join(f"{r['rows_x'][i]:.2f}x" for r in (moved, *filters.values()))
        lines.append(f"| {name} | {elbows} | {ratios} |")
    lines += [
        "",
        f"On {both} of these {missed} the rhythm alone (`geometric+rhythm`) misses as well: there the",
        "subject's shoulder stayed closer to where the fixed shoulder has it than to where the rhythm,",
        "fitted on other subjects, moves it. How the rhythm holds on subjects it was not fitted on",
        "(`geometric` with it, exact set-up; size: the fitted matrix scaled by this factor):",
        "",
        "| rhythm fitted on | scored on | size | trials | wrist x geometric (mean / worst) "
        "| >10 % worse | elbow > IMU alone (worst) |",
        "|---|---|---|---|---|---|---|",
    ]
    for fitted_on, scored_on, scale, x, d in across:
        lines.append(
            f"| {fitted_on} | {scored_on} | {scale:g} | {len(x)} | {np.mean(x):.2f}x / {max(x):.2f}x "
            f"| {sum(v > 1.1 for v in x)} | {sum(v > 0 for v in d)} (+{max(0.0, max(d)):.2f}) |"
        )
    lines += [
        "",
        "The NEES/dof's spread over trials (max / min): one factor on every trial's covariance moves all",
        "of them together, so a spread above 4 leaves some trial outside [0.5, 2] whatever the factor;",
        "the most trials one factor puts there:",
        "",
        "| data | set-up | mode | trials | NEES/dof spread | in [0.5, 2] now "
        "| at best, one factor (the factor) |",
        "|---|---|---|---|---|---|---|",
    ]
    for (data, cond, mode), s in results.items():
        if "rows_nees" not in s:
            continue
        nees = s["rows_nees"]
        c, n = best_common_scale(nees)
        lines.append(
            f"| {data} | {cond} | {mode} | {len(nees)} | {max(nees) / min(nees):.1f} | {s['nees_in_band']} "
            f"| {n} ({c:.2f}) |"
        )
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path)
    p.add_argument("--out", type=Path, default=Path("real-arms"), help="where the imported sessions go")
    p.add_argument(
        "--validation",
        default=",".join(DATASETS["ue-adl"].validation),
        help="the subjects never tuned on (default: the data set's validation subjects)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reuse", action="store_true", help="read the sessions already imported under --out")
    p.add_argument("--write", type=Path, help="write the chosen parameters (JSON) here")
    p.add_argument("--write-rhythm", type=Path, help="write the shoulder's fitted rhythm (JSON) here")
    p.add_argument("--page", type=Path, help="write the results page (Markdown) here")
    args = p.parse_args(argv)
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])])
    estimator.configure()
    held_out = set(args.validation.split(","))
    sessions = import_all(args.root, args.out, args.seed, args.reuse)
    subjects = sorted({subj for subj, _ in sessions["exact"].values()})
    if not held_out <= set(subjects):
        raise SystemExit(f"--validation {args.validation}: not all of them are in {args.root}")
    split = {
        "tuning": [k for k, (subj, _) in sessions["exact"].items() if subj not in held_out],
        "validation": [k for k, (subj, _) in sessions["exact"].items() if subj in held_out],
    }
    tuning = [sessions["exact"][k][1] for k in split["tuning"]]
    tasks = {data: {} for data in split}  # the trials of each task (the name's task letter)
    for data, names in split.items():
        for i, name in enumerate(names):
            tasks[data].setdefault(TASKS.get(mocap_task(name), mocap_task(name)), []).append(i)
    geo = scores(tuning, estimator.get_mode("geometric"))
    fit = fit_shoulder_rhythm(tuning)
    rhythm = fit.spec()
    print(
        f"shoulder rhythm ({fit.sessions} trials, {fit.samples} samples): the joint "
        f"{fit.rms_before_cm:.2f} cm RMS from S's origin, {fit.rms_after_cm:.2f} cm from A (u - u0); "
        f"A = {json.dumps(rhythm['matrix'])}, held to u in {rhythm['lower']} .. {rhythm['upper']}"
    )
    drift_ratio = drift_case()
    (setting, won, rows), grid = choose(tuning, geo, rhythm, drift_ratio)
    moving = scores(tuning, estimator.get_mode("geometric", shoulder_rhythm=rhythm))
    (q_rotation, _, rows), rotation = choose_rotation(
        tuning, geo, moving, setting, rhythm, drift_ratio, won["drift_ratio"]
    )
    setting = {**setting, "q_rotation": q_rotation}
    elbow_cm = elbow_model_error_for(rows)
    params = {
        **FIXED,
        **setting,
        "model_error_cm": elbow_cm,
        "model_error_lateral_cm": model_error_for(rows, elbow_cm=elbow_cm),
        "shoulder_rhythm": True,
    }
    print("chosen:", json.dumps(params))
    fitted = {**params, "shoulder_rhythm": rhythm}  # the library's True is this matrix once written
    results = {}
    for data, cond in itertools.product(split, CONDITIONS):
        group = [sessions[cond][k][1] for k in split[data]]
        geo_rows = scores(group, estimator.get_mode("geometric"))
        # the IMU alone with the moving joint: geometric's elbow with the rhythm
        moving_rows = scores(group, estimator.get_mode("geometric", shoulder_rhythm=rhythm))
        for mode in REPORTED:
            if mode == "geometric":
                rows = geo_rows
            elif mode == "geometric+rhythm":
                rows = moving_rows
            else:
                rows = scores(group, estimator.get_mode(mode, **fitted))
            results[(data, cond, mode)] = summary(rows, geo_rows)
            results[(data, cond, mode)]["imu_rhythm_worse"] = [
                r["elbow"] - g["elbow"] for r, g in zip(rows, moving_rows, strict=True)
            ]
            s = results[(data, cond, mode)]
            print(
                f"{data:<11}{cond:<10}{mode:<10} elbow {s['elbow']:.2f} wrist {s['wrist']:.2f} "
                f"p95 {s['wrist_p95']:.2f} x {s['x_wrist']:.3f}/{s['x_p95']:.3f} "
                f"elbow worse {s['elbow_worse']} (+{s['elbow_worst_cm']:.2f})"
                + (f" NEES {s['nees_median']:.2f}" if "nees_median" in s else "")
            )
    across = rhythm_across_subjects(sessions["exact"], split)
    for fitted_on, scored_on, scale, x, _ in across:
        print(
            f"rhythm x{scale:g} fitted on {fitted_on}, scored on {scored_on}: wrist x geometric "
            f"{np.mean(x):.3f} (worst {max(x):.2f}), {sum(v > 1.1 for v in x)} >10 % worse"
        )
    if args.write:
        args.write.write_text(json.dumps(params, indent=2) + "\n")
    if args.write_rhythm:
        args.write_rhythm.write_text(
            json.dumps(
                {
                    **rhythm,
                    "trials": fit.sessions,
                    "samples": fit.samples,
                    "rms_fixed_cm": round(fit.rms_before_cm, 2),
                    "rms_moving_cm": round(fit.rms_after_cm, 2),
                },
                indent=2,
            )
            + "\n"
        )
    if args.page:
        held = sorted(held_out)
        args.page.write_text(
            page(
                params,
                results,
                grid,
                ([s for s in subjects if s not in held_out], held),
                command,
                tasks,
                fit,
                rotation,
                split,
                across,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
