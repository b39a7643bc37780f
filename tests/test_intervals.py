"""The 95% intervals (trainer/intervals.py) come from scipy and print as the hand-written formulas and the t table
they replaced did, to the two decimals the docs and tables show."""
import math

import pytest

from trainer.intervals import mean_ci95, paired_difference, wilson_interval

# (successes, n) -> the Wilson interval the z = 1.96 formula gave (README's table: 0.98 (0.93-0.99), ...)
WILSON_BEFORE = {(0, 100): (0.0, 0.036995), (100, 100): (0.963005, 1.0), (98, 100): (0.929987, 0.994498),
                 (99, 100): (0.945512, 0.998233), (50, 100): (0.403832, 0.596168), (0, 0): (0.0, 0.0)}
# the t table the reports used: two-sided 97.5% Student-t quantiles by degrees of freedom
T975_BEFORE = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262,
               10: 2.228, 11: 2.201, 12: 2.179, 15: 2.131, 20: 2.086, 25: 2.060, 30: 2.042}


@pytest.mark.unit
@pytest.mark.parametrize("successes, n", sorted(WILSON_BEFORE))
def test_wilson_interval_prints_as_before(successes, n):
    low, high = wilson_interval(successes, n)
    assert (f"{low:.2f}", f"{high:.2f}") == tuple(f"{v:.2f}" for v in WILSON_BEFORE[successes, n])
    assert low == pytest.approx(WILSON_BEFORE[successes, n][0], abs=1e-5)
    assert high == pytest.approx(WILSON_BEFORE[successes, n][1], abs=1e-5)
    assert 0.0 <= low <= (successes / n if n else 0.0) <= high <= 1.0


@pytest.mark.unit
@pytest.mark.parametrize("dof", sorted(T975_BEFORE))
def test_the_t_interval_uses_the_quantiles_of_the_old_table(dof):
    values = [0.0, 1.0] + [0.5] * (dof - 1)   # n = dof + 1 values
    mean, half = mean_ci95(values)
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / dof)
    assert half / (sd / math.sqrt(dof + 1)) == pytest.approx(T975_BEFORE[dof], abs=5e-4)


@pytest.mark.unit
def test_mean_ci95_of_three_seeds_and_of_one():
    mean, half = mean_ci95([0.2, 0.4, 0.6])
    assert mean == pytest.approx(0.4) and f"{half:.2f}" == f"{4.303 * 0.2 / 3 ** 0.5:.2f}" == "0.50"
    assert mean_ci95([0.7])[0] == 0.7 and math.isnan(mean_ci95([0.7])[1])


@pytest.mark.unit
def test_paired_difference_prints_as_the_z_1_96_formula_did():
    a, b = [1, 1, 0, 1, 1, 0, 1, 1], [0, 1, 0, 0, 1, 0, 1, 0]
    mean, low, high = paired_difference(a, b)
    # before: 3/8 -+ 1.96 * sd / sqrt(8), sd = sqrt(15/56)
    half = 1.96 * math.sqrt(15 / 56) / math.sqrt(8)
    assert mean == 3 / 8 and (f"{low:+.2f}", f"{high:+.2f}") == (f"{3 / 8 - half:+.2f}", f"{3 / 8 + half:+.2f}")
    assert paired_difference([1, 1, 1, 1], [1, 1, 1, 1]) == (0.0, 0.0, 0.0)
    assert paired_difference([1], [0]) == (1.0, 1.0, 1.0)       # one pair: no spread to estimate
    assert paired_difference([1] * 3, [0] * 3)[2] == 1.0          # clipped to [-1, 1]
    with pytest.raises(ValueError):
        paired_difference([1, 0], [1])
