"""The checks on a reply (occvla/annotate/checks.py), on hand-made frames: each failing check is a
flag naming what is wrong; a chain that passes them all has none."""

from __future__ import annotations

from occvla.annotate.checks import check_chain, distance_tolerance_m, mentions_in, normalise_chain
from occvla.annotate.frame_annotation import parse_direction
from occvla.core.meta_action import DirectionAction, MetaAction, VelocityAction
from occvla.data.frame_types import ObjectBox

GO = MetaAction(VelocityAction.MAINTAIN_SPEED, DirectionAction.GO_STRAIGHT)
SLOW = MetaAction(VelocityAction.DECELERATE, DirectionAction.GO_STRAIGHT)


def box(name: str, x: float, y: float, visibility: int = 4) -> ObjectBox:
    return ObjectBox("i" + name + str(x), "vehicle." + name, name, (), (x, y, 0.0), (4.0, 2.0, 1.5), 0.0,
                     (0.0, 0.0), 10, visibility)


def chain(scene: str, history: str = "maintain speed, go straight", action: MetaAction = SLOW) -> str:
    v, d = action.velocity.text, action.direction.text
    return "\n".join([f"Scene: {scene}.", f"History: {history}.",
                      f"Reasoning: the ego lane is clear, so the ego vehicle will {v} and {d}.", action.to_text()])


def test_a_chain_that_matches_the_annotations_has_no_flags():
    objects = (box("car", 12.0, 0.5), box("pedestrian", -20.0, 3.0))
    text = chain("car 12 m ahead; pedestrian 20 m behind")
    assert check_chain(text, "A car 12 m ahead, a pedestrian 20 m behind.", SLOW, GO, objects) == ()


def test_each_failed_check_is_a_flag():
    objects = (box("car", 6.0, 0.0), box("truck", 30.0, 0.0))
    flags = check_chain(chain("truck 14 m ahead; bus 9 m left", history="accelerate, turn left", action=GO),
                        "", SLOW, GO, objects)
    kinds = [f.split(":", 1)[0] for f in flags]
    assert kinds.count("meta action") == 1 and kinds.count("history") == 1
    assert any("truck 14 m" in f for f in flags)  # a truck exists, but at 30 m (tolerance 2.8 m)
    assert any("bus 9 m" in f for f in flags)  # no bus at all
    assert any(f.startswith("left out: the annotated car 6 m ahead") for f in flags)


def test_a_hidden_or_distant_object_need_not_be_described_and_unparseable_is_flagged():
    objects = (box("car", 6.0, 0.0, visibility=1), box("car", 0.0, 8.0), box("car", 15.0, 0.0))
    assert check_chain(chain("no relevant objects nearby"), "", SLOW, GO, objects) == ()
    (flag,) = check_chain("Scene: a busy road.\nMeta action: decelerate, go straight.", "", SLOW, GO, ())
    assert flag.startswith("unparseable chain: CoT must have 4 lines")


def test_free_text_mentions_tolerance_normalising_and_direction_replies():
    assert mentions_in("Two cars 12 m ahead and a traffic cone about 4.5 metres to the right.") == [
        ("car", 12.0), ("traffic_cone", 4.5)]
    assert distance_tolerance_m(5) == 2.0 and distance_tolerance_m(30) == 6.0
    assert normalise_chain("```\n  Scene: x.  \n\nHistory: y.\n```\n") == "Scene: x.\nHistory: y."
    assert parse_direction("Change lane left.") == DirectionAction.CHANGE_LANE_LEFT
    assert parse_direction("turn left") == DirectionAction.TURN_LEFT
    assert parse_direction("either stop or go straight") is None
