"""Checks shared by the map-file tests (test_sparse_files, test_sparse_calibration_files)."""

from __future__ import annotations

from pathlib import Path

import pytest

from orasis_uncertainty.mapping.persistence import load_store
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore


def assert_refused_unchanged(path: Path, message: str, also_load_store: bool = True) -> None:
    """Loading ``path`` raises a ValueError saying it is not a saved store and naming
    ``message``; the file's bytes are the same afterwards."""
    content = path.read_bytes()
    with pytest.raises(ValueError, match="is not a saved TransformStore") as info:
        SparseTransformStore.load(path)
    assert message in str(info.value)
    if also_load_store:
        with pytest.raises(ValueError, match="is not a saved TransformStore"):
            load_store(path)
    assert path.read_bytes() == content
