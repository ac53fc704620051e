"""The run: the split's frames not yet in the output, `concurrency` at a time (threads: the work is
waiting on HTTP), each written as it finishes by this thread alone, with a progress line per frame
(tokens and cost so far). `--max-cost`: once this run has spent that much, no new frame starts; the
frames in flight finish and are written, and the run ends with EXIT_MAX_COST and says how far it got.
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass

from occvla.annotate.cache import ReplyCache
from occvla.annotate.client import ChatClient, api_key_from_env
from occvla.annotate.config import AnnotateConfig
from occvla.annotate.estimate import (
    ASSUMED_CHAIN_TOKENS,
    ASSUMED_DESCRIPTION_TOKENS,
    ASSUMED_DIRECTION_TOKENS,
    image_tokens,
    text_tokens,
)
from occvla.annotate.frame_annotation import FrameAnnotator, FrameOutcome
from occvla.annotate.frames import SplitFrames, scaled_size
from occvla.annotate.output_file import AnnotationAppender, cut_torn_tail, finished_frames
from occvla.annotate.prompts import description_text, direction_text, load_prompts, reasoning_text
from occvla.annotate.summary import RunTally, build_summary, write_summary
from occvla.constants import KEYFRAME_DT_S
from occvla.output_dir import output_lock

EXIT_OK, EXIT_FAILED_FRAMES, EXIT_MAX_COST = 0, 1, 3
COMMAND = "annotate"


def _say(text: str) -> None:
    print(text, flush=True)


@dataclass(frozen=True)
class Plan:
    frames: SplitFrames
    todo: list[str]
    done: int
    planned: int


def plan(config: AnnotateConfig) -> Plan:
    frames = SplitFrames.open(config.split_dir)
    tokens = frames.annotatable_tokens()
    if config.max_frames is not None:
        tokens = tokens[: config.max_frames]
    done = finished_frames(config.out) if config.out.is_file() else {}
    todo = [t for t in tokens if t not in done]
    return Plan(frames, todo, len(tokens) - len(todo), len(tokens))


def dry_run(config: AnnotateConfig) -> dict:
    """Token and cost estimate of the frames a real run would send (estimate.py states the rules)."""
    prompts = load_prompts(config.prompt_version)
    p = plan(config)
    prompt_tokens = completion_tokens = 0
    for record in p.frames.records(p.todo):
        images = sum(image_tokens(*scaled_size(c.width, c.height, config.image_size), config.image_detail)
                     for c in record.cameras)
        prompt_tokens += images + text_tokens(description_text(prompts))
        prompt_tokens += text_tokens(reasoning_text(prompts, "", record.past_meta_action, record.meta_action))
        prompt_tokens += ASSUMED_DESCRIPTION_TOKENS  # the description is part of call 2's prompt
        completion_tokens += ASSUMED_DESCRIPTION_TOKENS + ASSUMED_CHAIN_TOKENS
        if config.llm_direction:
            future = [xy for xy, ok in zip(record.ego_future, record.future_valid, strict=True) if ok]
            prompt_tokens += text_tokens(direction_text(prompts, future, KEYFRAME_DT_S))
            completion_tokens += ASSUMED_DIRECTION_TOKENS
    n = len(p.todo)
    per_1k = (lambda v: round(v * 1000 / n)) if n else (lambda v: 0)
    return {"frames": n, "frames_already_done": p.done, "image_size": config.image_size,
            "image_detail": config.image_detail, "calls_per_frame": 3 if config.llm_direction else 2,
            "prompt_tokens": prompt_tokens, "completion_tokens": completion_tokens,
            "prompt_tokens_per_1000_frames": per_1k(prompt_tokens),
            "completion_tokens_per_1000_frames": per_1k(completion_tokens),
            "cost": round(config.prices.cost(prompt_tokens, completion_tokens), 6),
            "cost_per_1000_frames": round(config.prices.cost(per_1k(prompt_tokens), per_1k(completion_tokens)), 6)}


def annotate(config: AnnotateConfig) -> int:
    with output_lock(config.out, COMMAND):
        return _annotate_locked(config)


def _annotate_locked(config: AnnotateConfig) -> int:
    prompts = load_prompts(config.prompt_version)
    if config.out.is_file() and cut_torn_tail(config.out):
        _say(f"{config.out}: cut a torn last line (a run was killed while writing it); that frame is redone")
    p = plan(config)
    _, key_var = api_key_from_env()
    _say(f"annotate: {p.planned} frames with a meta action, {p.done} already in {config.out}, {len(p.todo)} to do; "
         f"model {config.model}, prompts {prompts.version}, views {config.image_size} px, concurrency {config.concurrency}; "
         + (f"API key from ${key_var}" if key_var else "no API key variable set (OCCVLA_LLM_API_KEY / OPENAI_API_KEY): "
            "sending a placeholder, as a local server accepts"))
    client = ChatClient(config.endpoint, config.model, ReplyCache(config.cache_folder), config.timeout_s,
                        config.max_retries, config.temperature)
    annotator = FrameAnnotator(config, prompts, client, p.frames.dataroot, p.frames.index.split)
    tally = RunTally(frames_planned=p.planned, frames_skipped_done=p.done)
    appender = AnnotationAppender(config.out)
    started = time.monotonic()
    try:
        _loop(config, p, annotator, appender, tally, started)
    finally:
        appender.close()
        tally.requests_sent = client.requests_sent
        write_summary(config.summary_path, build_summary(finished_frames(config.out), tally, config.out, config.prices))
    done = p.done + tally.frames_written
    if tally.stopped_by_max_cost:
        print(f"annotate: stopped by --max-cost {config.max_cost:g}: spent {tally.cost:.4f} on {tally.frames_written} "
              f"frames this run; {done} of {p.planned} frames are in {config.out}; run again (a higher --max-cost) "
              "to go on", file=sys.stderr)
        return EXIT_MAX_COST
    if tally.failed:
        print(f"annotate: {len(tally.failed)} frames failed (reasons in {config.summary_path}); {done} of {p.planned} "
              "are done; run again to retry them (finished frames and cached replies are not sent again)",
              file=sys.stderr)
        return EXIT_FAILED_FRAMES
    _say(f"annotate: done, {done} of {p.planned} frames in {config.out}; summary {config.summary_path}")
    return EXIT_OK


def _loop(config: AnnotateConfig, p: Plan, annotator: FrameAnnotator, appender: AnnotationAppender,
          tally: RunTally, started: float) -> None:
    queue = list(reversed(p.todo))
    pending: set[Future] = set()
    with ThreadPoolExecutor(max_workers=config.concurrency, thread_name_prefix="annotate") as pool:
        while queue or pending:
            # Submit lazily (at most `concurrency` in flight), so a stop leaves no queue of started work.
            while queue and len(pending) < config.concurrency and not tally.stopped_by_max_cost:
                record = p.frames.record(queue.pop())
                pending.add(pool.submit(annotator.annotate, record))
            if not pending:
                break
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                _finish(config, p, future.result(), appender, tally, started)
            if config.max_cost is not None and tally.cost >= config.max_cost:
                tally.stopped_by_max_cost = True
                queue.clear()


def _finish(config: AnnotateConfig, p: Plan, outcome: FrameOutcome, appender: AnnotationAppender, tally: RunTally,
            started: float) -> None:
    tally.prompt_tokens += outcome.new_prompt_tokens
    tally.completion_tokens += outcome.new_completion_tokens
    tally.cost = config.prices.cost(tally.prompt_tokens, tally.completion_tokens)
    if outcome.record is None:
        tally.failed[outcome.sample_token] = outcome.failure
        state = f"FAILED ({outcome.failure})"
    else:
        appender.append(outcome.record)
        tally.frames_written += 1
        if config.llm_direction and outcome.record.llm_direction is None:
            tally.direction_unreadable += 1
        state = "flagged: " + "; ".join(outcome.record.flags) if outcome.record.flagged else "ok"
    n = p.done + tally.frames_written + len(tally.failed)
    _say(f"[{n}/{p.planned}] {outcome.sample_token} {state} | tokens sent this run: {tally.prompt_tokens} in, "
         f"{tally.completion_tokens} out | cost {tally.cost:.4f} | {time.monotonic() - started:.1f} s")
