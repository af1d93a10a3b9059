"""Orientation from raw IMU data on the BROAD benchmark, beside the published VQF filter.

    pip install -e '.[broad]'          # h5py, to read the benchmark's HDF5 files
    python examples/orientation_broad.py --broad ../shared/data/broad [--trials 02,07] [--json out.json]

For every trial (HDF5 file) in the folder: armtrack's orientation estimator (``estimator.core.orientation``;
9D with the magnetometer, 6D without; forward-filtered, which is causal, and RTS-smoothed) and its
total / heading / inclination RMSE (degrees, on the trial's ``movement`` samples, BROAD's
definitions) beside VQF's from the folder's SOURCES.md, with the ratios the project's targets are
stated in: inclination <= 1.25x VQF's on every trial, 9D total <= 1.5x, smoothed better than VQF on
the mean. A 6D estimate has no absolute heading: only its inclination is compared. Each trial's
role comes from SOURCES.md: the tuning trials (the parameters were chosen on them) and the
validation trials (never used to choose anything), summarised separately.

SOURCES.md's VQF figures are offline VQF's (it uses the whole recording, as ``--smooth`` does). With
the ``vqf`` package installed (the ``broad`` extra) the script also runs VQF's causal filter on the
same samples, so that the causal estimate is compared with a causal one as well ("causal x" columns:
armtrack's filtered 9D total and inclination over causal VQF's).

``--gyro-delay`` (s, default 0.0035: one sample) is this IMU's: its gyroscope samples lag its
accelerometer's and the optical reference. It was measured on trial 07 (fast rotation, where timing
dominates the error: 0 / 1.75 / 3.5 / 5.25 ms gave a filtered 9D inclination RMSE of
1.63 / 1.02 / 0.53 / 0.64 deg with the default parameters) and is held for every trial.
``--mag-delay`` (s, default 0.0157: 4.5 samples) is this IMU's magnetometer's lag: on every tuning
trial its field, turned into the reference frame by the optical truth, scatters least when read 4-5
samples late (docs/concepts/orientation.md). It too is held for every trial.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def vqf_reference(folder: Path) -> dict[str, dict[str, float]]:
    """VQF's RMSE per trial from the tables in SOURCES.md (degrees), and each trial's role: the
    table after the "Validation trials" heading holds the trials no parameter may be chosen on
    (``"validation"``), the one before it the tuning trials (``"tuning"``)."""
    text = (folder / "SOURCES.md").read_text(encoding="utf-8")
    split = text.find("Validation trials")
    out = {}
    for m in re.finditer(r"^\|\s*(\d\d_[\w]+)\s*\|([^\n]+)\|\s*$", text, re.M):
        values = [float(v) for v in m.group(2).split("|")]
        out[m.group(1)] = dict(
            zip(("total", "heading", "inclination", "inclination_6d"), values, strict=True)
        )
        out[m.group(1)]["role"] = "validation" if 0 <= split < m.start() else "tuning"
    if not out:
        raise SystemExit(f"{folder / 'SOURCES.md'}: no table of VQF results found")
    return out


def causal_vqf(t, gyr, acc, mag):
    """VQF's causal 9D and 6D quaternions (``[w, x, y, z]``, sensor in ENU) on the same samples, with
    its default parameters; None where the ``vqf`` package is not installed."""
    try:
        from vqf import VQF
    except ImportError:
        return None
    c = np.ascontiguousarray
    out = VQF(float(np.median(np.diff(t)))).updateBatch(c(gyr, float), c(acc, float), c(mag, float))
    return out["quat9D"], out["quat6D"]


def read_trial(path: Path):
    try:
        import h5py
    except ImportError:
        raise SystemExit("reading BROAD's HDF5 files needs h5py: pip install -e '.[broad]'") from None
    with h5py.File(path, "r") as f:
        rate = float(f.attrs["sampling_rate"])
        data = {k: np.asarray(f[k]) for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement")}
    t = np.arange(len(data["imu_gyr"])) / rate
    return t, data


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--broad", type=Path, default=ROOT.parent / "shared" / "data" / "broad")
    ap.add_argument("--trials", help="comma-separated trial numbers (e.g. 02,07); default: all in the folder")
    ap.add_argument("--gyro-delay", type=float, default=0.0035, help="s (this IMU's; see above)")
    ap.add_argument("--mag-delay", type=float, default=0.0157, help="s (this IMU's; see above)")
    ap.add_argument("--json", type=Path, help="write the numbers as JSON")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from estimator.core.orientation import OrientationParams, estimate_orientation, orientation_errors

    ref = vqf_reference(args.broad)
    wanted = None if args.trials is None else {t.strip() for t in args.trials.split(",")}
    files = sorted(p for p in args.broad.glob("*.hdf5") if wanted is None or p.name[:2] in wanted)
    if not files:
        raise SystemExit(f"{args.broad}: no BROAD trial (*.hdf5) found")
    params = OrientationParams(gyro_delay=args.gyro_delay, mag_delay=args.mag_delay)
    rows = []
    head = (
        f"{'trial':<44}{'role':>11}{'VQF 9D tot/head/incl':>22}{'9D filtered':>20}{'9D smoothed':>20}"
        f"{'VQF 6D':>8}{'6D filt/smooth':>16}{'incl x':>8}{'total x':>8}"
        f"{'causal VQF 9D/6D':>22}{'causal x':>14}{'s':>6}"
    )
    print(head)
    for path in files:
        name = path.stem
        t, d = read_trial(path)
        start = time.perf_counter()
        runs = {}
        for key, mag, smooth in (
            ("9f", True, False),
            ("9s", True, True),
            ("6f", False, False),
            ("6s", False, True),
        ):
            res = estimate_orientation(
                t, d["imu_gyr"], d["imu_acc"], d["imu_mag"] if mag else None, smooth=smooth, params=params
            )
            runs[key] = orientation_errors(res.quat, d["opt_quat"], d["movement"])
            runs[key]["mag_refused"] = res.mag_refused
        seconds = time.perf_counter() - start
        causal, c = causal_vqf(t, d["imu_gyr"], d["imu_acc"], d["imu_mag"]), None
        if causal is not None:
            c = orientation_errors(causal[0], d["opt_quat"], d["movement"])
            c["inclination_6d_deg"] = orientation_errors(causal[1], d["opt_quat"], d["movement"])[
                "inclination_deg"
            ]
        v = ref.get(name, {})
        e = {k: (r["total_deg"], r["heading_deg"], r["inclination_deg"]) for k, r in runs.items()}
        nan = float("nan")
        incl_ratio = max(e["9f"][2] / v["inclination"], e["6f"][2] / v["inclination_6d"]) if v else nan
        total_ratio = e["9f"][0] / v["total"] if v else nan
        causal_incl = (
            max(e["9f"][2] / c["inclination_deg"], e["6f"][2] / c["inclination_6d_deg"]) if c else nan
        )
        causal_total = e["9f"][0] / c["total_deg"] if c else nan
        fmt = lambda a: "/".join(f"{x:.2f}" for x in a)  # noqa: E731
        keys = ("total_deg", "heading_deg", "inclination_deg", "inclination_6d_deg")
        causal_fmt = fmt([c[k] for k in keys]) if c else "-"
        vqf = fmt((v["total"], v["heading"], v["inclination"])) if v else "-"
        print(
            f"{name:<44}{v.get('role', '-'):>11}{vqf:>22}{fmt(e['9f']):>20}{fmt(e['9s']):>20}"
            f"{v.get('inclination_6d', float('nan')):>8.2f}"
            f"{fmt((e['6f'][2], e['6s'][2])):>16}{incl_ratio:>8.2f}{total_ratio:>8.2f}"
            f"{causal_fmt:>22}"
            f"{fmt((causal_incl, causal_total)):>14}{seconds:>6.0f}"
        )
        rows.append(
            {
                "trial": name,
                "vqf": v,
                "armtrack": runs,
                "vqf_causal": c,
                "inclination_ratio": incl_ratio,
                "total_ratio": total_ratio,
                "causal_inclination_ratio": causal_incl,
                "causal_total_ratio": causal_total,
                "seconds": seconds,
                "samples": len(t),
            }
        )
    for role in ("tuning", "validation"):
        scored = [r for r in rows if r["vqf"].get("role") == role]
        if not scored:
            continue

        def mean(key, field, scored=scored):
            return float(np.mean([r["armtrack"][key][field] for r in scored]))

        vqf_total = float(np.mean([r["vqf"]["total"] for r in scored]))
        vqf_incl = float(np.mean([r["vqf"]["inclination"] for r in scored]))
        print(
            f"{role} trials ({len(scored)}; the parameters were "
            f"{'chosen on these' if role == 'tuning' else 'not chosen on these'}): VQF 9D total "
            f"{vqf_total:.2f}, inclination {vqf_incl:.2f}; "
            f"armtrack filtered {mean('9f', 'total_deg'):.2f} / {mean('9f', 'inclination_deg'):.2f}, "
            f"smoothed {mean('9s', 'total_deg'):.2f} / {mean('9s', 'inclination_deg'):.2f}"
        )
        incl_ok = sum(r["inclination_ratio"] <= 1.25 for r in scored)
        total_ok = sum(r["total_ratio"] <= 1.5 for r in scored)
        smooth_ok = sum(r["armtrack"]["9s"]["total_deg"] <= r["vqf"]["total"] for r in scored)
        print(
            f"  targets: inclination <= 1.25x VQF on {incl_ok}/{len(scored)} trials, 9D total <= 1.5x on "
            f"{total_ok}/{len(scored)}; smoothed 9D total no worse than (offline) VQF's on "
            f"{smooth_ok}/{len(scored)}"
        )
        if all(np.isfinite(r["causal_total_ratio"]) for r in scored):
            print(
                f"  against causal VQF: inclination <= 1.25x on "
                f"{sum(r['causal_inclination_ratio'] <= 1.25 for r in scored)}/{len(scored)}, "
                f"9D total <= 1.5x on {sum(r['causal_total_ratio'] <= 1.5 for r in scored)}/{len(scored)}"
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
