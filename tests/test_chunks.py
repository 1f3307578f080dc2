import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.data.chunks import autonomous_chunks, correction_chunks, episode_segments


def _rollout(intervened, done, success, chunk_start):
    T = len(intervened)
    as_col = lambda v, dt=torch.bool: torch.tensor(v, dtype=dt)[None, :, None]  # noqa: E731
    return TensorDict(
        {
            keys.OBS: torch.arange(T, dtype=torch.float32)[None, :, None].repeat(1, 1, 2),
            keys.ACTION: torch.arange(T, dtype=torch.float32)[None, :, None] * 10,
            keys.PROPOSED_ACTION: -torch.arange(T, dtype=torch.float32)[None, :, None],
            keys.NOISE: torch.arange(T, dtype=torch.float32)[None, :, None, None].expand(1, T, 3, 1).clone(),
            keys.INTERVENED: as_col(intervened),
            keys.CHUNK_START: as_col(chunk_start),
            keys.NEXT: {keys.DONE: as_col(done), keys.SUCCESS: as_col(success)},
        },
        [1, T],
    )


def test_segments_split_on_done():
    r = _rollout([0] * 6, [0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 0, 0], [1] * 6)
    assert episode_segments(r) == [(0, 0, 3, True), (0, 3, 6, False)]


def test_correction_chunks_take_full_windows_inside_one_takeover():
    #           t: 0  1  2  3  4  5  6  7  8
    intervened = [0, 1, 1, 1, 1, 0, 1, 1, 1]
    done = [0, 0, 0, 0, 0, 0, 0, 1, 0]  # episode ends after t=7: window 6-8 crosses it
    r = _rollout(intervened, done, [0] * 9, [0] * 9)
    c = correction_chunks(r, 3)
    assert c[keys.OBS][:, 0].tolist() == [1.0, 2.0]  # windows 1-3 and 2-4 only
    assert c[keys.EXPERT_CHUNK][0, :, 0].tolist() == [10.0, 20.0, 30.0]
    assert c[keys.PROPOSED_ACTION][1, :, 0].tolist() == [-2.0, -3.0, -4.0]
    assert correction_chunks(r, 3, stride=2).batch_size[0] == 1


def test_autonomous_chunks_only_untouched_chunks_of_successful_episodes():
    #            t: 0  1  2  3  4  5 | 6  7  8
    chunk_start = [1, 0, 1, 0, 1, 0, 1, 0, 1]
    intervened = [0, 0, 0, 1, 0, 0, 0, 0, 0]
    done = [0, 0, 0, 0, 0, 1, 0, 0, 0]
    success = [0, 0, 0, 0, 0, 1, 0, 0, 0]  # first episode succeeded, second did not (yet)
    r = _rollout(intervened, done, success, chunk_start)
    a = autonomous_chunks(r)
    assert a[keys.OBS][:, 0].tolist() == [0.0, 4.0]  # chunk at t=2 was taken over at t=3
    assert a[keys.NOISE_TARGET][:, 0, 0].tolist() == [0.0, 4.0]
    assert autonomous_chunks(r, successful_only=False).batch_size[0] == 4


def test_a_batch_that_starts_mid_episode_names_each_chunks_step_in_its_episode():
    r = _rollout([1] * 6, [0] * 6, [0] * 6, [1] * 6)
    r.set(keys.STEP_COUNT, torch.arange(40, 46)[None, :, None])  # the collector's batch began at step 40 of the episode
    out = correction_chunks(r, 2, stride=2)
    assert out.get(keys.STEP).tolist() == [40, 42, 44]
