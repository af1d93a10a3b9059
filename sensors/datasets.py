"""The public data sets armtrack is validated on: what each is, where it comes from, how a folder of
it must be laid out, and which of its subjects or trials are for choosing settings and which for
reporting (``armtrack datasets``). Nothing here downloads anything: it says what to fetch and checks
what was fetched."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "Dataset",
    "DATASETS",
    "FolderReport",
    "MocapTrialFile",
    "inspect_folder",
    "describe",
    "mocap_trials",
]


@dataclass(frozen=True)
class Dataset:
    """A public data set: its key, what it holds, where to get it, its licence and citation, the
    layout a folder of it has, the command that uses it, and its split: the subjects or trials
    settings are chosen on (``tuning``) and those results are reported on (``validation``)."""

    key: str
    title: str
    holds: str
    source: str
    licence: str
    cite: str
    layout: str
    use: str
    tuning: tuple[str, ...]
    validation: tuple[str, ...]


DATASETS = {
    "ue-adl": Dataset(
        key="ue-adl",
        title="UE_ADLdatabase: upper-extremity kinematics of activities of daily living",
        holds="optical motion capture (Vicon, 100 Hz) of seated adults reaching, combing hair and drinking;"
        " no IMU and no video (armtrack synthesises them: import-mocap --virtual-sensors)",
        source="the GitHub repository MiaH-kin/UE_ADLdatabase (its subject folders ADL001 ... ADL005)",
        licence="MIT",
        cite="M. Huang, San Francisco State University, 2021 (marker model after Freitas & Scholz 2009)",
        layout="FOLDER/ADLnnn/ADLnnn_static.csv and FOLDER/ADLnnn/ADLnnn{T}{S}{k}.csv (Vicon Nexus CSV):"
        " T = A reach across, C comb hair, D drink, F forward reach; S = R or L; trial k",
        use="python examples/mocap_validation.py FOLDER --out mocap-validation",
        tuning=("ADL001", "ADL002", "ADL003"),
        validation=("ADL004", "ADL005"),
    ),
    "broad": Dataset(
        key="broad",
        title="BROAD: Berlin Robust Orientation Estimation Assessment Dataset",
        holds="real IMU recordings (gyroscope, accelerometer, magnetometer, ~286 Hz) with optical"
        " ground truth of the sensor's orientation, undisturbed and magnetically disturbed",
        source="the GitHub repository dlaidig/broad, folder data_hdf5/ (one HDF5 file per trial)",
        licence="CC-BY-4.0",
        cite="D. Laidig, M. Caruso, A. Cereatti, T. Seel. BROAD - A Benchmark for Robust Inertial"
        " Orientation Estimation. Data 6(7):72, 2021. doi:10.3390/data6070072",
        layout="FOLDER/NN_name.hdf5, e.g. 07_undisturbed_fast_rotation_B.hdf5 (needs armtrack[broad]: h5py)",
        use="python examples/orientation_broad.py --broad FOLDER",
        tuning=("02", "07", "11", "16", "24", "30"),
        validation=("05", "12", "15", "27", "31", "35"),
    ),
}

_UE_TRIAL = re.compile(r"^(ADL\d{3})([ACDF])([LR])(\d+)\.csv$")


@dataclass
class FolderReport:
    """What :func:`inspect_folder` found: the data set, per split the subjects or trials present,
    how many trial files, and what is missing (one line each)."""

    dataset: Dataset
    tuning: list[str]
    validation: list[str]
    other: list[str]
    trials: int
    missing: list[str]

    def lines(self) -> list[str]:
        d = self.dataset
        out = [f"{d.key}: {self.trials} trial file(s)"]
        out.append(f"  choose settings on: {', '.join(self.tuning) or 'none present'}")
        out.append(f"  report on (validation): {', '.join(self.validation) or 'none present'}")
        if self.other:
            out.append(f"  outside the split: {', '.join(self.other)}")
        out += [f"  missing: {m}" for m in self.missing]
        out.append(f"  then: {d.use.replace('FOLDER', '<this folder>')}")
        return out


def describe(key: str | None = None) -> list[str]:
    """The text of ``armtrack datasets``: each data set (or the one named) and where to get it."""
    out = []
    for d in DATASETS.values() if key is None else (DATASETS[key],):
        out += [
            f"{d.key}: {d.title}",
            f"  holds: {d.holds}",
            f"  get it from: {d.source}",
            f"  licence: {d.licence}; cite: {d.cite}",
            f"  layout: {d.layout}",
            f"  choose settings on: {', '.join(d.tuning)}; report on: {', '.join(d.validation)}",
            f"  use: {d.use}",
            "",
        ]
    return out[:-1]


def inspect_folder(folder: str | Path) -> FolderReport:
    """Which data set ``folder`` holds and what of it is there; a ``ValueError`` naming the folder
    where it holds neither layout."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder")
    subjects = sorted(p.name for p in folder.iterdir() if p.is_dir() and re.fullmatch(r"ADL\d{3}", p.name))
    if subjects:
        return _ue_adl(folder, subjects)
    trials = sorted(p.name for p in folder.glob("*.hdf5"))
    if trials:
        return _broad(trials)
    raise ValueError(
        f"{folder}: neither data set's layout (UE_ADL: ADLnnn/ sub-folders; BROAD: NN_name.hdf5 files);"
        " `armtrack datasets` says what to fetch"
    )


