"""The configuration of `occvla synth` (what world to write, and where), validated on construction."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from occvla.config_validation import fraction, int_at_least, int_in_range, non_negative_int, positive_int
from occvla.sim.rig import MAX_IMAGE_SIZE, MIN_IMAGE_SIZE

WORLD_VERSIONS = (1, 2)

MIN_FRAMES_PER_SCENE = 2


@dataclass(frozen=True)
class SynthConfig:
    out: Path
    scenes: int = 4
    frames_per_scene: int = 40  # 20 s at 2 Hz, like nuScenes
    image_size: int | tuple[int, int] = 112  # square side, or (width, height) like nuScenes' (1600, 900)
    seed: int = 0
    workers: int = 2
    val_fraction: float = 0.2
    overwrite: bool = False
    # 1: the rule ego of sessions 1-7 (what the shipped base was trained on); 2: the causal world,
    # whose ego reacts only to what the cameras draw (sim/scenario_causal.py). synth_meta.json's
    # args record it; a world written before it existed is version 1.
    world_version: int = 1

    def __post_init__(self) -> None:
        owner = "SynthConfig"
        positive_int(owner, "scenes", self.scenes)
        int_at_least(owner, "frames_per_scene", self.frames_per_scene, MIN_FRAMES_PER_SCENE)
        sides = (self.image_size,) if isinstance(self.image_size, int) else self.image_size
        if not (isinstance(sides, tuple) and len(sides) in (1, 2)):
            raise ValueError(f"{owner}.image_size must be an int or a (width, height) pair of ints, "
                             f"got {self.image_size!r}")
        for i, side in enumerate(sides):
            name = "image_size" if isinstance(self.image_size, int) else f"image_size[{i}]"
            int_in_range(owner, name, side, MIN_IMAGE_SIZE, MAX_IMAGE_SIZE)
        non_negative_int(owner, "seed", self.seed)
        positive_int(owner, "workers", self.workers)
        fraction(owner, "val_fraction", self.val_fraction)
        if self.world_version not in WORLD_VERSIONS:
            raise ValueError(f"{owner}.world_version must be one of {WORLD_VERSIONS}, got {self.world_version!r}")

    @property
    def image_wh(self) -> tuple[int, int]:
        return (self.image_size, self.image_size) if isinstance(self.image_size, int) else self.image_size

    def args_dict(self) -> dict:
        d = asdict(self)
        d.pop("out")
        d.pop("workers")  # the output does not depend on it
        d.pop("overwrite")
        return d
