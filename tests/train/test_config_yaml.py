"""A config YAML is read by occvla.train.yaml_reader: a key given twice is refused naming it and both
lines, an alias expansion ("billion laughs") is refused in one line before anything is validated, and
an error quoting a huge value stays one short line."""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import pytest

from occvla.cli import main
from occvla.train.config import load_yaml_config, read_yaml_mapping, set_dotted

# An error line a person can read; the fault pass measured 429 KB for one before values were cut.
_READABLE_CHARS = 1000


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "run.yaml"
    path.write_text(text)
    return path


def _laughs(levels: int) -> str:
    """`levels` anchors, each a list of nine aliases to the one before: 9**levels leaves."""
    lines = ["stage: vqvae", "lol0: &lol0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    lines += [f"lol{i}: &lol{i} [{', '.join([f'*lol{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "\n".join([*lines, f"max_steps: *lol{levels - 1}"]) + "\n"


def test_a_key_given_twice_is_refused_naming_it_and_both_lines(tmp_path):
    path = _write(tmp_path, "stage: vqvae\nmax_steps: 5\nseed: 1\nmax_steps: 7\n")
    with pytest.raises(ValueError, match=rf"^{path}: key 'max_steps' is given twice \(lines 2 and 4\)"):
        load_yaml_config(path)
    nested = _write(tmp_path, "stage: vqvae\noptim:\n  lr: 0.1\n  warmup_steps: 3\n  lr: 0.2\n")
    with pytest.raises(ValueError, match=r"key 'lr' is given twice \(lines 3 and 5\)"):
        load_yaml_config(nested)


def test_a_key_given_twice_in_a_set_value_is_refused_naming_its_columns():
    with pytest.raises(ValueError, match=r"^override 'optim': key 'lr' is given twice \(line 1, columns 2 and 9\)"):
        set_dotted({"stage": "vqvae"}, "optim={lr: 1, lr: 2}")


def test_a_merge_may_still_override_the_keys_it_brings_in(tmp_path):
    path = _write(tmp_path, "base: &base {lr: 1, eps: 2}\noptim: {<<: *base, lr: 3}\n")
    data = read_yaml_mapping(path)
    assert data["optim"] == {"lr": 3, "eps": 2}


def test_an_alias_bomb_is_refused_in_one_line_before_validation(tmp_path):
    """Nine levels (9**9 leaves) through `occvla train`: refused at once. A process of its own, with a
    time and memory bound, so that the code this guards against fails the test instead of eating the
    machine (before the bound: still running after 180 s; six levels took 2.6 GB)."""
    path = _write(tmp_path, _laughs(9))

    def bounded() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))

    done = subprocess.run([sys.executable, "-m", "occvla.cli", "train", "--config", str(path), "--data",
                           str(tmp_path), "--out", str(tmp_path / "run"), "--no-progress"],
                          capture_output=True, text=True, timeout=120, preexec_fn=bounded)
    assert done.returncode == 1, done.stderr[-2000:]
    assert done.stderr.splitlines() == [
        f"occvla train: error: {path}: its aliases expand to more than 20000 nodes (at line 6); "
        f"a config is a few hundred: refusing an alias expansion this large"]


def test_an_alias_inside_its_own_anchor_is_refused(tmp_path):
    path = _write(tmp_path, "stage: vqvae\nseed: &a [1, *a]\n")
    with pytest.raises(ValueError, match=rf"^{path}: an alias at line 2 refers to a node it is in"):
        read_yaml_mapping(path)


def test_an_expansion_under_the_bound_is_read(tmp_path):
    data = read_yaml_mapping(_write(tmp_path, _laughs(4)))  # 9**4 = 6561 leaves
    assert len(data["max_steps"]) == 9 and data["max_steps"][0][0][0] == ["lol"] * 9


@pytest.mark.parametrize(("text", "quoted"), [
    ("stage: vqvae\nmax_steps: [" + ", ".join(map(str, range(5000))) + "]\n",
     "TrainConfig.max_steps must be an int, got [0, 1, 2, 3"),
    ("stage: vqvae\nseed: '" + "x" * 200_000 + "'\n", "TrainConfig.seed must be an int, got 'xxx"),
    ("stage: vqvae\n? " + "y" * 50_000 + "\n: 1\n", "TrainConfig has unknown field(s) ['yyy"),
])
def test_an_error_quoting_a_huge_value_stays_one_readable_line(tmp_path, capsys, text, quoted):
    path = _write(tmp_path, text)
    assert main(["train", "--config", str(path), "--data", str(tmp_path), "--out", str(tmp_path / "run"),
                 "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and len(err) < _READABLE_CHARS, err[:2000]
    assert quoted in err and "characters)" in err


def test_a_syntax_error_is_one_line_with_its_line_and_column(tmp_path):
    path = _write(tmp_path, "stage: vqvae\nmax_steps: [1, 2\nseed: 3\n")
    with pytest.raises(ValueError) as info:
        load_yaml_config(path)
    assert str(info.value) == (f"{path}: not valid YAML: line 3, column 5: expected ',' or ']', but got ':' "
                               f"(while parsing a flow sequence)")
