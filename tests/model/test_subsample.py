"""evenly: at most n of a range's rows, spread from the first to the last, rounded to the nearest row."""

import numpy as np
import pytest

from model.data.subsample import evenly


def test_picks_the_first_and_the_last_and_rounds_to_the_nearest_row() -> None:
    assert evenly(10, 4).tolist() == [0, 3, 6, 9]
    assert evenly(11, 4).tolist() == [0, 3, 7, 10]  # 0, 3.33, 6.67, 10: rounded, not truncated (6)
    assert evenly(1200, 8).tolist() == [0, 171, 343, 514, 685, 856, 1028, 1199]
    assert evenly(11, 4).dtype == np.int64


@pytest.mark.parametrize("most", [7, 8, 50])
def test_as_many_as_the_rows_or_more_gives_every_row_once(most: int) -> None:
    assert evenly(7, most).tolist() == list(range(7))


def test_one_row_is_the_first_and_none_is_empty() -> None:
    assert evenly(9, 1).tolist() == [0]
    assert evenly(9, 0).tolist() == []
    assert evenly(0, 5).tolist() == [] and evenly(0, 0).tolist() == []
    assert evenly(1, 3).tolist() == [0]


def test_the_picks_are_distinct_and_ascending_for_every_size() -> None:
    for count in range(1, 40):
        for most in range(1, 45):
            picks = evenly(count, most)
            assert len(picks) == min(count, most)
            assert np.all(np.diff(picks) > 0) and picks[0] == 0 and picks[-1] == (count - 1 if most > 1 else 0)