# a task trial of a UE_ADL-style folder: <SUBJECT><TASK><SIDE><k>.csv beside <SUBJECT>_static.csv
_TASK_TRIAL = re.compile(r"^(?P<subject>.+?)(?P<task>[ACDF])(?P<side>[RL])(?P<k>\d+)$")


@dataclass(frozen=True)
class MocapTrialFile:
    """One task trial of a UE_ADL-style folder: its subject, file, the subject's static trial, the
    task (A reach across, C comb hair, D drink, F forward reach) and the side (R or L)."""

    subject: str
    path: Path
    static: Path
    task: str
    side: str


def mocap_trials(root: str | Path) -> list[MocapTrialFile]:
    """The task trials under ``root`` (``<SUBJECT>/<SUBJECT>_static.csv`` and
    ``<SUBJECT>/<SUBJECT><TASK><SIDE><k>.csv``), subject by subject, in name order."""
    out = []
    for static in sorted(Path(root).glob("*/*_static.csv")):
        subject = static.name[: -len("_static.csv")]
        for path in sorted(static.parent.glob(f"{subject}*.csv")):
            m = _TASK_TRIAL.match(path.stem)
            if m and path != static:
                out.append(MocapTrialFile(subject, path, static, m["task"], m["side"]))
    return out


def _ue_adl(folder: Path, subjects: list[str]) -> FolderReport:
    d = DATASETS["ue-adl"]
    trials, missing = 0, []
    for s in subjects:
        files = [p.name for p in (folder / s).iterdir()]
        if f"{s}_static.csv" not in files:
            missing.append(f"{s}/{s}_static.csv (the static trial every import of {s} needs)")
        n = sum(bool(_UE_TRIAL.match(f)) and f.startswith(s) for f in files)
        if n == 0:
            missing.append(f"{s}/: no task trial ({s}{{A,C,D,F}}{{R,L}}k.csv)")
        trials += n
    return FolderReport(
        d,
        [s for s in subjects if s in d.tuning],
        [s for s in subjects if s in d.validation],
        [s for s in subjects if s not in d.tuning + d.validation],
        trials,
        missing,
    )


def _broad(trials: list[str]) -> FolderReport:
    d = DATASETS["broad"]
    numbers = [t.split("_", 1)[0] for t in trials]
    present = set(numbers)
    missing = [
        f"trial {n} ({'validation' if n in d.validation else 'tuning'})" for n in (*d.tuning, *d.validation)
    ]
    missing = [m for m, n in zip(missing, (*d.tuning, *d.validation), strict=True) if n not in present]
    return FolderReport(
        d,
        [n for n in d.tuning if n in present],
        [n for n in d.validation if n in present],
        [n for n in numbers if n not in d.tuning + d.validation],
        len(trials),
        missing,
    )
