"""The Wilson score interval of a success rate, from scipy: one for sweeps, tables and notebook."""

from __future__ import annotations


def wilson_interval(
    successes: int, trials: int, confidence: float = 0.95
) -> tuple[float, float]:
    """The Wilson score interval of `successes` in `trials` (`scipy.stats.binomtest`'s).

    Args:
        successes: runs that succeeded, 0..trials.
        trials: runs.
        confidence: the interval's confidence level, in (0, 1).

    Returns:
        ``(lo, hi)`` within [0, 1], exactly 0 (1) at 0 (all) successes; ``(0.0, 1.0)``
        for no trials: nothing is known.

    Raises:
        ValueError: `successes` is not within 0..trials.
    """
    if not 0 <= successes <= trials:
        raise ValueError(f"successes {successes} not within 0..trials = {trials}")
    if trials == 0:
        return 0.0, 1.0
    from scipy.stats import binomtest  # scipy.stats takes ~0.3 s to import: only when asked

    ci = binomtest(successes, trials).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)
