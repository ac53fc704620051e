from pathlib import Path

import pytest

# CI clones the repo beside a copy of shared/: <repo>/../shared.
SHARED_DIR = Path(__file__).resolve().parents[2] / ".." / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return SHARED_DIR
