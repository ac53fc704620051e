import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from occvla.core.meta_action import DirectionAction, MetaAction, VelocityAction, parse_meta_action
from occvla.data.cot import (
    LIGHT_STATES,
    OBJECT_CLASSES,
    REGIONS,
    STATES,
    Cause,
    CauseKind,
    ControlMention,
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
distances = st.integers(0, 99)
causes = st.one_of(
    st.builds(Cause, st.just(CauseKind.IN_EGO_LANE), mentions),
    st.builds(Cause, st.just(CauseKind.TRAFFIC_LIGHT), st.builds(ControlMention, distances, st.sampled_from(LIGHT_STATES))),
    st.builds(Cause, st.just(CauseKind.STOP_SIGN), st.builds(ControlMention, distances)),
    st.builds(Cause, st.just(CauseKind.SPEED_LIMIT),
              st.builds(ControlMention, distances, limit_kmh=st.sampled_from((30, 40, 50)))),
)
# History None: a scene's first key frames, whose past is "unknown".
cots = st.builds(CoT, st.lists(mentions, max_size=6).map(tuple), st.one_of(st.none(), actions),
                 st.lists(causes, max_size=3).map(tuple), actions)


@settings(max_examples=200, deadline=None)
@given(cots)
def test_every_cot_round_trips_exactly_through_its_text(cot):
    text = format_cot(cot)
    assert parse_cot(text) == cot
    assert format_cot(parse_cot(text)) == text
    # The lenient parser the planner uses agrees with the last line.
    assert parse_meta_action(text).action == cot.action


def _box(detection_name, x, y, attributes=(), visibility=4, yaw=0.0, size_lwh=(4.0, 1.8, 1.5)):
    return ObjectBox("inst", "vehicle.car", detection_name, tuple(attributes), (x, y, 0.8), size_lwh,
                     yaw, (0.0, 0.0), 10, visibility)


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
        "Reasoning: a car 12 m ahead (moving) in the ego lane, so the ego vehicle will "
        "decelerate and go straight.\n"
        "Meta action: decelerate, go straight."
    )
    clear = build_cot([], past, past, CoTConfig())
    assert format_cot(clear).split("\n")[0] == "Scene: no relevant objects nearby."
    assert "the ego lane is clear, so the ego vehicle will maintain speed and go straight." in format_cot(clear)


DECELERATE = MetaAction(VelocityAction.DECELERATE, DirectionAction.GO_STRAIGHT)
MAINTAIN = MetaAction(VelocityAction.MAINTAIN_SPEED, DirectionAction.GO_STRAIGHT)


def _reasoning(boxes, action=DECELERATE) -> str:
    return format_cot(build_cot(boxes, MAINTAIN, action, CoTConfig())).split("\n")[2]


def test_the_reasoning_names_the_lead_car_in_the_ego_lane_and_ties_the_action_to_it():
    boxes = [_box("car", 18.3, 0.4, ["vehicle.moving"]), _box("car", 30.0, -0.2, ["vehicle.moving"]),
             _box("truck", 9.0, 3.5, ["vehicle.moving"])]  # nearer, but in the next lane
    assert _reasoning(boxes) == ("Reasoning: a car 18 m ahead (moving) in the ego lane, so the ego vehicle will "
                                 "decelerate and go straight.")
    cot = parse_cot(format_cot(build_cot(boxes, MAINTAIN, DECELERATE, CoTConfig())))
    assert cot.causes == (Cause(CauseKind.IN_EGO_LANE, ObjectMention("car", 18, "ahead", "moving")),)


def test_the_reasoning_says_clear_only_when_the_ego_lane_is_empty():
    assert _reasoning([], MAINTAIN) == ("Reasoning: the ego lane is clear, so the ego vehicle will maintain speed "
                                        "and go straight.")
    others = [_box("car", 15.0, 3.5, ["vehicle.moving"]),  # the next lane: 3.5 > 1.6 + 0.9
              _box("car", -8.0, 0.0, ["vehicle.moving"]),  # behind
              _box("car", 45.0, 0.0, ["vehicle.moving"]),  # beyond the 40 m lookahead
              _box("pedestrian", 12.0, -2.4, ["pedestrian.standing"], size_lwh=(0.7, 0.7, 1.75)),  # kerb
              _box("car", 20.0, 0.0, ["vehicle.moving"], visibility=1)]  # hidden in the images
    assert "the ego lane is clear" in _reasoning(others, MAINTAIN)


def test_the_ego_lane_takes_the_object_s_own_extent_crossing_pedestrians_and_blockers_included():
    crossing_car = _box("car", 14.0, 3.0, ["vehicle.moving"], yaw=math.pi / 2)  # its 4 m length spans the lane
    assert "a car 14 m ahead (moving) in the ego lane" in _reasoning([crossing_car])
    parallel = _box("car", 14.0, 3.0, ["vehicle.moving"])  # the same centre, driving in the next lane
    assert "the ego lane is clear" in _reasoning([parallel], MAINTAIN)
    walker = _box("pedestrian", 9.0, -1.5, ["pedestrian.moving"], size_lwh=(0.7, 0.7, 1.75))
    assert "a pedestrian 9 m ahead (moving) in the ego lane, so the ego vehicle will decelerate" in _reasoning([walker])
    blocker = _box("car", 25.0, 0.8, ["vehicle.parked"])
    assert "a car 25 m ahead (parked) in the ego lane" in _reasoning([blocker])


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
    good = format_cot(CoT((), MetaAction(VelocityAction(0), DirectionAction(0)), (),
                          MetaAction(VelocityAction(0), DirectionAction(0))))
    lines = good.split("\n")
    with pytest.raises(CoTParseError, match="4 lines"):
        parse_cot("\n".join(lines[:3]))
    with pytest.raises(CoTParseError, match="scene item 'unicorn 3 m ahead'"):
        parse_cot("\n".join(["Scene: unicorn 3 m ahead."] + lines[1:]))
    with pytest.raises(CoTParseError, match="reasoning cause 'a unicorn 3 m ahead in the ego lane'"):
        parse_cot("\n".join(lines[:2] + [lines[2].replace("the ego lane is clear", "a unicorn 3 m ahead in the ego lane")]
                            + lines[3:]))
    with pytest.raises(CoTParseError, match="reasoning concludes"):
        parse_cot("\n".join(lines[:3] + ["Meta action: accelerate, go straight."]))
    with pytest.raises(ValueError, match="CoTConfig.max_objects"):
        CoTConfig(max_objects=0)
