"""What one `occvla annotate` run does (AnnotateConfig), validated when built."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from occvla.annotate.estimate import Prices
from occvla.annotate.prompts import DEFAULT_PROMPT_VERSION

DEFAULT_IMAGE_SIZE = 512  # longer side, px: a 16:9 view is 512 x 288, one 512 px tile at GPT-4o's "high" detail
IMAGE_DETAILS = ("high", "low", "auto")
# Reply caps per call (tokens): a description, a 4-line chain, one direction class.
MAX_TOKENS = {"description": 400, "reasoning": 300, "direction": 10}


@dataclass(frozen=True)
class AnnotateConfig:
    split_dir: Path
    out: Path
    model: str
    endpoint: str | None = None  # None only for a dry run
    image_size: int = DEFAULT_IMAGE_SIZE
    image_detail: str = "high"
    concurrency: int = 4
    timeout_s: float = 120.0  # per request, before the client's retry
    max_retries: int = 6  # the openai client's own retries (429 / 5xx / timeouts / connection errors)
    temperature: float = 0.0
    prices: Prices = field(default_factory=Prices)
    max_cost: float | None = None  # stop once this much has been spent in this run (prices' currency)
    max_frames: int | None = None  # the split's first N annotatable frames only
    llm_direction: bool = False
    prompt_version: str = DEFAULT_PROMPT_VERSION
    cache_dir: Path | None = None  # None: <out>.cache beside the output
    dry_run: bool = False

    def __post_init__(self) -> None:
        owner = "AnnotateConfig"
        if not isinstance(self.model, str) or not self.model.strip():
            raise ValueError(f"{owner}.model must be a non-empty model name")
        if self.endpoint is None and not self.dry_run:
            raise ValueError(f"{owner}.endpoint is needed (only --dry-run sends nothing)")
        if Path(self.out).suffix != ".jsonl":
            raise ValueError(f"{owner}.out must be a .jsonl file, got {self.out}")
        for name, low in (("image_size", 32), ("concurrency", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"{owner}.{name} must be an int >= {low}, got {value!r}")
        if not isinstance(self.max_retries, int) or self.max_retries < 0:
            raise ValueError(f"{owner}.max_retries must be an int >= 0, got {self.max_retries!r}")
        if self.max_frames is not None and (not isinstance(self.max_frames, int) or self.max_frames < 1):
            raise ValueError(f"{owner}.max_frames must be an int >= 1, got {self.max_frames!r}")
        if self.image_detail not in IMAGE_DETAILS:
            raise ValueError(f"{owner}.image_detail must be one of {IMAGE_DETAILS}, got {self.image_detail!r}")
        for name in ("timeout_s",):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")
        if not (math.isfinite(self.temperature) and 0 <= self.temperature <= 2):
            raise ValueError(f"{owner}.temperature must be in [0, 2], got {self.temperature!r}")
        if self.max_cost is not None and not (math.isfinite(self.max_cost) and self.max_cost > 0):
            raise ValueError(f"{owner}.max_cost must be > 0, got {self.max_cost!r}")
        if self.max_cost is not None and self.prices.per_1k_input == 0 and self.prices.per_1k_output == 0:
            raise ValueError(f"{owner}.max_cost needs a price (--price-per-1k-input / --price-per-1k-output): "
                             "at price 0 nothing costs anything and the stop would never come")

    @property
    def cache_folder(self) -> Path:
        return Path(self.cache_dir) if self.cache_dir is not None else Path(str(self.out) + ".cache")

    @property
    def summary_path(self) -> Path:
        return Path(self.out).with_suffix(".summary.json")
