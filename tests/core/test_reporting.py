"""The figures' shared style: one name and colour per algorithm, bands inside a metric's
range, and axes that one collapsed method cannot flatten."""

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from cbrlhf_core.algorithms import BUILT_IN  # noqa: E402
from cbrlhf_core.reporting import (  # noqa: E402
    ALGORITHM_COLORS,
    ALGORITHM_NAMES,
    algorithm_color,
    clipped_band,
    readable_limits,
)


def test_every_algorithm_has_one_name_and_its_own_colour():
    assert set(ALGORITHM_NAMES) == set(BUILT_IN) == set(ALGORITHM_COLORS)
    assert len(set(ALGORITHM_COLORS.values())) == len(ALGORITHM_COLORS)
    assert algorithm_color("cb-rlhf-bilevel-off") == algorithm_color("cb-rlhf-bilevel-off")


def test_a_rate_band_stays_inside_zero_and_one():
    low, high = clipped_band("eval/violation_rate", np.array([-0.3, 0.2]), np.array([0.7, 1.4]))
    assert low.tolist() == [0.0, 0.2] and high.tolist() == [0.7, 1.0]
    low, high = clipped_band("eval/return", np.array([-5.0]), np.array([5.0]))
    assert low.tolist() == [-5.0] and high.tolist() == [5.0]  # a return has no bound


def test_one_collapsed_curve_does_not_flatten_the_others():
    fig, ax = plt.subplots()
    ax.plot([0, 1, 2], [-3000, 0, 10])
    kept = [np.array([0.0, 10, 20]), np.array([5.0, 15, 25])]
    assert readable_limits(ax, [*kept, np.array([-3000.0, 0, 10])], "eval/return")
    low, high = ax.get_ylim()
    assert low > -100 and high > 25  # the two kept curves span most of the axis
    assert not readable_limits(ax, [*kept, np.array([2.0, 8, 12])], "eval/return")
    plt.close(fig)
