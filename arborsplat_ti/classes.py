"""The one table of semantic classes: ids, names, colours and the segmenter's text prompts.

Ids follow shared/ARCHITECTURE.md: 0 sky, 1 ground, 2 canopy, 3 trunk, 4 trellis, 5 fruit;
255 = ignore (no prompt explains the pixel, or outside the orchard).
"""
from __future__ import annotations

import numpy as np

SKY, GROUND, CANOPY, TRUNK, TRELLIS, FRUIT = range(6)
IGNORE = 255
NUM_CLASSES = 6

CLASS_NAMES: tuple[str, ...] = ("sky", "ground", "canopy", "trunk", "trellis", "fruit")

# RGB uint8, chosen to be told apart in label images and point clouds.
CLASS_COLORS = np.array(
    [
        (70, 130, 180),   # sky: steel blue
        (152, 118, 84),   # ground: earth brown
        (60, 180, 75),    # canopy: green
        (140, 70, 20),    # trunk: dark brown
        (200, 200, 200),  # trellis: light grey
        (230, 25, 75),    # fruit: red
    ],
    dtype=np.uint8,
)
IGNORE_COLOR = np.array((0, 0, 0), dtype=np.uint8)

# Paper Sec. IV-D: one text prompt per class, for both species and all stages. Sky is not
# prompted: it is every pixel without a monocular depth value.
PROMPTS: dict[int, str] = {
    GROUND: "grassy orchard ground",
    CANOPY: "tree branches and leaves",
    TRUNK: "tree trunk",
    TRELLIS: "vertical pole and wire",
    FRUIT: "round fruit",
}
PROMPTED_CLASSES: tuple[int, ...] = (GROUND, CANOPY, TRUNK, TRELLIS, FRUIT)

STRUCTURAL_CLASSES: tuple[int, ...] = (GROUND, CANOPY, TRUNK, TRELLIS)
TREE_CLASSES: tuple[int, ...] = (CANOPY, TRUNK, TRELLIS, FRUIT)


def colorize(labels: np.ndarray) -> np.ndarray:
    """(H, W) uint8 class ids -> (H, W, 3) uint8 RGB; ignore pixels black."""
    lut = np.zeros((256, 3), dtype=np.uint8)
    lut[:NUM_CLASSES] = CLASS_COLORS
    lut[IGNORE] = IGNORE_COLOR
    return lut[labels]
