"""The versioned prompt files (`prompts/<version>/*.txt`) and the text each call sends.

A prompt's wording is part of every record's provenance (`AnnotationRecord.prompt_version`) and of
every cache key (the full text is hashed), so an edit is a new version folder, never a change in place:
records written under v1 stay explained by v1's files. The files are read with importlib.resources,
so they load from the source tree and from an installed package alike (the installed package needs
them listed in pyproject's package-data).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

from occvla.constants import CAMERA_NAMES
from occvla.core.meta_action import DirectionAction, MetaAction
from occvla.data.cot import OBJECT_CLASSES, REGIONS, STATES, UNKNOWN_PAST_TEXT

DEFAULT_PROMPT_VERSION = "v1"
PROMPT_NAMES = ("description", "reasoning", "direction")


@dataclass(frozen=True)
class PromptSet:
    version: str
    description: str
    reasoning: str
    direction: str


def available_versions() -> tuple[str, ...]:
    root = resources.files("occvla.annotate") / "prompts"
    return tuple(sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(("_", "."))))


def load_prompts(version: str = DEFAULT_PROMPT_VERSION) -> PromptSet:
    folder = resources.files("occvla.annotate") / "prompts" / version
    if not folder.is_dir():
        raise ValueError(f"prompt version {version!r} does not exist (known: {', '.join(available_versions())})")
    texts = {}
    for name in PROMPT_NAMES:
        path = folder / f"{name}.txt"
        if not path.is_file():
            raise ValueError(f"prompt version {version!r} lacks {name}.txt (occvla/annotate/prompts/{version}/)")
        texts[name] = path.read_text(encoding="utf-8").strip()
    return PromptSet(version=version, **texts)


def _words(values) -> str:
    return ", ".join(f'"{v}"' for v in values)


def description_text(prompts: PromptSet) -> str:
    return prompts.description.format(cameras=", ".join(CAMERA_NAMES), regions=_words(REGIONS))


def past_words(past: MetaAction | None) -> str:
    return UNKNOWN_PAST_TEXT if past is None else f"{past.velocity.text}, {past.direction.text}"


def reasoning_text(prompts: PromptSet, description: str, past: MetaAction | None, action: MetaAction) -> str:
    return prompts.reasoning.format(
        description=description.strip(), past=past_words(past), action=past_words(action),
        velocity=action.velocity.text, direction=action.direction.text, action_line=action.to_text(),
        classes=_words(c.replace("_", " ") for c in OBJECT_CLASSES), regions=_words(REGIONS), states=_words(STATES))


def direction_text(prompts: PromptSet, future_xy: list[tuple[float, float]], dt_s: float) -> str:
    waypoints = "\n".join(f"t = {dt_s * (i + 1):.1f} s: x = {x:.1f}, y = {y:.1f}" for i, (x, y) in enumerate(future_xy))
    return prompts.direction.format(
        seconds=f"{dt_s * len(future_xy):g}", dt=f"{dt_s:g}", waypoints=waypoints,
        # The map lanes are not in a prepared split (its records are ego-frame); the trajectory alone.
        lanes="No lane map is given: judge from the trajectory alone.",
        directions=_words(d.text for d in DirectionAction), example=DirectionAction.GO_STRAIGHT.text)
