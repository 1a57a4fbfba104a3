"""Environments: the shared protocol, the built-in tabletop benchmark (`vampo.envs.tabletop`) and the MetaWorld
adapter (`vampo.envs.metaworld`, docs/metaworld.md)."""
