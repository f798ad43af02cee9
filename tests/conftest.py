"""Shared fixtures: the embedded models and the ICT rig in ../shared (skipped when absent)."""

import os
from pathlib import Path

# Under pytest-xdist (the default run: one worker per core) each worker's BLAS and PARDISO get one
# thread, so that workers times threads equals the cores; set before NumPy loads its BLAS.
if os.environ.get("PYTEST_XDIST_WORKER"):
    for _name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(_name, "1")

import pytest  # noqa: E402

from reference import io  # noqa: E402
from reference.ict import from_ict  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("REFERENCE_SHARED", REPO.parent / "shared"))
ICT_PATH = SHARED / "ict_face" / "ict_face.npz"


@pytest.fixture(scope="session")
def tiny():
    return io.load_default("tiny")


@pytest.fixture(scope="session")
def small():
    return io.load_default("small")


@pytest.fixture(scope="session")
def ict_path():
    if not ICT_PATH.exists():
        pytest.skip(f"the ICT face rig is not at {ICT_PATH} (set REFERENCE_SHARED to the shared folder)")
    return ICT_PATH


@pytest.fixture(scope="session")
def ict(ict_path):
    return from_ict(ict_path)


@pytest.fixture(scope="session")
def ict_anatomy(ict):
    from reference import builder

    return builder.build(ict)
