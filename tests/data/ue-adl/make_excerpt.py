"""Regenerate this folder's excerpt from the shared UE_ADL files (see SOURCES.md):
``python tests/data/ue-adl/make_excerpt.py ../shared/data/ue-adl``. Keeps the markers the import
needs, the first FRAMES frames of each drinking trial (400 of the combing one), positions as exported (mm)."""

import sys
from pathlib import Path

FRAMES = 300
CLUSTERS = [f"{s}{c}{i}" for s in "RL" for c in ("SHO", "UAR", "LAR") for i in range(1, 5)]
LANDMARKS = [f"{s}{m}" for s in "RL" for m in ("LEP", "MEP", "SPR", "SPU")]


def excerpt(src: Path, dst: Path, keep: list[str], frames: int | None) -> None:
    lines = src.read_text(encoding="utf-8-sig").splitlines()
    names = lines[2].split(",")
    cols = [0, 1]
    for j, raw in enumerate(names):
        if raw.split(":")[-1] in keep:
            cols += [j, j + 1, j + 2]
    out = [lines[0], lines[1]]
    for line in lines[2 : 5 + (frames or len(lines))]:
        cells = line.split(",")
        out.append(",".join(cells[c] if c < len(cells) else "" for c in cols))
    dst.write_text("\ufeff" + "\n".join(out) + "\n", encoding="utf-8")  # the exports start with a BOM


if __name__ == "__main__":
    root = Path(sys.argv[1])
    here = Path(__file__).parent
    excerpt(root / "ADL001/ADL001_static.csv", here / "ADL001_static.csv", CLUSTERS + LANDMARKS, None)
    excerpt(root / "ADL001/ADL001DR1.csv", here / "ADL001DR1_excerpt.csv", CLUSTERS, FRAMES)
    excerpt(root / "ADL001/ADL001DL1.csv", here / "ADL001DL1_excerpt.csv", CLUSTERS, FRAMES)
    # combing: the hand passes where the camera's ray meets the forearm's sphere twice (branches)
    excerpt(root / "ADL001/ADL001CR1.csv", here / "ADL001CR1_excerpt.csv", CLUSTERS, 400)
