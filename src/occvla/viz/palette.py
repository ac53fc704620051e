"""Colours of the 18 Occ3D classes for pictures (RGB 0-255, order constants.OCC_CLASS_NAMES),
close to the palette the Occ3D / OccWorld visualisations use."""

from __future__ import annotations

import numpy as np

from occvla.constants import NUM_OCC_CLASSES

OCC_CLASS_COLORS = np.array(
    [
        (0, 0, 0),  # others
        (255, 120, 50),  # barrier
        (255, 192, 203),  # bicycle
        (255, 255, 0),  # bus
        (0, 150, 245),  # car
        (0, 255, 255),  # construction_vehicle
        (200, 180, 0),  # motorcycle
        (255, 0, 0),  # pedestrian
        (255, 240, 150),  # traffic_cone
        (135, 60, 0),  # trailer
        (160, 32, 240),  # truck
        (255, 0, 255),  # driveable_surface
        (139, 137, 137),  # other_flat
        (75, 0, 75),  # sidewalk
        (150, 240, 80),  # terrain
        (230, 230, 250),  # manmade
        (0, 175, 0),  # vegetation
        (255, 255, 255),  # free
    ],
    dtype=np.uint8,
)
assert len(OCC_CLASS_COLORS) == NUM_OCC_CLASSES
