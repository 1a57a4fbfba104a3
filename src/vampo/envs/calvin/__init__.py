"""Real CALVIN (mees/calvin_env) behind our protocol: adapter, simulator, experts, data, plug-in (docs/calvin.md)."""

from vampo.envs.calvin.adapter import (
    CALVIN_INSTALL_HELP,
    CalvinOracle,
    CalvinVecEnv,
    calvin_annotations,
    calvin_obs,
    calvin_sequences,
    make_calvin_env,
)

__all__ = [
    "CALVIN_INSTALL_HELP",
    "CalvinOracle",
    "CalvinVecEnv",
    "calvin_annotations",
    "calvin_obs",
    "calvin_sequences",
    "make_calvin_env",
]
