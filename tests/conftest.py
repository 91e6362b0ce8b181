"""Shared fixtures: where the real datasets are, and whether their absence is a failure."""

from __future__ import annotations

import os
from pathlib import Path

# One BLAS thread, as the CLI does (lineslam.cli.limit_blas_threads): the filter's products are
# small, and BLAS threads spinning against the other tests' processes slow them by ~20×.
# Set before anything imports numpy.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import pytest  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]


def _data_root() -> Path:
    return Path(os.environ.get("LINESLAM_DATA", REPO_ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The shared real-data folder; skips when absent, fails when LINESLAM_REQUIRE_DATA=1."""
    root = _data_root()
    if not root.is_dir():
        if os.environ.get("LINESLAM_REQUIRE_DATA") == "1":
            pytest.fail(f"LINESLAM_REQUIRE_DATA=1 but the dataset folder {root} is missing")
        pytest.skip(f"dataset folder {root} not found (set LINESLAM_DATA)")
    return root


def dataset(data_dir: Path, relative: str) -> Path:
    """One file or folder of the shared data; skip or fail like ``data_dir`` when it is absent."""
    path = data_dir / relative
    if not path.exists():
        if os.environ.get("LINESLAM_REQUIRE_DATA") == "1":
            pytest.fail(f"LINESLAM_REQUIRE_DATA=1 but {path} is missing")
        pytest.skip(f"{path} not found")
    return path
