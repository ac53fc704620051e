"""The training stages (paper §3.4 plus the VQ-VAE pre-training), named once for the whole system."""

from __future__ import annotations

import enum


class Stage(enum.Enum):
    VQVAE = "vqvae"  # scene VQ-VAE on occupancy alone
    DRIVING_FINETUNE = "1"  # stage 1: driving-domain VLM fine-tuning on text
    JOINT_OCC_LANGUAGE = "2"  # stage 2: L = L_text + lambda * L_occ
    PLANNING_HEAD = "3"  # stage 3: planning head on predicted meta actions, MSE on waypoints

    @classmethod
    def parse(cls, value: str) -> Stage:
        for stage in cls:
            if value in (stage.value, stage.name.lower()):
                return stage
        allowed = ", ".join(s.value for s in cls)
        raise ValueError(f"unknown stage {value!r}; allowed: {allowed}")
