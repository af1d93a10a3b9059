"""Writes `07_fast_rotation_excerpt.csv` and `35_attached_magnet_field.csv` from the project's shared
copy of BROAD (needs h5py).

python tests/data/broad/make_excerpt.py ../shared/data/broad
"""

import sys
from pathlib import Path

import h5py
import numpy as np

START_S, END_S = 25.5, 33.5  # the trial's rest, then the first 7 s of fast rotation
# trial 35's magnetometer alone, every 4th sample: the board without the magnet, then with it (from 41 s)
MAGNET_START_S, MAGNET_END_S, MAGNET_EVERY = 38.0, 70.0, 4


def main(folder: str) -> None:
    path = Path(folder) / "07_undisturbed_fast_rotation_B.hdf5"
    with h5py.File(path, "r") as f:
        rate = float(f.attrs["sampling_rate"])
        cols = {k: np.asarray(f[k]) for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement")}
    t = np.arange(len(cols["imu_gyr"])) / rate
    keep = (t >= START_S) & (t < END_S)
    header = ",".join(
        ["t"]
        + [f"{s}_{a}" for s in ("gyr", "acc", "mag") for a in "xyz"]
        + [f"true_q{c}" for c in "wxyz"]
        + ["movement"]
    )
    lines = [header]
    for i in np.flatnonzero(keep):
        cells = [f"{t[i] - START_S:.6f}"]
        cells += [f"{v:.6g}" for k in ("imu_gyr", "imu_acc", "imu_mag") for v in cols[k][i]]
        cells += ["" if not np.isfinite(v) else f"{v:.7f}" for v in cols["opt_quat"][i]]
        cells.append(str(int(cols["movement"][i])))
        lines.append(",".join(cells))
    out = Path(__file__).with_name("07_fast_rotation_excerpt.csv")
    out.write_text("\n".join(lines) + "\n")
    print(f"{out}: {keep.sum()} samples, {out.stat().st_size / 1024:.0f} KB")

    with h5py.File(Path(folder) / "35_disturbed_attached_magnet_4cm.hdf5", "r") as f:
        rate = float(f.attrs["sampling_rate"])
        mag = np.asarray(f["imu_mag"])
    t = np.arange(len(mag)) / rate
    rows = np.flatnonzero((t >= MAGNET_START_S) & (t < MAGNET_END_S))[::MAGNET_EVERY]
    lines = ["t,mag_x,mag_y,mag_z"]
    lines += [",".join([f"{t[i] - MAGNET_START_S:.6f}"] + [f"{v:.6g}" for v in mag[i]]) for i in rows]
    out = Path(__file__).with_name("35_attached_magnet_field.csv")
    out.write_text("\n".join(lines) + "\n")
    print(f"{out}: {len(rows)} samples, {out.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "../shared/data/broad")
