"""The dream's input checks: actions are never reshaped into other dreams' commands, filters
are names (issue 13)."""

import numpy as np
import polars as pl
import pytest

from dreamfill.dream.core import DreamError
from dreamfill.dream.env import check_actions
from dreamfill.dream.priming import select_fills
from dreamfill.errors import ConfigError


def test_actions_of_the_wrong_shape_are_refused_not_reshaped():
    ok = np.tile([0.5, 0.2, 0.8], (4, 1))
    np.testing.assert_array_equal(check_actions(ok, 4), ok.astype(np.float32))
    with pytest.raises(DreamError, match=r"shape \(3, 4\)"):
        check_actions(ok.T, 4)  # 12 numbers, but 3 rows of 4: not 4 commands
    with pytest.raises(DreamError, match="shape"):
        check_actions(ok.reshape(-1), 4)
    one = check_actions([0.1, -2.0, 0.5], 1)  # a single dream takes a flat command
    np.testing.assert_allclose(one, [[0.1, -1.0, 0.5]], rtol=1e-6)


def test_a_filter_that_is_not_a_name_is_a_config_error():
    fills = pl.DataFrame({"pile": ["p"], "material": ["m"], "site": ["site-1"]})
    assert select_fills(fills, "f", site="site-1").height == 1
    assert select_fills(fills, "f", site=["site-1", "site-2"]).height == 1
    for bad in (1, [1], 2.5):
        with pytest.raises(ConfigError, match="site filter"):
            select_fills(fills, "f", site=bad)
