"""Time order: a key frame, a sweep (sample_data between key frames) or an ego pose whose timestamp is not
later than the one before it is refused naming both records; `--skip-bad` skips the frames whose window
spans that interval. (Two key frames sharing a timestamp were accepted: the devkit's centred-difference
box velocity at both doubled.) An annotation's prev / next must lie in an earlier / later sample."""

from __future__ import annotations

import pytest

from .boundaries_world import TABLES, copy_world, edit_record, key_data, strict_then_skip, table, train_chain


@pytest.mark.parametrize(("interval", "shift_us", "skipped"), [
    (1, 0, slice(0, 5)),  # frame 1 at frame 0's time: frames 0-4 read both (windows 4 back, 6 ahead)
    (7, -1, slice(1, 8)),  # the last frame before the one ahead of it: frames 1-7
])
def test_a_key_frame_not_later_than_the_one_before_is_refused_naming_both_samples(interval, shift_us, skipped,
                                                                                   tmp_path, capsys):
    world = copy_world(tmp_path)
    scene, chain = train_chain(world)
    before = next(s for s in table(world, "sample") if s["token"] == chain[interval - 1])["timestamp"]
    edit_record(world, "sample", chain[interval], timestamp=before + shift_us)
    message = (f"{world / TABLES}/sample.json record {chain[interval]!r} field 'timestamp' ({before + shift_us}) is "
               f"not later than that of record {chain[interval - 1]!r} ({before}), the key frame before it in "
               f"scene {scene!r}: timestamps must increase")
    summary = strict_then_skip(world, tmp_path, capsys, message)
    assert [s["key"] for s in summary["skipped"]] == chain[skipped]


def test_a_sweep_not_later_than_the_key_frame_before_it_is_refused_naming_both_sample_data(tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    key = key_data(world, chain[6], "LIDAR_TOP")
    sweep = next(d for d in table(world, "sample_data") if d["token"] == key["next"])
    assert not sweep["is_key_frame"]
    edit_record(world, "sample_data", sweep["token"], timestamp=key["timestamp"])
    message = (f"{world / TABLES}/sample_data.json record {sweep['token']!r} field 'timestamp' ({key['timestamp']}) "
               f"is not later than that of record {key['token']!r} ({key['timestamp']}), the LIDAR_TOP capture "
               "before it: timestamps must increase")
    summary = strict_then_skip(world, tmp_path, capsys, message)
    assert [s["key"] for s in summary["skipped"]] == chain[1:]  # the interval from frame 6 to 7


def test_an_ego_pose_not_later_than_the_one_of_the_capture_before_is_refused_naming_both(tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    key = key_data(world, chain[7], "CAM_FRONT")  # a pose no window reads: only the order check sees it
    sweep = next(d for d in table(world, "sample_data") if d["token"] == key["prev"])
    earlier = next(p for p in table(world, "ego_pose") if p["token"] == sweep["ego_pose_token"])
    edit_record(world, "ego_pose", key["ego_pose_token"], timestamp=earlier["timestamp"])
    message = (f"{world / TABLES}/ego_pose.json record {key['ego_pose_token']!r} field 'timestamp' "
               f"({earlier['timestamp']}) is not later than that of record {earlier['token']!r} "
               f"({earlier['timestamp']}), the ego pose of the CAM_FRONT capture before it: timestamps must increase")
    summary = strict_then_skip(world, tmp_path, capsys, message)
    assert [s["key"] for s in summary["skipped"]] == chain[1:]


def test_an_annotation_whose_prev_is_not_earlier_is_refused_naming_both(tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    anns = table(world, "sample_annotation")
    ann = next(a for a in anns if a["sample_token"] == chain[3] and a["prev"] and a["next"])
    later = next(a for a in anns if a["token"] == ann["next"])
    edit_record(world, "sample_annotation", ann["token"], prev=later["token"])  # the devkit's velocity: 0 / 0
    times = {s["token"]: s["timestamp"] for s in table(world, "sample")}
    message = (f"{world / TABLES}/sample_annotation.json record {ann['token']!r} field 'prev' points at annotation "
               f"{later['token']!r} of a sample at {times[chain[4]]}, not earlier than its own ({times[chain[3]]}): "
               "an instance's annotations must be in time order")
    summary = strict_then_skip(world, tmp_path, capsys, message)
    assert [s["key"] for s in summary["skipped"]] == [chain[3]]  # only its own frame reads its velocity
