"""What `--dry-run` counts without sending anything, and the running cost.

Image tokens follow OpenAI's published rule for GPT-4o at detail "high" / "auto": the image is scaled
to fit 2048 x 2048, then its shorter side down to 768 px if longer, and costs 85 + 170 tokens per
512 px tile it covers ("low": 85 flat). Other servers count images their own way (a vLLM Qwen2-VL
counts 28 px patches), so for them the estimate is a guide, and the real counts come from each reply's
`usage`. Text is estimated at 4 characters per token plus 4 per message; the replies not yet written
at the lengths below (typical for these prompts; the max_tokens caps bound them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

CHARS_PER_TOKEN = 4
MESSAGE_OVERHEAD_TOKENS = 4
ASSUMED_DESCRIPTION_TOKENS = 200
ASSUMED_CHAIN_TOKENS = 120
ASSUMED_DIRECTION_TOKENS = 4


def image_tokens(width: int, height: int, detail: str) -> int:
    if detail == "low":
        return 85
    scale = min(1.0, 2048 / max(width, height))
    w, h = width * scale, height * scale
    scale = min(1.0, 768 / min(w, h))
    w, h = w * scale, h * scale
    return 85 + 170 * math.ceil(w / 512) * math.ceil(h / 512)


def text_tokens(text: str) -> int:
    return math.ceil(len(text) / CHARS_PER_TOKEN) + MESSAGE_OVERHEAD_TOKENS


@dataclass(frozen=True)
class Prices:
    per_1k_input: float = 0.0
    per_1k_output: float = 0.0

    def __post_init__(self) -> None:
        for name in ("per_1k_input", "per_1k_output"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"price {name} must be a finite number >= 0, got {value!r}")

    def cost(self, prompt_tokens: int, completion_tokens: int) -> float:
        return prompt_tokens / 1000 * self.per_1k_input + completion_tokens / 1000 * self.per_1k_output
