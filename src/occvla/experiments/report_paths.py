"""How a report or a results file names a path, so that one read on another machine says nothing about
the machine it was made on (its checkout, its user's folders, its temporary directories) and its paths
still lead somewhere: relative to the folder the report describes (the run folder) where the path is
inside it, else relative to the project checkout where it is inside that (the shipped base), else as
given. The files a run reads back to decide what to reuse keep their absolute paths (a run's
config.json); only what a person reads is written this way. No heavy imports."""

from __future__ import annotations

from pathlib import Path
from typing import Any

_SOURCE_ROOT = Path(__file__).resolve().parents[3]
# The checkout this source tree is in (pyproject.toml beside src/); None for an installed package,
# whose site-packages folder is no project a reader has.
CHECKOUT: Path | None = _SOURCE_ROOT if (_SOURCE_ROOT / "pyproject.toml").is_file() else None
# What a report says of its paths (ablation.json's "paths").
PATHS_NOTE = ("relative to this folder where inside it, else to the project checkout (where base/ and "
              "configs/ are), else as given")
# A TrainConfig's path fields: what a run's resolved config names on disk.
TRAIN_PATH_FIELDS = ("model_config", "backbone_dir", "init_from", "vqvae_from")


def portable_path(path: str | Path, run_dir: str | Path | None = None) -> str:
    """`path` as a report writes it (POSIX separators): relative to `run_dir` where inside it, else to
    the checkout where inside it ("." for the folder itself), else as given."""
    target = Path(path).resolve()
    for root in (run_dir, CHECKOUT):
        if root is not None and target.is_relative_to(Path(root).resolve()):
            return target.relative_to(Path(root).resolve()).as_posix()
    return Path(path).as_posix()


def portable_fields(data: dict[str, Any], fields: tuple[str, ...],
                    run_dir: str | Path | None = None) -> dict[str, Any]:
    """A copy of `data` with each of `fields` that holds a path written by `portable_path`."""
    return {k: portable_path(v, run_dir) if k in fields and isinstance(v, str) else v for k, v in data.items()}
