"""Reading camera images with the size checked from the header before any pixel is decoded.

`Image.open` reads only the header; `.load()` / `.convert()` decode. Every image occvla reads goes
through here, so a small file that claims a huge size (a decompression bomb: a 389 KB PNG of
20000 x 20000 px decodes to 1.2 GB) is refused by its header, whatever Pillow's process-wide limit
is at the time (the nuScenes devkit raises that limit on import; see `occvla.data.devkit`).
Errors are DataFormatError whose message starts with `what` (the caller's name for the image).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from occvla.data.errors import DataFormatError
from occvla.data.file_kind import not_a_regular_file

# 24 MP: a 6000 x 4000 frame, 16 times a nuScenes camera image (1600 x 900); decoding it as RGB takes
# 72 MB. Anything larger is no driving camera image.
MAX_IMAGE_PIXELS = 6000 * 4000


def _open_header(path: Path, what: str) -> Image.Image:
    problem = not_a_regular_file(path)  # before opening: a FIFO would block, a device be read without end
    if problem is not None:
        raise DataFormatError(f"{what} {problem}")
    try:
        image = Image.open(path)
    except FileNotFoundError as exc:
        raise DataFormatError(f"{what} is missing") from exc
    except Image.DecompressionBombError as exc:  # Pillow's own check, at twice its limit
        raise DataFormatError(f"{what} claims more than {MAX_IMAGE_PIXELS} pixels ({exc}); not decoded") from exc
    except OSError as exc:
        raise DataFormatError(f"{what} is unreadable: {exc}") from exc
    width, height = image.size
    if width * height > MAX_IMAGE_PIXELS:
        image.close()
        raise DataFormatError(f"{what} is {width}x{height} = {width * height} pixels, more than the "
                              f"{MAX_IMAGE_PIXELS} a camera image may have; not decoded")
    return image


def _check_size(image: Image.Image, what: str, expected_wh: tuple[int, int] | None, expected_by: str) -> None:
    if expected_wh is not None and image.size != tuple(expected_wh):
        raise DataFormatError(f"{what} is {image.size[0]}x{image.size[1]}, {expected_by} says "
                              f"{expected_wh[0]}x{expected_wh[1]}")


def verify_image(path: Path, what: str, expected_wh: tuple[int, int] | None = None,
                 expected_by: str = "the record") -> None:
    """Header checked, then one full decode (a truncated JPEG fails only when decoded)."""
    image = _open_header(path, what)
    with image:
        _check_size(image, what, expected_wh, expected_by)
        try:
            image.load()
        except OSError as exc:
            raise DataFormatError(f"{what} is unreadable: {exc}") from exc


def read_rgb(path: Path, what: str, resize_wh: tuple[int, int] | None = None,
             expected_wh: tuple[int, int] | None = None, expected_by: str = "the record") -> np.ndarray:
    """RGB uint8 (H, W, 3), resized to `resize_wh` when given (JPEGs then decode at a reduced scale
    when much larger, via Pillow's draft mode)."""
    image = _open_header(path, what)
    with image:
        _check_size(image, what, expected_wh, expected_by)
        try:
            if resize_wh is not None:
                image.draft("RGB", resize_wh)
            rgb = image if image.mode == "RGB" else image.convert("RGB")
            if resize_wh is not None and rgb.size != tuple(resize_wh):
                rgb = rgb.resize(resize_wh, Image.BILINEAR)
            return np.asarray(rgb)
        except OSError as exc:
            raise DataFormatError(f"{what} is unreadable: {exc}") from exc
