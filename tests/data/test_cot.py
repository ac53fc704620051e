import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from occvla.core.meta_action import DirectionAction, MetaAction, VelocityAction, parse_meta_action
from occvla.data.cot import (
    OBJECT_CLASSES,
    REGIONS,
    STATES,
    CoT,
    CoTConfig,
    CoTParseError,
    ObjectMention,
    build_cot,
    cot_prompt,
    format_cot,
    parse_cot,
    region_of,
)
from occvla.data.nuscenes_source import ObjectBox

actions = st.builds(MetaAction, st.sampled_from(list(VelocityAction)), st.sampled_from(list(DirectionAction)))
mentions = st.builds(
    ObjectMention,
    st.sampled_from(OBJECT_CLASSES),
    st.integers(0, 99),
    st.sampled_from(REGIONS),
    st.one_of(st.none(), st.sampled_from(STATES)),
)
# History None: a scene's first key frames, whose past is "unknown".
cots = st.builds(CoT, st.lists(mentions, max_size=6).map(tuple), st.one_of(st.none(), actions),
                 st.one_of(st.none(), mentions), actions)


@settings(max_examples=200, deadline=None)
@given(cots)
def test_every_cot_round_trips_exactly_through_its_text(cot):
    text = format_cot(cot)
    assert parse_cot(text) == cot
    assert format_cot(parse_cot(text)) == text
    # The lenient parser the planner uses agrees with the last line.
    assert parse_meta_action(text).action == cot.action


def _box(detection_name, x, y, attributes=(), visibility=4):
    return ObjectBox("inst", "vehicle.car", detection_name, tuple(attributes), (x, y, 0.8), (4.0, 1.8, 1.5),
                     0.0, (0.0, 0.0), 10, visibility)


def test_build_cot_describes_nearest_relevant_objects_and_the_lead_in_the_ego_lane():
    boxes = [
        _box("pedestrian", 3.0, -6.0, ["pedestrian.standing"]),  # 6.7 m, ahead right... bearing -63 deg
        _box("car", 12.2, 0.5, ["vehicle.moving"]),  # in the corridor
        _box("truck", -20.0, 0.0),  # behind, no attribute
        _box(None, 1.0, 1.0),  # not a detection class: never mentioned
        _box("bus", 50.0, 0.0),  # beyond the scene radius (30 m) and the lookahead (40 m)
        _box("car", 8.0, 0.0, visibility=1),  # hidden in the images: neither described nor the lead
    ]
    past = MetaAction(VelocityAction.MAINTAIN_SPEED, DirectionAction.GO_STRAIGHT)
    action = MetaAction(VelocityAction.DECELERATE, DirectionAction.GO_STRAIGHT)
    cot = build_cot(boxes, past, action, CoTConfig())
    assert format_cot(cot) == (
        "Scene: pedestrian 7 m ahead right (standing); car 12 m ahead (moving); truck 20 m behind.\n"
        "History: maintain speed, go straight.\n"
        "Reasoning: nearest object in the ego lane is car 12 m ahead (moving), so the ego vehicle will "
        "decelerate and go straight.\n"
        "Meta action: decelerate, go straight."
    )
    clear = build_cot([], past, past, CoTConfig())
    assert format_cot(clear).split("\n")[0] == "Scene: no relevant objects nearby."
    assert "the ego lane is clear, so the ego vehicle will maintain speed and go straight." in format_cot(clear)


def test_a_frame_without_enough_past_says_unknown_in_prompt_and_history():
    action = MetaAction(VelocityAction.ACCELERATE, DirectionAction.GO_STRAIGHT)
    text = format_cot(build_cot([], None, action, CoTConfig()))
    assert text.split("\n")[1] == "History: unknown."
    assert parse_cot(text).history is None and parse_cot(text).action == action
    assert cot_prompt(None) == ("Past meta action: unknown. Describe the scene and predict the ego vehicle's "
                                "meta action.")


def test_bearing_sectors_follow_the_ego_frame_x_forward_y_left():
    assert region_of(10, 0) == "ahead" and region_of(0, 10) == "left" and region_of(0, -10) == "right"
    assert region_of(-10, 0.1) == "behind" and region_of(5, 5) == "ahead left" and region_of(-5, -5) == "behind right"
    assert region_of(math.cos(0.39), math.sin(0.39)) == "ahead"  # 22.3 deg is still ahead


def test_malformed_cot_text_names_the_bad_part():
    good = format_cot(CoT((), MetaAction(VelocityAction(0), DirectionAction(0)), None,
                          MetaAction(VelocityAction(0), DirectionAction(0))))
    lines = good.split("\n")
    with pytest.raises(CoTParseError, match="4 lines"):
        parse_cot("\n".join(lines[:3]))
    with pytest.raises(CoTParseError, match="scene item 'unicorn 3 m ahead'"):
        parse_cot("\n".join(["Scene: unicorn 3 m ahead."] + lines[1:]))
    with pytest.raises(CoTParseError, match="reasoning concludes"):
        parse_cot("\n".join(lines[:3] + ["Meta action: accelerate, go straight."]))
    with pytest.raises(ValueError, match="CoTConfig.max_objects"):
        CoTConfig(max_objects=0)
