"""A learned video action policy as the controller an environment's episode or chain loop drives."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch


def uses_sentence_embeddings(policy: Any) -> bool:
    """Whether `policy` reads MiniLM sentence embeddings (`lang_emb`) rather than instruction strings (CLIP)."""
    return getattr(getattr(policy, "text_encoder", None), "kind", "minilm") != "clip"


def policy_device(policy: Any) -> torch.device:
    """The device of a learned policy's weights (CPU for one without parameters)."""
    if hasattr(policy, "_device"):
        return policy._device()
    params = policy.parameters() if hasattr(policy, "parameters") else iter(())
    return next(params, torch.empty(0)).device


FEATURE_DTYPES = {"fp32": None, "bf16": torch.bfloat16}


def chain_seed(seed: int, chain: int) -> int:
    """The seed of chain `chain`'s own noise generator: one stream per (run seed, chain), independent across chains."""
    return int(np.random.SeedSequence([seed, chain]).generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def derangement(n: int, rng: np.random.Generator) -> np.ndarray:
    """A random permutation of range(n) that moves every index (identity for n = 1: nothing to swap with)."""
    if n < 2:
        return np.arange(n)
    order = rng.permutation(n)
    while (order == np.arange(n)).any():  # for n ≥ 2 about e⁻¹ of the draws succeed
        order = rng.permutation(n)
    return order


class PolicyController:
    """A learned policy with `predict_actions(obs_batch, lang_batch, generator) -> (B, K, 7)`.

    `instruction(task)` is the sentence the environment gives the policy for a (sub)task (the tabletop's evaluation
    paraphrases, MetaWorld's task sentences, CALVIN's validation annotations); the policy reads it as the string
    (CLIP-conditioned policies) or as its MiniLM embedding from `encoder`, computed once per subtask. Only the
    envs that need a new chunk are passed to the policy, in one batched call.

    `execute` actions of each chunk run before the policy is asked again (0: the whole chunk). `shuffle_features`
    (a diagnostic) hands each env another env's first-step features at every call, keeping its instruction and
    proprioception: a policy that acts on what its VPM sees then fails. `feature_dtype` "bf16" runs the VPM's first
    step under bfloat16 autocast.

    Each env draws its noise (the VPM's x_T, the AGM's) from its own generator, seeded by the run's seed and its
    chain's index `first + i` (`first`: the batch's first chain): a chain's draws do not depend on the batch size,
    the workers, or what the other chains of its batch do, so two policies evaluated on the same chains meet the
    same noise chain by chain (docs/design.md §12).
    """

    def __init__(self, policy: Any, n: int, encoder: Any, cameras: Sequence[str], instruction: Callable[[str], str],
                 seed: int = 0, execute: int = 0, shuffle_features: bool = False,
                 feature_dtype: str = "fp32", first: int = 0):  # fmt: skip
        if execute < 0:
            raise ValueError(f"execute must be >= 0 (0: the whole chunk), got {execute}")
        if feature_dtype not in FEATURE_DTYPES:
            raise ValueError(f"feature_dtype must be one of {list(FEATURE_DTYPES)}, got {feature_dtype!r}")
        self.execute = execute
        # only passed on when not fp32, so policies without the keyword (test doubles, other heads) keep working
        self.extra = {} if feature_dtype == "fp32" else {"feature_autocast": FEATURE_DTYPES[feature_dtype]}
        self.shuffle = np.random.default_rng(seed) if shuffle_features else None
        self.policy = policy
        self.encoder = encoder
        self.cameras = tuple(cameras)
        self.embed = uses_sentence_embeddings(policy)
        if self.embed and encoder is None:
            raise ValueError("this policy reads sentence embeddings (lang_emb): pass a sentence encoder")
        self.lang = np.zeros((n, encoder.dim), np.float32) if self.embed else None
        self.texts = [""] * n
        # On the policy's device: its x_T and AGM noise are drawn there (a CPU generator cannot draw CUDA noise).
        device = policy_device(policy)
        self.generators = [torch.Generator(device=device).manual_seed(chain_seed(seed, first + i)) for i in range(n)]
        self._instruction = instruction

    def begin(self, state: Mapping[str, np.ndarray], tasks: Sequence[str | None], mask: np.ndarray) -> None:
        idx = np.flatnonzero(mask)
        if idx.size:
            texts = [self._instruction(tasks[i]) for i in idx]
            for i, t in zip(idx, texts, strict=True):
                self.texts[i] = t
            if self.embed:
                self.lang[idx] = self.encoder.encode(texts)

    def act(self, obs: Mapping[str, np.ndarray], state: Mapping[str, np.ndarray], mask: np.ndarray) -> np.ndarray:
        idx = np.flatnonzero(mask)
        batch = {cam: obs[cam][idx] for cam in self.cameras}
        if "robot_obs" in obs:  # proprioception, for heads that read it
            batch["robot_obs"] = np.asarray(obs["robot_obs"])[idx]
        lang = self.lang[idx] if self.embed else [self.texts[i] for i in idx]
        extra = dict(self.extra)
        if self.shuffle is not None:
            extra["feature_order"] = torch.as_tensor(derangement(len(idx), self.shuffle))
        gens = [self.generators[i] for i in idx]
        chunk = self.policy.predict_actions(batch, lang, gens, **extra)  # (b, K, 7)
        chunk = chunk.detach().cpu().numpy() if isinstance(chunk, torch.Tensor) else np.asarray(chunk)
        if self.execute:
            chunk = chunk[:, : self.execute]
        out = np.zeros((mask.shape[0], chunk.shape[1], 7), np.float32)
        out[idx] = chunk
        return out
