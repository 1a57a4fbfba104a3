"""Fixtures for the MetaWorld tests: skip without MuJoCo/MetaWorld or without a GL backend (with the reason)."""

import hashlib

import numpy as np
import pytest


@pytest.fixture(scope="session")
def mw():
    """MuJoCo and MetaWorld importable (physics only; no GL needed)."""
    try:
        import metaworld  # noqa: F401  (imports mujoco, which loads the GL backend named by MUJOCO_GL)
    except Exception as e:  # ImportError, or a GL backend library that fails to load
        pytest.skip(f"MuJoCo/MetaWorld not importable here ({type(e).__name__}: {e}); pip install metaworld")


@pytest.fixture(scope="session")
def gl(mw):
    """An offscreen GL context can be created here (MUJOCO_GL=egl or osmesa)."""
    from vampo.envs.metaworld.render import gl_available

    ok, why = gl_available()
    if not ok:
        pytest.skip(f"no OpenGL backend for MuJoCo offscreen rendering: {why}")
    return why


class HashEncoder:
    """Deterministic stand-in for the sentence encoder; records what it was asked to embed."""

    dim = 384

    def __init__(self):
        self.seen: list[str] = []

    def encode(self, texts):
        self.seen += list(texts)
        out = [np.random.default_rng(int(hashlib.md5(t.encode()).hexdigest()[:8], 16)).normal(size=384) for t in texts]
        return np.asarray(out, np.float32).reshape(-1, 384)


@pytest.fixture
def encoder():
    return HashEncoder()
