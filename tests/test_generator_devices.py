"""Noise is drawn where it is used: no CPU generator meets a CUDA tensor.

On a GPU, `torch.randn(..., generator=cpu_generator, device="cuda")` raises "Expected a 'cuda' device type for
generator". Two guards, both CPU-checkable: (1) every `torch.Generator(...)` and every seeded draw in src/ names
its device, except the CPU-by-design sites listed here with their reason; (2) a runtime guard (the
`rng_device_guard` fixture of tests/conftest.py) asserts generator device == tensor device in every draw of the
runs that test the stages (rollout, post-train, train-agm, `predict_actions`; tests/pipeline/test_devices.py).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch

SRC = Path(__file__).resolve().parents[1] / "src" / "vampo"
DRAWS = {"randn", "rand", "randint", "randperm", "normal", "multinomial"}
# (file relative to src/vampo, enclosing function or class) → why a CPU generator is right there
CPU_BY_DESIGN = {
    ("diffusion/selfcheck.py", "selfcheck_rows"): "a float64 self-check of the samplers on the CPU",
    ("rl/grpo.py", "ConditionSampler._epoch"): "a permutation of dataset indices (Python ints)",
    ("rl/toy.py", "SyntheticLatents.__init__"): "the toy dataset is built on the CPU",
    ("rl/toy.py", "SyntheticLatents.__getitem__"): "the toy dataset is built on the CPU",
    ("analysis.py", "action_feature_jacobian"): "the projection is drawn on the CPU, then moved",
    ("eval/coupling.py", "policy_jacobians"): "the random projection's generator (see analysis.py)",
}


def _calls_without_device() -> list[tuple[str, str, int, str]]:
    """(file, enclosing qualname, line, call) of Generator()s and seeded draws that name no device."""
    found = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        tree = ast.parse(path.read_text())

        def visit(node: ast.AST, scope: list[str], rel: str = rel) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                    visit(child, [*scope, child.name])
                    continue
                if isinstance(child, ast.Call) and isinstance(child.func, ast.Attribute):
                    name = child.func.attr
                    owner = child.func.value
                    is_torch = isinstance(owner, ast.Name) and owner.id == "torch"
                    kwargs = {k.arg for k in child.keywords}
                    if is_torch and name == "Generator" and "device" not in kwargs and not child.args:
                        found.append((rel, ".".join(scope), child.lineno, "torch.Generator()"))
                    if is_torch and name in DRAWS and "generator" in kwargs and "device" not in kwargs:
                        found.append((rel, ".".join(scope), child.lineno, f"torch.{name}(generator=…)"))
                visit(child, scope)

        visit(tree, [])
    return found


def test_every_generator_and_seeded_draw_names_its_device():
    bad = [f"{f}:{line} in {q or '<module>'}: {call}" for f, q, line, call in _calls_without_device()
           if (f, q) not in CPU_BY_DESIGN]  # fmt: skip
    why = "name the device (the tensors' own) or add the site to CPU_BY_DESIGN with a reason"
    assert not bad, why + ":\n" + "\n".join(bad)


def test_the_cpu_by_design_list_has_no_stale_entries():
    sites = {(f, q) for f, q, _, _ in _calls_without_device()}
    assert set(CPU_BY_DESIGN) <= sites


def test_the_runtime_guard_fires_on_a_mismatch(rng_device_guard):
    with pytest.raises(AssertionError, match="generator on cpu"):
        torch.randn(2, generator=torch.Generator(), device="meta")
    torch.randn(2, generator=torch.Generator())  # a match passes
    assert rng_device_guard["draws"] >= 1
