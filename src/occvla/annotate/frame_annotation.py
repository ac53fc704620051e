"""One key frame through the LLM: the description (call 1, with the six views), the chain (call 2,
text only: the description, the past and the ground-truth actions), optionally the direction
(call 3, the future trajectory as text), and the checks. A reply that cannot be used (a refusal, an
empty reply, a chain that fails a check) makes a flagged record; a request that fails after the
client's retries makes no record (a re-run tries it again) and comes back as a failure."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from occvla.annotate.checks import check_chain, normalise_chain, refusal_of
from occvla.annotate.client import ChatClient, Reply, RequestFailed, image_part, text_part
from occvla.annotate.config import MAX_TOKENS, AnnotateConfig
from occvla.annotate.frames import view_data_urls
from occvla.annotate.prompts import PromptSet, description_text, direction_text, past_words, reasoning_text
from occvla.constants import KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction
from occvla.data.annotated_cot import AnnotationRecord
from occvla.data.records import FrameRecord


@dataclass(frozen=True)
class FrameOutcome:
    sample_token: str
    record: AnnotationRecord | None  # None: a request failed (see `failure`)
    failure: str | None
    new_prompt_tokens: int  # of replies sent in this run (cached ones cost nothing now)
    new_completion_tokens: int
    direction_reply: str | None = None  # call 3's raw text (for the summary's unreadable count)


def parse_direction(text: str) -> DirectionAction | None:
    """The one direction class the reply names, or None (none or several)."""
    words = re.sub(r"[^a-z ]+", " ", text.lower())
    words = " " + " ".join(words.split()) + " "
    found = [d for d in DirectionAction if f" {d.text} " in words]
    # "change lane left" holds no other class's words, but "turn left" is not inside it: unambiguous
    return found[0] if len(found) == 1 else None


class FrameAnnotator:
    def __init__(self, config: AnnotateConfig, prompts: PromptSet, client: ChatClient, dataroot: Path,
                 split_name: str):
        self.config, self.prompts, self.client, self.dataroot = config, prompts, client, dataroot
        self.split_name = split_name

    def annotate(self, frame: FrameRecord) -> FrameOutcome:
        replies: list[Reply] = []
        try:
            record, direction_reply = self._calls(frame, replies)
        except RequestFailed as exc:
            record, direction_reply, failure = None, None, str(exc)
        else:
            failure = None
        fresh = [r.reply for r in replies if not r.from_cache]
        return FrameOutcome(frame.sample_token, record, failure, sum(r.prompt_tokens for r in fresh),
                            sum(r.completion_tokens for r in fresh), direction_reply)

    def _chat(self, replies: list[Reply], content: list[dict], call: str) -> Reply:
        reply = self.client.chat(content, MAX_TOKENS[call])
        replies.append(reply)
        return reply

    def _calls(self, frame: FrameRecord, replies: list[Reply]) -> tuple[AnnotationRecord, str | None]:
        action, past = frame.meta_action, frame.past_meta_action
        images = [image_part(u, self.config.image_detail)
                  for u in view_data_urls(frame, self.dataroot, self.config.image_size)]
        first = self._chat(replies, [text_part(description_text(self.prompts)), *images], "description")
        description, chain = first.reply.text.strip(), ""
        unusable = refusal_of(first.reply.text, first.reply.refusal, first.reply.finish_reason)
        if unusable is None and not description:
            unusable = "empty reply: the description call returned no text"
        if unusable is not None:
            flags = (f"description {unusable}",)
        else:
            second = self._chat(replies, [text_part(reasoning_text(self.prompts, description, past, action))],
                                "reasoning")
            chain = normalise_chain(second.reply.text)
            unusable = refusal_of(second.reply.text, second.reply.refusal, second.reply.finish_reason)
            if unusable is None and not chain:
                unusable = "empty reply: the reasoning call returned no text"
            flags = ((f"chain {unusable}",) if unusable is not None
                     else check_chain(chain, description, action, past, frame.objects))
        direction, direction_reply = None, None
        if self.config.llm_direction:
            future = [xy for xy, ok in zip(frame.ego_future, frame.future_valid, strict=True) if ok]
            third = self._chat(replies, [text_part(direction_text(self.prompts, future, KEYFRAME_DT_S))], "direction")
            direction_reply = third.reply.text
            parsed = parse_direction(third.reply.text)
            direction = parsed.name if parsed is not None else None
        record = AnnotationRecord(
            sample_token=frame.sample_token, scene_name=frame.scene_name, split=self.split_name,
            model=self.config.model, prompt_version=self.prompts.version, image_size=self.config.image_size,
            description=description, chain=chain, meta_action=action.to_text(), past_meta_action=past_words(past),
            flags=tuple(flags), llm_direction=direction,
            prompt_tokens=sum(r.reply.prompt_tokens for r in replies),
            completion_tokens=sum(r.reply.completion_tokens for r in replies),
            cache_keys=tuple(r.key for r in replies))
        return record, direction_reply
