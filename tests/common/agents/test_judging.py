import numpy as np

from common.agents.judging import EpisodeJudge


class CountingJudge:
    """Judges slot s as object s % 3 with confidence `level[s]`, and remembers whom it judged."""

    def __init__(self, level):
        self.level = np.asarray(level, dtype=np.float64)
        self.calls = []

    def __call__(self, slots):
        self.calls.append(slots.tolist())
        return slots % 3, self.level[slots]


def test_a_fresh_judge_judges_every_env_once_then_reuses_its_judgements():
    judgements = EpisodeJudge(4, 3, threshold=0.9)
    assert np.allclose(judgements.confidence, 1 / 3)
    judge = CountingJudge([0.1, 0.95, 0.5, 0.2])
    assert judgements.judge(judge).tolist() == [0, 1, 2, 3]
    assert judgements.prediction.tolist() == [0, 1, 2, 0]
    assert judgements.confidence.tolist() == [0.1, 0.95, 0.5, 0.2]
    assert len(judgements.judge(judge)) == 0 and judge.calls == [[0, 1, 2, 3]]  # nothing changed


def test_only_envs_whose_view_changed_or_that_restarted_are_judged_again():
    judgements = EpisodeJudge(4, 3, threshold=0.9)
    judge = CountingJudge([0.1, 0.2, 0.3, 0.4])
    judgements.judge(judge)
    judgements.moved(np.array([False, True, False, False]))
    judgements.restart(3)
    judge.level[:] = 0.99
    assert judgements.judge(judge).tolist() == [1, 3]
    assert judgements.confidence.tolist() == [0.1, 0.99, 0.3, 0.99]
    judgements.restart()  # new weights: all of them
    assert judgements.judge(judge).tolist() == [0, 1, 2, 3]


def test_with_slots_only_those_are_judged_and_followed():
    judgements = EpisodeJudge(4, 3, threshold=0.9)
    judge = CountingJudge([0.1, 0.2, 0.3, 0.4])
    active = np.array([0, 2])
    assert judgements.judge(judge, active).tolist() == [0, 2]
    assert judgements.stale.tolist() == [False, True, False, True]
    judgements.moved(np.array([True, False, True, True]), active)  # slot 3 is not followed
    assert judgements.stale.tolist() == [True, True, True, True]
    judgements.judge(judge)
    judgements.moved(np.array([False, True, True, True]), active)
    assert judgements.stale.tolist() == [False, False, True, False]


def test_an_episode_ends_when_the_confidence_exceeds_the_threshold_or_it_is_truncated():
    judgements = EpisodeJudge(4, 3, threshold=0.9)
    confident = judgements.confident(np.array([0.9, 0.91, 0.5, 1.0]))
    assert confident.tolist() == [False, True, False, True]  # strictly above the threshold
    ended = judgements.ended(confident, np.array([True, False, False, True]))
    assert ended.tolist() == [True, True, False, True]
