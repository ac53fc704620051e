"""The one place occvla imports the nuScenes devkit.

Importing the devkit (its `nuscenes.utils.map_mask`) sets `PIL.Image.MAX_IMAGE_PIXELS` to 1.6e11 for
the whole process, which switches off Pillow's decompression-bomb check for every image occvla reads
afterwards (a 389 KB PNG then decodes to gigabytes). The limit is put back right after the import;
occvla reads no map masks, the only images that needed the larger limit (the map expansion's lanes,
read through `NuScenesMap`, are JSON).
`tests/faults/test_boundaries_images.py` fails if the override comes back.
"""

from __future__ import annotations

from PIL import Image

_PIL_MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS

from nuscenes.can_bus.can_bus_api import NuScenesCanBus  # noqa: E402
from nuscenes.eval.detection.utils import category_to_detection_name  # noqa: E402
from nuscenes.map_expansion.map_api import NuScenesMap  # noqa: E402
from nuscenes.map_expansion.map_api import locations as MAP_LOCATIONS  # noqa: E402
from nuscenes.nuscenes import NuScenes  # noqa: E402

Image.MAX_IMAGE_PIXELS = _PIL_MAX_IMAGE_PIXELS

__all__ = ["MAP_LOCATIONS", "NuScenes", "NuScenesCanBus", "NuScenesMap", "category_to_detection_name"]
