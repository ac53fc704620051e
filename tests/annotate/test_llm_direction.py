"""--llm-direction: the third call's direction class per frame, and the summary's agreement with the
deterministic labeller per class (by the labeller's class), through the 127.0.0.1 server and on
hand-made records with several classes."""

from __future__ import annotations

from occvla.annotate.summary import direction_agreement
from occvla.core.meta_action import DirectionAction, MetaAction, VelocityAction
from occvla.data.annotated_cot import AnnotationRecord

from .helpers import annotate, lines, summary


def _row(frames: int, agree: int) -> dict:
    return {"frames": frames, "agree": agree, "rate": round(agree / frames, 4) if frames else None}


def _table(rows: dict[str, tuple[int, int]]) -> dict:
    table = {d.name: _row(*rows.get(d.name, (0, 0))) for d in DirectionAction}
    table["all"] = _row(sum(f for f, _ in rows.values()), sum(a for _, a in rows.values()))
    return table


def test_the_summary_counts_agreement_per_class_through_the_server(micro_world, llm, tmp_path):
    split = micro_world["prepared"] / "train"
    first = tmp_path / "a.jsonl"
    assert annotate(split, llm.url, first, "--llm-direction", "--concurrency", "1") == 0
    records = lines(first)
    truth = {r["meta_action"].split(", ")[-1] for r in records}
    assert truth == {"go straight."}  # the micro world's three frames (the oracle answers go straight)
    assert [r["llm_direction"] for r in records] == ["GO_STRAIGHT"] * 3
    assert summary(first)["llm_direction_agreement"] == _table({"GO_STRAIGHT": (3, 3)})

    # The same frames with an LLM that reads their future as a left turn: none agree.
    future = next(line for body in llm.bodies for part in body["messages"][0]["content"]
                  if "Classify the manoeuvre" in part.get("text", "") for line in [part["text"]])
    future = "\n".join(row for row in future.split("\n") if row.startswith("t = "))
    llm.truth_by_future[future] = DirectionAction.TURN_LEFT
    second = tmp_path / "b.jsonl"
    assert annotate(split, llm.url, second, "--llm-direction", "--concurrency", "1") == 0
    assert [r["llm_direction"] for r in lines(second)] == ["TURN_LEFT"] * 3
    assert summary(second)["llm_direction_agreement"] == _table({"GO_STRAIGHT": (3, 0)})
    assert summary(second)["this_run"]["direction_replies_unreadable"] == 0

    # Without --llm-direction no frame has one, and the table is empty.
    third = tmp_path / "c.jsonl"
    assert annotate(split, llm.url, third, "--concurrency", "1") == 0
    assert summary(third)["llm_direction_agreement"] == _table({})


def _record(token: str, direction: DirectionAction, llm: str | None, meta_text: str | None = None) -> AnnotationRecord:
    meta = meta_text if meta_text is not None else MetaAction(VelocityAction.MAINTAIN_SPEED, direction).to_text()
    return AnnotationRecord(sample_token=token, scene_name="scene-0001", split="train", model="m",
                            prompt_version="v1", image_size=512, description="", chain="", meta_action=meta,
                            past_meta_action="unknown", llm_direction=llm)


def test_agreement_is_counted_by_the_labellers_class():
    G, L, R, S = (DirectionAction.GO_STRAIGHT, DirectionAction.TURN_LEFT, DirectionAction.TURN_RIGHT,
                  DirectionAction.STOP)
    records = [
        _record("a", G, "GO_STRAIGHT"), _record("b", G, "GO_STRAIGHT"), _record("c", G, "TURN_LEFT"),
        _record("d", L, "TURN_LEFT"), _record("e", L, "CHANGE_LANE_LEFT"),
        _record("f", R, "TURN_RIGHT"),
        _record("g", S, None),  # no direction reply (unreadable, or no --llm-direction): not counted
        _record("h", G, "GO_STRAIGHT", meta_text="no action here"),  # a label that does not parse: not counted
    ]
    assert direction_agreement(records) == _table({"GO_STRAIGHT": (3, 2), "TURN_LEFT": (2, 1), "TURN_RIGHT": (1, 1)})
