"""`occvla annotate` killed with SIGKILL mid-run and run again: every frame is in the file exactly
once, and no request of a frame the first run finished is sent again (its replies are cached the
moment they arrive, before the frame's line is written)."""

from __future__ import annotations

import signal
import subprocess
import time

from .helpers import annotate, annotate_subprocess, lines, summary
from .llm_server import OracleLLM


def test_a_run_killed_mid_way_resumes_without_repeating_finished_frames(micro_world, tmp_path):
    out = tmp_path / "a.jsonl"
    split = micro_world["prepared"] / "train"
    with OracleLLM(micro_world["truth"], delay_s=0.4) as llm:
        proc = annotate_subprocess(split, llm.url, out, "--concurrency", "1", stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while not (out.is_file() and out.read_text().count("\n") >= 1):
            assert proc.poll() is None, "the run ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        finished = lines(out)
        assert 1 <= len(finished) < 3
        sent_before = len(llm.bodies)
        finished_keys = {k for r in finished for k in r["cache_keys"]}
        assert annotate(split, llm.url, out) == 0
        resent = llm.keys()[sent_before:]
    tokens = [r["sample_token"] for r in lines(out)]
    assert sorted(tokens) == sorted(r.sample_token for r in micro_world["records"])  # each exactly once
    assert not finished_keys & set(resent)
    assert summary(out)["this_run"]["frames_already_done"] == len(finished)


def test_a_torn_last_line_is_cut_and_its_frame_redone(micro_world, llm, tmp_path, capsys):
    out = tmp_path / "a.jsonl"
    split = micro_world["prepared"] / "train"
    assert annotate(split, llm.url, out, "--max-frames", "2") == 0
    text = out.read_text()
    out.write_text(text[: len(text) - 40])  # the second line torn, as a writer killed mid-line leaves it
    sent = len(llm.bodies)
    assert annotate(split, llm.url, out) == 0
    assert "cut a torn last line" in capsys.readouterr().out
    records = lines(out)  # every line is whole JSON again
    assert len(records) == len({r["sample_token"] for r in records}) == 3
    assert len(llm.bodies) == sent + 2  # the torn frame's replies came from the cache; only the new frame was sent
