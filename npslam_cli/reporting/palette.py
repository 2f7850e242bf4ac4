"""One colour per class, the same in every figure and every recording."""

from __future__ import annotations

PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
           (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]
UNKNOWN = (0.3, 0.3, 0.3)


def class_color(classes: list[str], label: str) -> tuple[float, float, float]:
    """The colour of a class: its position in the dataset's class list picks it from PALETTE."""
    return PALETTE[classes.index(label) % len(PALETTE)] if label in classes else UNKNOWN
