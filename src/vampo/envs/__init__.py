"""Environments: the shared protocol and the built-in tabletop benchmark (`vampo.envs.tabletop`)."""
