"""Shared fixtures: the embedded models and the ICT rig in ../shared (skipped when absent)."""

import os
from pathlib import Path

import pytest

from reference import io
from reference.ict import from_ict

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
