"""Fixtures for the CSM tests."""

from __future__ import annotations

import pytest
from csm_synth import SynthCamera, make_cameras


@pytest.fixture
def cameras() -> dict[str, SynthCamera]:
    return make_cameras()
