"""The Mu et al. (IROS 2016) authors' processed Stata office data (`stata01162016obj.mat`).

696 RGB-D frames with a 4x4 camera pose each (odometry, frame 0 = identity) and, per detection
with enough depth, the object centroid in the camera optical frame. No ground truth. Label
names follow the threshold comments of the authors' ImageProcessor.m (unverified, see the
data folder's README). Frames carry no time; stamps assume 30 Hz from the frame number.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.core.geometry import POSE_COLUMNS, from_matrices
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MeasurementLog, validate_table

LABELS = {1: "laptop", 2: "bus", 3: "helmet", 4: "bench", 5: "motorcycle", 6: "keyboard", 7: "bicycle", 8: "table",
          9: "tv", 10: "backpack", 11: "flower-pot", 12: "traffic light", 13: "lamp", 14: "cup", 15: "dog", 16: "car",
          17: "chair", 18: "bowl", 19: "person", 20: "sofa"}
FILE = "stata01162016obj.mat"
RATE_HZ = 30.0


def _as_list(x: Any) -> list[Any]:
    if hasattr(x, "_fieldnames"):
        return [x]
    return list(np.atleast_1d(x)) if getattr(x, "size", 0) else []


class StataObjects:
    """Dataloader for the authors' Stata `.mat` (a file, or a folder holding it)."""

    name = "mu2016-stata"

    def _file(self, path: Path) -> Path:
        return path / FILE if path.is_dir() else path

    def detect(self, path: Path) -> bool:
        f = self._file(Path(path))
        return f.is_file() and f.suffix == ".mat"

    def load(self, path: Path, seed: int = 0) -> MeasurementLog:
        """The log (`seed` is unused: the recording has no noise to draw)."""
        from npslam_cli.sources.datasets import read_mat

        f = self._file(Path(path))
        mat = read_mat(f)
        if "stata_frames" not in mat:
            raise InputError(f, "no variable 'stata_frames'")
        frames = np.atleast_1d(mat["stata_frames"])
        poses, seqs, rows = [], [], []
        for n, fr in enumerate(frames):
            T = np.asarray(fr.T, dtype=float)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise InputError(f, f"frame {n}: T is not a finite 4x4 pose")
            seq = int(fr.Seq)
            poses.append(T)
            seqs.append(seq)
            for obj in _as_list(fr.objects):
                c = np.asarray(obj.T, dtype=float)[:3, 3]
                label = int(obj.label)
                if label not in LABELS:
                    raise InputError(f, f"frame {n}: unknown label id {label}")
                rows.append((seq, LABELS[label], float(obj.score), *c))
        seq_arr = np.array(seqs, dtype=np.int64)
        odom = pd.DataFrame(from_matrices(np.stack(poses)), columns=POSE_COLUMNS)
        odom.insert(0, "stamp", seq_arr / RATE_HZ)
        odom.insert(0, "frame", seq_arr)
        meas = pd.DataFrame(rows, columns=["frame", "label", "score", "x", "y", "z"])
        meas.insert(0, "det", np.arange(len(meas), dtype=np.int64))
        meas.insert(2, "stamp", meas["frame"].to_numpy() / RATE_HZ)
        meas = validate_table(meas, "measurements", f)
        classes = sorted(set(meas["label"]), key=lambda s: [k for k, v in LABELS.items() if v == s][0])
        dataset = {"planar": False, "classes": classes, "source": f"Mu et al. 2016 Stata office ({f.name})",
                   "frame_id": "camera_color_optical_frame",
                   "sensor": {"max_range": 6.0, "fov_deg": 57.0},
                   "noise": {"odom_sigma_xy": 0.01, "odom_sigma_theta": 0.005, "meas_sigma": 0.15}}
        return MeasurementLog(meas, validate_table(odom, "odometry", f), dataset, source=f)
