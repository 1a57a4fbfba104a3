"""Per-row generators: a row's draw is the one its generator makes alone, whatever shares its batch."""

import pytest
import torch

from vampo.diffusion.noise import randn, repeat_rows


def test_one_generator_per_row_draws_each_row_alone():
    gens = [torch.Generator().manual_seed(s) for s in (3, 5, 7)]
    out = randn((3, 2, 4), gens)
    for s, row in zip((3, 5, 7), out, strict=True):
        assert torch.equal(row, torch.randn((2, 4), generator=torch.Generator().manual_seed(s)))
    # a row's draw does not depend on the rows beside it: row "5" alone equals row "5" in the batch
    assert torch.equal(randn((1, 2, 4), [torch.Generator().manual_seed(5)])[0], out[1])
    one = torch.Generator().manual_seed(3)
    assert torch.equal(randn((3, 2, 4), one), torch.randn((3, 2, 4), generator=torch.Generator().manual_seed(3)))
    assert randn((0, 2), []).shape == (0, 2)
    with pytest.raises(ValueError, match="2 generators for a batch of 3 rows"):
        randn((3, 2), gens[:2])


def test_repeat_rows_draws_each_rows_blocks_in_order():
    gens = [torch.Generator().manual_seed(s) for s in (1, 2)]
    out = randn((4, 3), repeat_rows(gens, 2))  # camera-major: rows (cam0 env0, cam0 env1, cam1 env0, cam1 env1)
    ref = torch.randn((2, 3), generator=torch.Generator().manual_seed(2))  # env 1's generator alone: cam0, cam1
    assert torch.equal(out[1], ref[0]) and torch.equal(out[3], ref[1])
    g = torch.Generator()
    assert repeat_rows(g, 3) is g and repeat_rows(None, 2) is None
