"""`occvla annotate`: a vision LLM (GPT-4o or any OpenAI-compatible server) writes each key frame's
scene description and chain of thought over a prepared split; every reply is checked and a failing one
flagged (the format: occvla/data/annotated_cot.py; the prompts: occvla/annotate/prompts/<version>/).

    OCCVLA_LLM_API_KEY=... occvla annotate PREP/train --endpoint https://api.openai.com/v1 --model gpt-4o \\
        --out cot/train.jsonl --price-per-1k-input 0.0025 --price-per-1k-output 0.01 --max-cost 20
    occvla annotate PREP/train --endpoint http://127.0.0.1:8000/v1 --model Qwen/Qwen2-VL-7B-Instruct --out cot/train.jsonl
    occvla annotate PREP/train --model gpt-4o --out cot/train.jsonl --dry-run     (tokens and cost, nothing sent)

The key comes from $OCCVLA_LLM_API_KEY or $OPENAI_API_KEY (never a flag); without one a placeholder
is sent, which local servers accept.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from occvla.annotate.config import DEFAULT_IMAGE_SIZE, IMAGE_DETAILS, AnnotateConfig
from occvla.annotate.estimate import Prices
from occvla.annotate.prompts import DEFAULT_PROMPT_VERSION
from occvla.data.errors import DataFormatError
from occvla.output_dir import OutputBusyError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("split_dir", type=Path, help="a prepared split (occvla prepare --out)")
    parser.add_argument("--endpoint", help="OpenAI-compatible base URL, e.g. https://api.openai.com/v1 or "
                                           "http://127.0.0.1:8000/v1 (needed unless --dry-run)")
    parser.add_argument("--model", required=True, help="the model name the endpoint serves, e.g. gpt-4o")
    parser.add_argument("--out", required=True, type=Path, help="the annotations file (.jsonl), appended to and resumed")
    parser.add_argument("--image-size", type=int, default=DEFAULT_IMAGE_SIZE,
                        help=f"longer side in px of each of the six views sent (default {DEFAULT_IMAGE_SIZE}; never enlarged)")
    parser.add_argument("--image-detail", choices=IMAGE_DETAILS, default="high", help="the image_url detail sent")
    parser.add_argument("--concurrency", type=int, default=4, help="frames in flight at once (threads)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per request before the client retries")
    parser.add_argument("--max-retries", type=int, default=6,
                        help="the openai client's retries with backoff on 429 / 5xx / timeouts / connection errors")
    parser.add_argument("--temperature", type=float, default=0.0)
    parser.add_argument("--price-per-1k-input", type=float, default=0.0, help="price per 1,000 prompt tokens (default 0: tokens only)")
    parser.add_argument("--price-per-1k-output", type=float, default=0.0, help="price per 1,000 completion tokens")
    parser.add_argument("--max-cost", type=float, help="stop once this run has spent this much (needs a price)")
    parser.add_argument("--max-frames", type=int, help="the split's first N frames with a meta action only")
    parser.add_argument("--llm-direction", action="store_true",
                        help="a third call: the LLM's direction class from the future trajectory; its agreement "
                             "with the deterministic label per class goes into the summary")
    parser.add_argument("--prompt-version", default=DEFAULT_PROMPT_VERSION, help="the prompts/<version>/ folder")
    parser.add_argument("--cache-dir", type=Path, help="the reply cache (default: OUT.cache beside the output)")
    parser.add_argument("--dry-run", action="store_true", help="estimate tokens and cost; send nothing")


def run(args: argparse.Namespace) -> int:
    try:
        config = AnnotateConfig(
            split_dir=args.split_dir, out=args.out, model=args.model, endpoint=args.endpoint,
            image_size=args.image_size, image_detail=args.image_detail, concurrency=args.concurrency,
            timeout_s=args.timeout, max_retries=args.max_retries, temperature=args.temperature,
            prices=Prices(args.price_per_1k_input, args.price_per_1k_output), max_cost=args.max_cost,
            max_frames=args.max_frames, llm_direction=args.llm_direction, prompt_version=args.prompt_version,
            cache_dir=args.cache_dir, dry_run=args.dry_run)
        from occvla.annotate import runner  # after the arguments are checked

        if config.dry_run:
            print(json.dumps(runner.dry_run(config), indent=2))
            return 0
        return runner.annotate(config)
    except (DataFormatError, ValueError, OutputBusyError) as exc:
        print(f"occvla annotate: error: {exc}", file=sys.stderr)
        return 2
