import numpy as np
import pytest
import torch

from vampo.diffusion import karras_sigmas
from vampo.diffusion.gaussian import GaussianDenoiser
from vampo.eval.video import latent_cos, latent_l1, sample_with_fixed_noise, side_by_side, write_video


def test_latent_metrics():
    a = torch.ones(2, 3, 4)
    b = torch.zeros(2, 3, 4)
    b[1] = 2.0
    torch.testing.assert_close(latent_l1(a, b), torch.tensor([1.0, 1.0]))
    torch.testing.assert_close(latent_cos(a, 3 * a), torch.tensor([1.0, 1.0]))
    with pytest.raises(ValueError, match="differ in shape"):
        latent_l1(a, b[:1])


def test_fixed_noise_gives_identical_predictions():
    sig = karras_sigmas(5, 0.002, 80.0)
    x = sig[0] * torch.randn(3, 4)
    den = GaussianDenoiser(0.0, 1.0)
    a = sample_with_fixed_noise(den, None, sig, x, stochastic_steps=1, seed=3)
    b = sample_with_fixed_noise(den, None, sig, x, stochastic_steps=1, seed=3)
    assert torch.equal(a, b)


def test_side_by_side_gif_and_mp4(tmp_path):
    v = np.zeros((3, 8, 10, 3), np.uint8)
    tiled = side_by_side({"expert": v, "base": v + 100}, scale=2)
    assert tiled.shape == (3, 16, 2 * 20 + 2, 3)
    p = write_video(tiled, tmp_path / "v.gif")
    assert p.stat().st_size > 0
    p = write_video(tiled, tmp_path / "v.mp4")
    assert p.stat().st_size > 0
    with pytest.raises(ValueError, match="differ in length"):
        side_by_side({"a": v, "b": v[:2]})
