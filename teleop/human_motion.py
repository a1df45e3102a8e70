"""Recorded human hand motion for evaluating restoration: UCR GunPoint's TRAIN split as replay CSVs.

GunPoint (Ratanamahatana & Keogh, UCR Time Series Archive) tracks the centroid of an actor's right hand,
x-axis only, while two actors draw a prop gun or point at a target and lower the hand again: 150 samples
at 30 frames per second (5 s) per series, each series z-normalised by the archive (so the archive keeps
the motion's shape and timing, not its size). sktime ships the archive's files; this module reads
`GunPoint_TRAIN.ts` from an installed sktime (found without importing it; `pip install sktime`, a
development-only dependency) and never opens the TEST split.

Derivation (`teleop human-motion`, the CSVs under data/human_motion/ are its output):
1. each series is made to start and end at rest at the same place: the straight line from its first to
   its last sample is subtracted (the archive's series start and end 0.10 σ apart on average);
2. it is scaled by SCALE_M_PER_SIGMA (the archive's σ is per series; at this scale a gesture spans
   about 13 cm and peaks at about 0.45 m/s, a calm pointing gesture at a master device);
3. the 50 series are shuffled with SPLIT_SEED and cut into chains of SERIES_PER_CHAIN (20 s, one run of
   the paper's length); the first TUNE_CHAINS chains are the tuning part, the rest the validation part
   (two series are left over and unused);
4. each chain becomes x = centre_x + motion, y = centre_y, z = centre_z at the recorded 30 Hz times.

Restoration errors scale with the motion, so the ratios the report gives (restored ÷ none) do not depend
on SCALE_M_PER_SIGMA except through the speed bounds of the predictors.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import logging
from pathlib import Path

import numpy as np

from common.operators import write_csv
from common.scenario import DEFAULT_TASK_CENTER_M

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
OUT_DIR = REPO_ROOT / "data" / "human_motion"
SAMPLE_RATE_HZ = 30.0
SCALE_M_PER_SIGMA = 0.05
SERIES_PER_CHAIN = 4
SPLIT_SEED = 20
TUNE_CHAINS = 8
ATTRIBUTION = """# Recorded human hand motion (derived from UCR GunPoint, TRAIN split only)

Source: the GunPoint dataset of the UCR Time Series Classification Archive, as shipped by sktime
(`sktime/datasets/data/GunPoint/GunPoint_TRAIN.ts`). C. A. Ratanamahatana and E. Keogh, "Three myths
about dynamic time warping data mining", SDM 2005; H. A. Dau, E. Keogh et al., "The UCR Time Series
Archive", IEEE/CAA Journal of Automatica Sinica 6(6), 2019. The archive's data are free for research use
with this citation.

Each CSV (t_s,x_m,y_m,z_m) chains four 5 s series of one actor's hand x-position (30 frames per second):
detrended to start and end at rest, scaled to metres, placed on the task centre's x. Made by
`teleop human-motion` (teleop/human_motion.py); `splits.json` lists the parts, the series in each chain
and the source file's SHA-256. The TEST split was never read.
"""


def find_gunpoint_train(path: str | None = None) -> Path:
    """GunPoint_TRAIN.ts: `path`, else from the installed sktime package (located, not imported)."""
    if path:
        return Path(path)
    spec = importlib.util.find_spec("sktime")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("teleop human-motion: needs sktime's data files (`pip install sktime`) or --source")
    return Path(list(spec.submodule_search_locations)[0]) / "datasets/data/GunPoint/GunPoint_TRAIN.ts"


def read_ts(path: Path) -> tuple[np.ndarray, list[str]]:
    """Series (n, length) and class labels from a univariate .ts file of the UCR archive."""
    if "TEST" in path.name.upper():
        raise ValueError(f"{path}: the TEST split is kept for nobody's tuning; use the TRAIN file")
    series, labels = [], []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", "@")):
            continue
        values, label = line.rsplit(":", 1)
        series.append([float(v) for v in values.split(",")])
        labels.append(label)
    return np.asarray(series, dtype=np.float64), labels


def at_rest(x: np.ndarray) -> np.ndarray:
    """The series minus the straight line from its first to its last sample: it starts and ends at 0."""
    ramp = np.linspace(x[0], x[-1], x.size)
    return x - ramp


def chains(n_series: int) -> list[list[int]]:
    """Series indices per chain, in a fixed shuffled order."""
    order = np.random.default_rng(SPLIT_SEED).permutation(n_series).tolist()
    n = n_series // SERIES_PER_CHAIN
    return [order[k * SERIES_PER_CHAIN : (k + 1) * SERIES_PER_CHAIN] for k in range(n)]


def build(source: Path, out: Path) -> dict:
    """Write the chain CSVs, splits.json and README.md into `out`; return the splits."""
    X, labels = read_ts(source)
    out.mkdir(parents=True, exist_ok=True)
    cx, cy, cz = DEFAULT_TASK_CENTER_M
    parts: dict[str, list[dict]] = {"tune": [], "validation": []}
    for k, idx in enumerate(chains(len(X))):
        # the chain ends at rest (0) one sample after its last series, so it lasts exactly 20 s
        motion = np.concatenate([*(at_rest(X[i]) * SCALE_M_PER_SIGMA for i in idx), [0.0]])
        t = np.arange(motion.size) / SAMPLE_RATE_HZ
        xyz = np.stack([cx + motion, np.full_like(motion, cy), np.full_like(motion, cz)], axis=1)
        part = "tune" if k < TUNE_CHAINS else "validation"
        name = f"gunpoint_train_{part}_{len(parts[part])}.csv"
        write_csv(out / name, t, xyz)
        parts[part].append({"csv": name, "series": idx, "classes": [labels[i] for i in idx]})
    splits = {
        "source": "UCR GunPoint, TRAIN split (sktime/datasets/data/GunPoint/GunPoint_TRAIN.ts)",
        "source_sha256": hashlib.sha256(source.read_bytes()).hexdigest(),
        "scale_m_per_sigma": SCALE_M_PER_SIGMA,
        "sample_rate_hz": SAMPLE_RATE_HZ,
        "split_seed": SPLIT_SEED,
        "parts": parts,
    }
    (out / "splits.json").write_text(json.dumps(splits, indent=1) + "\n")
    (out / "README.md").write_text(ATTRIBUTION)
    return splits


def recordings(part: str, root: Path = OUT_DIR) -> list[Path]:
    """The shipped CSVs of one part ("tune" or "validation")."""
    splits = json.loads((root / "splits.json").read_text())
    return [root / c["csv"] for c in splits["parts"][part]]


def cmd_human_motion(args: argparse.Namespace) -> int:
    source = find_gunpoint_train(args.source)
    splits = build(source, Path(args.out))
    n = {part: len(v) for part, v in splits["parts"].items()}
    log.info("wrote %s: %s chains from %s", args.out, n, source)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("human-motion", help="derive the recorded human motion CSVs (GunPoint TRAIN)")
    p.add_argument("--source", default=None, help="GunPoint_TRAIN.ts (default: from the installed sktime)")
    p.add_argument("--out", default=str(OUT_DIR))
    p.set_defaults(func=cmd_human_motion)
