from occvla.train.sampler import GlobalBatchSampler


def _micro_batches(world_size: int, rank: int, start: int = 0, end: int = 6) -> list[list[int]]:
    return list(GlobalBatchSampler(20, 8, 2, rank, world_size, seed=3, start_step=start, end_step=end))


def test_two_processes_together_run_the_single_process_micro_batches():
    single = _micro_batches(1, 0)  # 4 micro-batches per step
    r0, r1 = _micro_batches(2, 0), _micro_batches(2, 1)  # 2 each per step
    for step in range(6):
        assert single[4 * step : 4 * step + 4] == r0[2 * step : 2 * step + 2] + r1[2 * step : 2 * step + 2]


def test_each_epoch_is_a_permutation_without_repeats_and_epochs_differ():
    # 20 samples, global batch 8 -> 2 steps per epoch (the last 4 samples are dropped).
    batches = _micro_batches(1, 0)
    epochs = [sum(batches[8 * e : 8 * e + 8], []) for e in range(3)]
    for samples in epochs:
        assert len(set(samples)) == 16 and all(0 <= i < 20 for i in samples)
    assert epochs[0] != epochs[1]


def test_starting_at_a_step_continues_the_same_sequence():
    assert _micro_batches(1, 0, start=3) == _micro_batches(1, 0)[3 * 4 :]
