"""The synthetic study's descriptor-fit diagnostic on hand-made descriptors whose fit is known."""

from __future__ import annotations

import numpy as np
import pytest

from model.bench_synthetic import descriptor_fit


def test_descriptor_fit_of_a_copy_the_mean_and_a_shrunk_copy() -> None:
    rng = np.random.default_rng(0)
    image = rng.normal(3.0, 1.0, size=(500, 16))
    assert descriptor_fit(image, image.copy()) == pytest.approx((1.0, 1.0))
    mean = np.broadcast_to(image.mean(0), image.shape)
    r2, spread = descriptor_fit(image, mean)
    assert r2 == pytest.approx(0.0, abs=1e-12) and spread == pytest.approx(0.0, abs=1e-12)
    # halfway to the mean: the residual is half the deviation, so R^2 = 1 - 1/4, and the spread halves
    shrunk = image.mean(0) + 0.5 * (image - image.mean(0))
    assert descriptor_fit(image, shrunk) == pytest.approx((0.75, 0.5))
    # a copy of another sample's descriptor is worse than the mean
    assert descriptor_fit(image, image[::-1])[0] < 0
