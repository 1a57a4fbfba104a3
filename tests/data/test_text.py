import numpy as np
import pytest

from vampo.data.text import SentenceEncoder


@pytest.fixture(scope="module")
def encoder():
    return SentenceEncoder()


def test_embeddings_are_384_d_and_cached(encoder):
    e = encoder.encode(["open the drawer", "turn on the led", "open the drawer"])
    assert e.shape == (3, 384) and e.dtype == np.float32
    np.testing.assert_array_equal(e[0], e[2])
    assert len(encoder._cache) >= 2
    again = encoder.encode(["open the drawer"])
    np.testing.assert_array_equal(again[0], e[0])


def test_paraphrases_are_closer_than_other_tasks(encoder):
    a, b, c = encoder.encode(["open the drawer", "pull the drawer open", "turn off the light bulb"])
    cos = lambda x, y: float(x @ y / np.linalg.norm(x) / np.linalg.norm(y))  # noqa: E731
    assert cos(a, b) > cos(a, c)
