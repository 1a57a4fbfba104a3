"""Fixtures of the stage tests: a tiny VPM and a latent cache on disk."""

from __future__ import annotations

from pathlib import Path

import pytest
from tiny_stage import vpm_and_cache


@pytest.fixture(scope="session")
def cache(tmp_path_factory) -> Path:
    """A seeded tiny VPM (with its VAE) at root/vpm and a latent cache of 8 synthetic windows at root/c."""
    root = tmp_path_factory.mktemp("kill")
    vpm_and_cache(root, 8)
    return root
