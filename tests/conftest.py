"""Shared fixtures: paths to the real recordings in ../shared/data."""
from __future__ import annotations

import pytest

from hit import paths


@pytest.fixture(scope="session")
def shared_data():
    d = paths.shared_data_dir()
    if not d.is_dir():
        pytest.fail(f"shared data not found at {d} (set HIT_EDGE_SHARED_DATA)")
    return d


@pytest.fixture(scope="session")
def us101_path(shared_data):
    return paths.us101_extract()


@pytest.fixture(scope="session")
def peachtree_path(shared_data):
    return paths.peachtree_native()
