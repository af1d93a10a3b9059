"""Fit the hand's cover of the band (``models.arm.TRACKED_HAND_COVER_M`` and ``HAND_COVER_SHAPE``)
on the tuning subjects' trials rendered as video and tracked.

    python examples/fit_hand_cover.py ../shared/data/ue-adl --out hand-cover \\
        --write examples/params/hand_cover.json

Each tuning trial (``sensors.datasets.DATASETS["ue-adl"].tuning``; the validation subjects are not
read) is rendered through the virtual camera (``import-mocap --virtual-sensors --video``) and
tracked by CAMSHIFT within the arm's reach (``armtrack track``), as
``examples/mocap_validation.py --video`` does; ``--reuse`` reads back the sessions a previous run
left under ``--out``. The tracked pixel minus the band's true one (``truth_camera.csv``) is then
fitted by the model's shift (``estimator.calibrate.handcover``): the printout gives, per range of
``sin a`` (the forearm's angle from the line to the camera), the shift measured along the model's
direction and the model's. ``--write`` stores the fitted cover and shape; a test holds the
library's constants to that file.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

from tqdm import tqdm

from estimator.calibrate.handcover import fit_hand_cover, hand_cover_samples
from estimator.fusion.reach import ArmReach
from models.arm import HAND_COVER_SHAPE
from sensors.camshift import track_session
from sensors.datasets import DATASETS, mocap_trials
from sensors.mocap import VirtualSensors, import_to_session
from sensors.session import CAMERA_SCHEMA, read_session, read_table, write_table


def tracked_videos(root: Path, out: Path, seed: int = 0, reuse: bool = False) -> list:
    """The tuning subjects' trials rendered and tracked under ``out``: ``(session, truth_camera)``."""
    tuning = DATASETS["ue-adl"].tuning
    todo = [t for t in mocap_trials(root) if t.subject in tuning]
    if not todo:
        raise SystemExit(f"{root}: no trials of the tuning subjects ({', '.join(tuning)}) found")
    sessions = []
    for t in tqdm(todo, desc="render and track", unit="trial"):
        folder = out / f"{t.path.stem}-video"
        if not (reuse and (folder / "camera.csv").exists()):
            virtual = VirtualSensors(seed=seed, video=True)
            import_to_session(t.path, t.static, t.side, folder, virtual=virtual, overwrite=True)
            session = read_session(folder)
            write_table(folder / "camera.csv", track_session(session, reach=ArmReach(session)))
        sessions.append((read_session(folder), read_table(folder / "truth_camera.csv", CAMERA_SCHEMA)))
    return sessions


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path, help="the UE_ADL folder (../shared/data/ue-adl)")
    p.add_argument("--out", type=Path, default=Path("hand-cover"), help="where the rendered sessions go")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reuse", action="store_true", help="read back the sessions a previous run rendered")
    p.add_argument("--write", type=Path, help="write the fitted cover and shape here (JSON)")
    args = p.parse_args(argv)
    sessions = tracked_videos(args.root, args.out, args.seed, args.reuse)
    fit = fit_hand_cover(
        [hand_cover_samples(s, s.camera, truth, HAND_COVER_SHAPE) for s, truth in sessions], HAND_COVER_SHAPE
    )
    print(
        f"{fit.sessions} tuning trials, {fit.frames} frames ({fit.dropped} left out): the largest shift "
        f"{100 * fit.cover_m:.2f} cm; the tracked pixels {fit.bias_before_px:.2f} px from the band's "
        f"true centre, {fit.bias_after_px:.2f} px from the model's point"
    )
    print("sin a        frames  measured px  model px")
    for lo, hi, n, measured, model in fit.bins:
        print(f"{lo:.2f}-{hi:.2f}  {n:8d}  {measured:11.2f}  {model:8.2f}")
    print("shape:", ", ".join(f"{s:.2f}: {v:.3f}" for s, v in zip(*fit.shape, strict=True)))
    if args.write:
        subjects = ", ".join(DATASETS["ue-adl"].tuning)
        command = " ".join(argv if argv is not None else sys.argv[1:])
        spec = fit.spec() | {
            "fitted_on": f"{fit.sessions} trials of {subjects}, {fit.frames} frames",
            "generated": datetime.date.today().isoformat(),
            "command": f"python examples/fit_hand_cover.py {command}",
        }
        args.write.write_text(json.dumps(spec, indent=2) + "\n")
        print(f"wrote {args.write}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
