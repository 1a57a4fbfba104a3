"""The chassis loop: lr schedule, accumulation, non-finite steps, config errors, exact resume, a kill mid-save."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from vampo.train import LoopConfig, NonFiniteTrainingError, RunFolder, Trainer, learning_rate, read_metrics
from vampo.train import checkpoint as ckpt_mod
from vampo.train.checkpoint import complete_checkpoints, latest_checkpoint


def _loop(**kw) -> LoopConfig:
    base = dict(steps=6, batch_size=4, lr=0.05, log_every=1, checkpoint_every=2, device="cpu", tensorboard=False,
                progress=False)  # fmt: skip
    return LoopConfig(**{**base, **kw})


def _fit(out, loop, resume=False, poison=(), eval_fn=None):
    """A linear regression in the chassis; steps in `poison` produce a NaN loss."""
    torch.manual_seed(0)
    net = nn.Linear(3, 1)
    with RunFolder(out, "test", loop, resume=resume, exempt=loop.resume_exempt() + ("steps",)) as run:
        trainer = Trainer(loop, net, run=run, desc="t")

        def loss_fn(i, g):
            x = torch.randn(loop.batch_size, 3, generator=g)
            loss = (net(x) - x.sum(1, keepdim=True)).pow(2).mean()
            return (loss * float("nan") if i in poison else loss), {}, x.shape[0]

        trainer.fit(trainer.supervised(loss_fn), eval_fn, resume=resume)
    return net, trainer


def _params(net):
    return torch.cat([p.detach().flatten() for p in net.parameters()])


def test_constant_and_cosine_closed_form():
    const = LoopConfig(steps=10, lr=2.0, warmup_steps=4)
    assert [learning_rate(const, i) for i in range(6)] == [0.5, 1.0, 1.5, 2.0, 2.0, 2.0]
    cos = LoopConfig(steps=10, lr=2.0, warmup_steps=2, lr_schedule="cosine")
    assert learning_rate(cos, 0) == 1.0 and learning_rate(cos, 1) == 2.0  # warm-up
    for i in range(2, 10):  # then 2 · ½(1 + cos(π (i − 2) / 8))
        assert learning_rate(cos, i) == pytest.approx(1.0 + math.cos(math.pi * (i - 2) / 8))
    assert learning_rate(LoopConfig(steps=4, lr=1.0, lr_schedule="cosine"), 0) == 1.0  # no warm-up


def test_loop_applies_and_logs_the_cosine_lr(tmp_path):
    loop = _loop(lr=0.1, warmup_steps=1, lr_schedule="cosine")
    _fit(tmp_path / "a", loop)
    rows = read_metrics(tmp_path / "a" / "metrics.jsonl")
    assert [r["lr"] for r in rows] == pytest.approx([learning_rate(loop, i) for i in range(6)])
    assert rows[-1]["lr"] < rows[1]["lr"] / 5
    assert all(r["skipped"] == 0.0 and r["items_per_s"] > 0 for r in rows)


@pytest.mark.parametrize(("key", "value", "match"), [
    ("steps", 0, "loop.steps': must be >= 1"), ("steps", -3, "loop.steps'"), ("log_every", 0, "loop.log_every"),
    ("checkpoint_every", 0, "loop.checkpoint_every"), ("eval_every", -1, "loop.eval_every"),
    ("grad_accum", 0, "loop.grad_accum"), ("lr", 0.0, "loop.lr"), ("ema_decay", 1.0, "loop.ema_decay"),
    ("lr_schedule", "step", "loop.lr_schedule"), ("mixed_precision", "fp8", "loop.mixed_precision"),
    ("device", "tpu", "loop.device"), ("adam_betas", (0.9, 1.0), "loop.adam_betas"),
])  # fmt: skip
def test_bad_loop_values_are_refused_naming_the_key(key, value, match):
    with pytest.raises(ValueError, match=match):
        Trainer(LoopConfig(**{key: value}), nn.Linear(2, 1), desc="stage")


def test_accumulated_micro_batches_equal_one_big_batch(tmp_path):
    """grad_accum = 2 over halves of a batch gives the update of the whole batch."""
    data = torch.randn(8, 3, generator=torch.Generator().manual_seed(1))
    nets = []
    for accum, bs in ((1, 8), (2, 4)):
        torch.manual_seed(0)
        net = nn.Linear(3, 1)
        loop = _loop(steps=3, batch_size=bs, grad_accum=accum)
        trainer = Trainer(loop, net)
        calls = iter(range(10**6))

        def loss_fn(i, g, bs=bs, calls=calls, net=net):
            part = data[(next(calls) % (8 // bs)) * bs :][:bs]
            return (net(part) - part.sum(1, keepdim=True)).pow(2).mean(), {}, bs

        trainer.fit(trainer.supervised(loss_fn))
        nets.append(_params(net))
    torch.testing.assert_close(nets[0], nets[1], atol=1e-6, rtol=1e-6)


def test_non_finite_steps_are_skipped_never_applied_or_saved(tmp_path):
    net, trainer = _fit(tmp_path / "a", _loop(steps=4), poison={1, 2})
    assert (trainer.updates, trainer.skipped) == (2, 2)
    rows = read_metrics(tmp_path / "a" / "metrics.jsonl")
    assert [r["skipped"] for r in rows] == [0.0, 1.0, 1.0, 0.0]
    assert torch.isfinite(_params(net)).all()
    from safetensors.torch import load_file

    saved = load_file(str(latest_checkpoint(tmp_path / "a") / "model.safetensors"))
    assert all(torch.isfinite(v).all() for v in saved.values())


def test_a_run_whose_every_step_is_skipped_fails(tmp_path):
    with pytest.raises(NonFiniteTrainingError, match="nothing was trained"):
        _fit(tmp_path / "a", _loop(steps=3), poison={0, 1, 2})


def test_resume_is_exact_and_continues_the_log(tmp_path):
    straight, _ = _fit(tmp_path / "a", _loop(steps=6))
    _fit(tmp_path / "b", _loop(steps=3))
    resumed, t = _fit(tmp_path / "b", _loop(steps=6), resume=True)
    assert torch.equal(_params(straight), _params(resumed)) and t.step == 6
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("time", "items_per_s")} for r in rows]  # noqa: E731
    rows = {run: strip(read_metrics(tmp_path / run / "metrics.jsonl")) for run in ("a", "b")}
    assert rows["b"] == rows["a"]


def test_a_kill_mid_save_resumes_from_the_last_complete_checkpoint_exactly(tmp_path, monkeypatch):
    straight, _ = _fit(tmp_path / "a", _loop(steps=6))
    real = ckpt_mod.save_file
    calls = {"n": 0}

    def dying_save(tensors, path):  # the 2nd file of the step-4 checkpoint: the process "dies" mid-save
        calls["n"] += 1
        if calls["n"] == 3 + 2:  # step 2's checkpoint has 3 files (model, optimizer, rng); die at step 4's 2nd
            raise KeyboardInterrupt("killed")
        real(tensors, path)

    monkeypatch.setattr(ckpt_mod, "save_file", dying_save)
    with pytest.raises(KeyboardInterrupt):
        _fit(tmp_path / "b", _loop(steps=6, keep_checkpoints=3))
    monkeypatch.setattr(ckpt_mod, "save_file", real)
    assert [p.name for p in complete_checkpoints(tmp_path / "b")] == ["step_00000002"]  # the torn one is invisible
    resumed, t = _fit(tmp_path / "b", _loop(steps=6, keep_checkpoints=3), resume=True)
    assert torch.equal(_params(straight), _params(resumed))


def test_fp16_and_bf16_autocast_run_on_cpu(tmp_path):
    for mp in ("bf16", "fp16"):
        net, trainer = _fit(tmp_path / mp, _loop(steps=12, mixed_precision=mp))
        assert trainer.updates >= 6 and trainer.updates + trainer.skipped == 12 and torch.isfinite(_params(net)).all()
    assert trainer.scaler.get_scale() < 2**16  # fp16's first steps overflowed, the scaler came down


def test_8bit_adamw_trains_and_resumes_exactly(tmp_path):
    """bitsandbytes' AdamW8bit (its 8-bit moments need ≥ 4096 elements): nested state through safetensors + JSON."""
    pytest.importorskip("bitsandbytes", reason="loop.optimizer=adamw8bit needs bitsandbytes (vampo[gpu])")

    def fit(out, steps, resume=False):
        torch.manual_seed(0)
        net = nn.Linear(128, 64)  # 8192 weights: quantised moments
        loop = _loop(steps=steps, optimizer="adamw8bit", lr=1e-2)
        with RunFolder(out, "test", loop, resume=resume, exempt=loop.resume_exempt() + ("steps",)) as run:
            trainer = Trainer(loop, net, run=run, desc="t")

            def loss_fn(i, g):
                x = torch.randn(loop.batch_size, 128, generator=g)
                return (net(x) - x[:, :64]).pow(2).mean(), {}, x.shape[0]

            trainer.fit(trainer.supervised(loss_fn), resume=resume)
        return net, trainer

    straight, tr = fit(tmp_path / "a", 6)
    state = tr.opt.state[next(iter(straight.parameters()))]
    assert state["state1"].dtype == torch.uint8  # the moments really are 8-bit
    fit(tmp_path / "b", 4)
    resumed, _ = fit(tmp_path / "b", 6, resume=True)
    assert torch.equal(_params(straight), _params(resumed))
    rows = read_metrics(tmp_path / "a" / "metrics.jsonl")
    assert rows[-1]["loss"] < rows[0]["loss"]
