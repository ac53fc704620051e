from hypothesis import given, settings
from hypothesis import strategies as st

from occvla.core.meta_action import (
    FALLBACK_META_ACTION,
    DirectionAction,
    MetaAction,
    VelocityAction,
    parse_meta_action,
)

ALL_ACTIONS = [MetaAction(v, d) for v in VelocityAction for d in DirectionAction]


def test_every_meta_action_round_trips_through_its_text():
    for action in ALL_ACTIONS:
        parsed = parse_meta_action("The road ahead is clear.\n" + action.to_text())
        assert parsed.parsed and parsed.action == action
        assert MetaAction.from_joint_id(action.joint_id) == action


def test_the_last_meta_action_line_wins_and_case_and_spacing_are_forgiven():
    text = "Meta action: accelerate, go straight.\nmeta   ACTION :  Decelerate ,  change\nlane  right"
    parsed = parse_meta_action(text)
    assert parsed.action == MetaAction(VelocityAction.DECELERATE, DirectionAction.CHANGE_LANE_RIGHT)


def test_unreadable_text_gives_the_flagged_fallback():
    for text in ["", "Meta action: fly, go straight.", "meta action accelerate turn left", None]:
        parsed = parse_meta_action(text)
        assert not parsed.parsed and parsed.action == FALLBACK_META_ACTION


@settings(max_examples=300, deadline=None)
@given(prefix=st.text(), suffix=st.text(), index=st.integers(0, len(ALL_ACTIONS) - 1))
def test_parser_never_raises_and_finds_an_embedded_action(prefix, suffix, index):
    parse_meta_action(prefix + suffix)  # arbitrary text: must not raise
    action = ALL_ACTIONS[index]
    # A meta-action line followed by text that itself holds no meta action is always recovered.
    if not parse_meta_action(suffix).parsed and not suffix[:1].isalnum():
        parsed = parse_meta_action(prefix + "\n" + action.to_text() + suffix)
        assert parsed.parsed and parsed.action == action
