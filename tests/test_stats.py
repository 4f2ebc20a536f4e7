import numpy as np
import pytest

from visuomotor.evaluation.stats import wilson_interval


def test_wilson_known_values():
    # Reference values from the closed form (Wilson 1927), z = 1.96.
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(95, 100)
    assert lo == pytest.approx(0.8882, abs=1e-4) and hi == pytest.approx(0.9785, abs=1e-4)
    lo, hi = wilson_interval(5, 5)
    assert lo == pytest.approx(0.5655, abs=1e-4) and hi == 1.0


def test_wilson_rejects_bad_counts():
    with pytest.raises(ValueError):
        wilson_interval(6, 5)


def test_repeats_of_a_deterministic_start_count_once_in_the_distinct_interval():
    """``success_summary``: 4 identical visits of 2 starts (same steps, outcome, final block pose) are 2
    distinct episodes, and the interval over them is Wilson's for 1 of 2; episodes that differ add none."""
    from visuomotor.evaluation.results import EpisodeResult, success_summary

    def ep(seed: int, pos: tuple[float, float], ok: bool, steps: int, x: float) -> EpisodeResult:
        return EpisodeResult(seed, pos, ok, steps, [], {"block_pose": np.array([x, 0.1, 0.02, 1, 0, 0, 0])})

    repeats = [ep(i, (0.0, 0.0), True, 120, 0.001) for i in range(4)]
    repeats += [ep(4 + i, (0.02, 0.0), False, 400, 0.016) for i in range(4)]
    doc = success_summary("trained", repeats)
    assert doc["episodes"] == 8 and doc["success_rate"] == 0.5 and doc["distinct_episodes"] == 2
    assert np.allclose(doc["success_ci95_distinct"], wilson_interval(1, 2))
    assert doc["success_ci95_distinct"][0] < doc["success_ci95"][0]  # 2 episodes say less than 8
    varied = [ep(i, (0.0, 0.0), True, 120 + i, 0.001 * i) for i in range(4)]
    assert "distinct_episodes" not in success_summary("disturbed", varied)
