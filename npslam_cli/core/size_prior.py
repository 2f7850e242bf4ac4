"""A weak range from a box's size (`bearing.size_prior`, off by default): an object of class c has a typical size
s_c (the diagonal of its silhouette, m), so a box whose diagonal spans the angle a is about s_c / a away. The class
sizes below are round figures for COCO objects as they stand in offices and kitchens; the range's sigma is
`bearing.size_prior_sigma` of it (0.5: a factor of about 1.6 either way). Every ray of a track shares the prior's
error (the object's size is one), so a track of n rays holds it once (each ray's variance n times)."""

from __future__ import annotations

import numpy as np

CLASS_SIZE = {  # m
    "person": 1.7, "bicycle": 1.6, "chair": 0.9, "couch": 2.0, "bed": 2.2, "dining table": 1.6, "toilet": 0.7,
    "tv": 0.7, "laptop": 0.45, "mouse": 0.11, "remote": 0.18, "keyboard": 0.47, "cell phone": 0.15,
    "microwave": 0.55, "oven": 0.8, "toaster": 0.3, "sink": 0.6, "refrigerator": 1.9, "book": 0.27, "clock": 0.3,
    "vase": 0.25, "scissors": 0.2, "teddy bear": 0.4, "potted plant": 0.45, "bottle": 0.27, "wine glass": 0.2,
    "cup": 0.13, "bowl": 0.18, "banana": 0.2, "apple": 0.1, "orange": 0.1, "backpack": 0.55, "handbag": 0.4,
    "suitcase": 0.75, "umbrella": 1.0, "sports ball": 0.22, "frisbee": 0.25,
}


def range_prior(labels: np.ndarray, extent: np.ndarray, track_size: int, sigma: float
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """Each ray's prior range (m) and its sigma (m, times sqrt of the track's size), or None when a ray's class has
    no size here or its box has no extent."""
    size = np.array([CLASS_SIZE.get(str(c), np.nan) for c in labels])
    if not len(size) or np.isnan(size).any() or not (extent > 0).all():
        return None
    rho = size / extent
    return rho, sigma * rho * np.sqrt(track_size)
