"""`occvla annotate` against an OpenAI-compatible server on 127.0.0.1 (real HTTP, the real openai
client): the client's own retries on 429 / 5xx / timeouts, replies that cannot be used (malformed,
refused, a wrong meta action), the reply cache, the token and cost count, --max-cost, --dry-run."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from occvla.data.annotated_cot import choose_chains, read_annotations

from .helpers import annotate, annotate_subprocess, lines, summary
from .llm_server import USAGE

ONE = ("--concurrency", "1", "--max-frames", "1")


def test_429s_and_a_500_are_retried_by_the_client_and_the_frame_is_written(micro_world, llm, tmp_path):
    llm.script = ["429", "429", "500"]
    out = tmp_path / "a.jsonl"
    assert annotate(micro_world["prepared"] / "train", llm.url, out, *ONE) == 0
    (record,) = lines(out)
    assert record["flags"] == [] and record["chain"].endswith(record["meta_action"])
    assert len(llm.bodies) == 3 + 2  # three refused tries of call 1, then calls 1 and 2
    assert summary(out)["this_run"]["requests_sent"] == 2  # the client's retries are one request to us


def test_a_reply_slower_than_the_timeout_is_retried(micro_world, tmp_path):
    from .llm_server import OracleLLM

    with OracleLLM(micro_world["truth"], sleep_s=1.5) as llm:
        llm.script = ["sleep"]
        out = tmp_path / "a.jsonl"
        assert annotate(micro_world["prepared"] / "train", llm.url, out, *ONE, "--timeout", "0.5") == 0
        assert len(llm.bodies) == 3 and lines(out)[0]["flags"] == []


def test_a_malformed_reply_is_a_reported_failure_that_a_rerun_retries(micro_world, llm, tmp_path, capsys):
    llm.script = ["malformed"]
    out = tmp_path / "a.jsonl"
    assert annotate(micro_world["prepared"] / "train", llm.url, out, *ONE) == 1
    assert lines(out) == []  # no record: nothing that looks done
    failed = summary(out)["this_run"]["failed"]
    assert len(failed) == 1 and "malformed reply" in next(iter(failed.values()))
    assert "FAILED (malformed reply" in capsys.readouterr().out
    assert annotate(micro_world["prepared"] / "train", llm.url, out, *ONE) == 0
    assert len(lines(out)) == 1


def test_a_refusal_is_a_flagged_record_not_a_crash(micro_world, llm, tmp_path):
    llm.script = ["refusal"]
    out = tmp_path / "a.jsonl"
    assert annotate(micro_world["prepared"] / "train", llm.url, out, "--concurrency", "1") == 0
    records = lines(out)
    assert len(records) == 3
    refused = [r for r in records if r["flags"]]
    assert len(refused) == 1 and refused[0]["flags"][0].startswith("description refusal:")
    assert refused[0]["chain"] == "" and len(llm.bodies) == 1 + 2 + 2  # no reasoning call after a refusal
    assert summary(out)["flagged_by_reason"] == {"description refusal": 1}


def test_a_chain_with_the_wrong_meta_action_is_kept_flagged_and_not_chosen(micro_world, llm, tmp_path):
    llm.script = ["none", "wrong_action"]  # call 1 as usual, call 2 ends in another action
    out = tmp_path / "a.jsonl"
    assert annotate(micro_world["prepared"] / "train", llm.url, out, "--concurrency", "1") == 0
    records = read_annotations(out)
    flagged = [r for r in records.values() if r.flagged]
    assert len(flagged) == 1 and any(f.startswith("meta action: the chain says") for f in flagged[0].flags)
    chosen, excluded = choose_chains(records, {})
    assert set(excluded) == {flagged[0].sample_token} and len(chosen) == 2


def test_a_second_run_is_served_from_the_cache(micro_world, llm, tmp_path):
    cache = tmp_path / "cache"
    first, second = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    split = micro_world["prepared"] / "train"
    # one frame at a time: the three frames' futures read alike, so their direction requests are one
    assert annotate(split, llm.url, first, "--cache-dir", str(cache), "--llm-direction", "--concurrency", "1") == 0
    sent = len(llm.bodies)
    assert sent == 3 * 3 - 2
    assert annotate(split, llm.url, second, "--cache-dir", str(cache), "--llm-direction") == 0
    assert len(llm.bodies) == sent  # the server saw no request
    assert read_annotations(first) == read_annotations(second)
    assert summary(second)["this_run"]["requests_sent"] == 0 and summary(second)["this_run"]["cost"] == 0


def test_tokens_and_cost_are_counted_from_the_replies_usage(micro_world, llm, tmp_path, capsys):
    out = tmp_path / "a.jsonl"
    assert annotate(micro_world["prepared"] / "train", llm.url, out, "--price-per-1k-input", "2.5",
                    "--price-per-1k-output", "10") == 0
    prompt = 3 * (USAGE["description"][0] + USAGE["reasoning"][0])
    completion = 3 * (USAGE["description"][1] + USAGE["reasoning"][1])
    run = summary(out)["this_run"]
    assert (run["prompt_tokens"], run["completion_tokens"]) == (prompt, completion)
    assert abs(run["cost"] - (prompt * 2.5 + completion * 10) / 1000) < 1e-9
    assert f"cost {run['cost']:.4f}" in capsys.readouterr().out.strip().splitlines()[-2]
    assert all(r["prompt_tokens"] == prompt // 3 for r in lines(out))


def test_max_cost_stops_after_the_frames_in_flight_and_says_how_far(micro_world, llm, tmp_path, capsys):
    out = tmp_path / "a.jsonl"
    rc = annotate(micro_world["prepared"] / "train", llm.url, out, "--concurrency", "1", "--price-per-1k-input", "1",
                  "--max-cost", "0.001")
    assert rc == 3 and len(lines(out)) == 1
    err = capsys.readouterr().err
    assert "stopped by --max-cost 0.001" in err and "1 of 3 frames are in" in err
    assert summary(out)["this_run"]["stopped_by_max_cost"] is True


def test_dry_run_estimates_tokens_and_sends_nothing(micro_world, llm, tmp_path, capsys):
    out = tmp_path / "a.jsonl"
    assert annotate(micro_world["prepared"] / "train", llm.url, out, "--dry-run", "--price-per-1k-input", "1") == 0
    estimate = json.loads(capsys.readouterr().out)
    assert llm.bodies == [] and not out.exists()
    # 6 views of 112 x 63 px: one 512 px tile each, 85 + 170 tokens (OpenAI's rule)
    assert estimate["frames"] == 3 and estimate["prompt_tokens"] > 3 * 6 * 255
    assert estimate["cost"] == estimate["prompt_tokens"] / 1000


def test_the_api_key_reaches_the_server_and_never_the_output(micro_world, llm, tmp_path):
    key = "sk-test-0123456789abcdefSECRET"
    out = tmp_path / "a.jsonl"
    proc = annotate_subprocess(micro_world["prepared"] / "train", llm.url, out, "--max-frames", "1",
                               env={"OCCVLA_LLM_API_KEY": key}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert all(h["authorization"] == f"Bearer {key}" for h in llm.headers)
    assert "API key from $OCCVLA_LLM_API_KEY" in stdout
    written = [stdout, stderr] + [p.read_text() for p in tmp_path.rglob("*") if p.is_file()]
    assert not any(key in text for text in written)


def test_without_openai_the_command_names_the_extra(micro_world, tmp_path):
    code = ("import sys; sys.modules['openai'] = None; from occvla.cli import main; "
            f"sys.exit(main(['annotate', {str(micro_world['prepared'] / 'train')!r}, '--endpoint', 'http://127.0.0.1:9/v1', "
            f"'--model', 'm', '--out', {str(tmp_path / 'a.jsonl')!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1] == "occvla annotate needs the openai client: pip install 'occvla[annotate]'"
