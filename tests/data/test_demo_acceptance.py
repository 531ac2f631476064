"""demos.Acceptance: the seeds that make a dataset do not depend on the order their episodes finish in (parallel
workers), including rejected seeds and the give-up rule."""
import pytest

from omp_bench.core.errors import UserError
from omp_bench.data.demos import MAX_ATTEMPTS_FACTOR, Acceptance, DemoSettings


def outcome(seed: int, passing: set[int]):
    return {"action": [seed]} if seed in passing else None


def serially(settings, passing):
    accept = Acceptance(settings)
    while not accept.done:
        seed = accept.issue()
        accept.add(seed, outcome(seed, passing))
    return accept


def in_reverse_batches(settings, passing, workers: int):
    """Issue every seed worth issuing, then deliver each batch's episodes last-seed first."""
    accept = Acceptance(settings)
    while not accept.done:
        batch = []
        while accept.wants_more() and len(batch) < workers:
            batch.append(accept.issue())
        for seed in reversed(batch):
            accept.add(seed, outcome(seed, passing))
    return accept


@pytest.mark.parametrize("workers", [2, 3, 7])
def test_seeds_are_judged_in_order_whatever_order_episodes_arrive(workers):
    settings = DemoSettings(task="metaworld-reach", episodes=4, seed=10)
    passing = {10, 12, 13, 17, 18, 19}
    ref, got = serially(settings, passing), in_reverse_batches(settings, passing, workers)
    assert ref.seeds == got.seeds == [10, 12, 13, 17]
    assert ref.rejected == got.rejected == [11, 14, 15, 16]
    assert [e["action"] for e in got.episodes] == [[10], [12], [13], [17]]


def test_an_episode_arriving_after_the_dataset_is_complete_is_ignored():
    accept = Acceptance(DemoSettings(task="metaworld-reach", episodes=1, seed=0))
    first, speculative = accept.issue(), accept.issue()
    assert accept.add(first, outcome(first, {0, 1})) == 1 and accept.done
    assert accept.add(speculative, outcome(speculative, {0, 1})) == 0
    assert accept.seeds == [0] and not accept.wants_more()


@pytest.mark.parametrize("arrange", [serially, lambda s, p: in_reverse_batches(s, p, 4)])
def test_an_expert_that_keeps_failing_is_given_up_on_with_one_line(arrange):
    settings = DemoSettings(task="metaworld-reach", episodes=2, seed=0)
    with pytest.raises(UserError, match=r"passed the success filter in only 1 of 12 episodes; wanted 2"):
        arrange(settings, {3})


def test_a_stored_dataset_whose_episodes_were_dropped_stays_complete():
    accept = serially(DemoSettings(task="metaworld-reach", episodes=2, seed=0), {0, 1})
    accept.episodes.clear()  # as demos._store does once the dataset is written
    assert accept.done and not accept.wants_more()
