"""The committed reports and results (results/ablation_small/ and ablation_v2/, the base's card and records) name no
absolute path of the machine they were made on: their paths are relative to their run folder or to the
checkout (occvla.experiments.report_paths)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
# An absolute path of a machine: a POSIX root folder a checkout or a temporary directory lives under.
MACHINE_PATH = re.compile(r"(?<![\w.~-])/(?:home|work|tmp|root|Users|mnt|private|var|opt|srv|scratch)/")
COMMITTED = [REPO / "results" / report / name for report in ("ablation_small", "ablation_v2")
             for name in ("ablation.md", "ablation.json", "ablation_config.json", "progress.log")]
COMMITTED += [REPO / "base" / "tiny-synthetic" / name for name in ("README.md", "check_slice.json")]
COMMITTED += sorted((REPO / "base" / "tiny-synthetic" / "vqvae").rglob("*.json"))


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: p.relative_to(REPO).as_posix())
def test_the_committed_reports_name_no_path_of_the_machine_they_were_made_on(path):
    text = path.read_text()
    found = sorted({text[m.start():m.start() + 60].split('"')[0].split("`")[0] for m in MACHINE_PATH.finditer(text)})
    assert not found, f"{path.relative_to(REPO)} names {len(found)} absolute path(s), e.g. {found[:3]}"
    assert str(REPO) not in text
