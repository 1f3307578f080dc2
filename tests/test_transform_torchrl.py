"""``ActionInversion`` under the checks TorchRL runs on its own transforms.

Single env, batched envs (``SerialEnv`` / ``ParallelEnv``, the transform inside the
workers or on the outer env), ``Compose``, ``check_env_specs``, and a replay buffer's
write and read path through TorchRL's own ``append_transform(..., invert=True)``.
The base is an analytic linear field whose Euler sampler inverts exactly, so every
target is checked against the noise the fake operator used.
"""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Composite, LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import Compose, EnvBase, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from fdtorchrl import keys
from fdtorchrl.inversion.transform import ActionInversion

from conftest import LinearFieldPolicy

OBS_DIM = 3


def _base():
    return LinearFieldPolicy(rate=-1.0)


class TeleopEnv(EnvBase):
    """A fake teleoperation env: every observation comes with the operator's chunk for it.

    The operator's chunk is the base's sample from a noise the env keeps
    (:attr:`expert_noise`), so an exact inversion gives that noise back.
    """

    def __init__(self, batch_size=(), seed: int = 0):
        super().__init__(batch_size=torch.Size(batch_size))
        self.base = _base()
        b = self.batch_size
        self.observation_spec = Composite(
            {keys.OBS: Unbounded(shape=(*b, OBS_DIM)), keys.EXPERT_CHUNK: Unbounded(shape=(*b, *self.base.noise_shape))}, shape=b
        )
        self.action_spec = Unbounded(shape=(*b, 2))
        self.reward_spec = Unbounded(shape=(*b, 1))
        self.generator = torch.Generator().manual_seed(seed)
        self.expert_noise = None

    def _observe(self, obs):
        flat = obs.reshape(-1, OBS_DIM)
        self.expert_noise = torch.randn(flat.shape[0], *self.base.noise_shape, generator=self.generator)
        chunk = self.base.sample(flat, self.expert_noise).reshape(*self.batch_size, *self.base.noise_shape)
        return {keys.OBS: obs, keys.EXPERT_CHUNK: chunk}

    def _reset(self, tensordict=None):
        obs = torch.randn(*self.batch_size, OBS_DIM, generator=self.generator)
        return TensorDict(self._observe(obs), batch_size=self.batch_size)

    def _step(self, tensordict):
        obs = tensordict.get(keys.OBS).clone()
        obs[..., :2] += 0.1 * tensordict.get(keys.ACTION)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        out = {**self._observe(obs), keys.REWARD: torch.zeros(*self.batch_size, 1), keys.DONE: done, keys.TERMINATED: done.clone()}
        return TensorDict(out, batch_size=self.batch_size)

    def _set_seed(self, seed):
        self.generator.manual_seed(int(seed or 0))


def make_env(batch_size=()):
    """Module-level so ``ParallelEnv`` workers can pickle it."""
    return TransformedEnv(TeleopEnv(batch_size), ActionInversion(_base(), num_iters=30, max_recon_error=1e-6))


def _corrections(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    base, obs = _base(), torch.randn(n, OBS_DIM, generator=g)
    noise = torch.randn(n, *base.noise_shape, generator=g)
    return TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: base.sample(obs, noise)}, [n]), noise


# --- envs ---------------------------------------------------------------------------------------


def test_spec_declares_every_key_the_transform_writes():
    env = make_env()
    inversion = env.transform
    assert set(inversion.out_keys) == {keys.NOISE_TARGET, keys.RECON_ERROR, keys.INV_RESIDUAL, keys.INV_CONTRACTION, keys.INV_CONVERGED, keys.INV_NFE, keys.NOISE_SQ_NORM, keys.INV_ATYPICAL, keys.KEEP}
    spec = env.observation_spec
    for key in inversion.out_keys:
        assert key in spec.keys()
    assert spec[keys.NOISE_TARGET].shape == torch.Size([4, 2]) and spec[keys.KEEP].dtype == torch.bool
    written = env.reset()
    assert set(inversion.out_keys) <= set(written.keys())
    assert spec.is_in(written.select(*spec.keys()))


def test_single_env_passes_check_env_specs_and_labels_every_step_with_its_exact_noise():
    env = make_env()
    check_env_specs(env)
    td = env.reset()
    torch.testing.assert_close(td[keys.NOISE_TARGET], env.base_env.expert_noise[0], rtol=0, atol=1e-5)
    kept_before = env.transform.num_kept
    rollout = env.rollout(4)
    torch.testing.assert_close(rollout[-1]["next", keys.NOISE_TARGET], env.base_env.expert_noise[0], rtol=0, atol=1e-5)
    assert rollout["next", keys.KEEP].all() and rollout[keys.KEEP].all()
    assert env.transform.num_kept == kept_before + 5  # one reset and four steps, nothing refused


def test_env_rows_are_never_dropped_the_filter_writes_keep_instead():
    env = TransformedEnv(TeleopEnv(batch_size=[5]), ActionInversion(_base(), num_iters=1, max_recon_error=1e-10))
    check_env_specs(env)
    rollout = env.rollout(3)
    assert rollout.batch_size == torch.Size([5, 3])  # no row dropped
    assert not rollout["next", keys.KEEP].any()  # one Picard iteration cannot reach 1e-10
    assert env.transform.num_dropped >= 5 * 4 and env.transform.num_kept == 0


def test_batched_base_env_passes_check_env_specs():
    env = make_env(batch_size=[3])
    check_env_specs(env)
    td = env.reset()
    assert td[keys.NOISE_TARGET].shape == torch.Size([3, 4, 2]) and td[keys.KEEP].shape == torch.Size([3])
    torch.testing.assert_close(td[keys.NOISE_TARGET], env.base_env.expert_noise, rtol=0, atol=1e-5)


@pytest.mark.parametrize(
    "batched",
    [lambda: SerialEnv(2, make_env), lambda: ParallelEnv(2, make_env, mp_start_method="fork")],  # fork: workers need not re-import torch
    ids=["SerialEnv", "ParallelEnv"],
)
def test_transform_inside_batched_env_workers(batched):
    env = batched()
    try:
        check_env_specs(env)
        rollout = env.rollout(3)
        assert rollout["next", keys.NOISE_TARGET].shape == torch.Size([2, 3, 4, 2])
        assert rollout["next", keys.KEEP].all()
    finally:
        env.close()


@pytest.mark.parametrize(
    "batched", [lambda: SerialEnv(2, TeleopEnv), lambda: ParallelEnv(2, TeleopEnv, mp_start_method="fork")], ids=["SerialEnv", "ParallelEnv"]
)
def test_transform_on_the_outer_batched_env(batched):
    env = TransformedEnv(batched(), ActionInversion(_base(), num_iters=30, max_recon_error=1e-6))
    try:
        check_env_specs(env)
        before = env.transform.num_kept
        rollout = env.rollout(2)
        assert rollout["next", keys.KEEP].shape == torch.Size([2, 2]) and rollout["next", keys.KEEP].all()
        assert env.transform.num_kept - before == 2 * 3  # counted in this process: two envs, one reset and two steps
    finally:
        env.close()


def test_compose_with_torchrl_transforms():
    env = TransformedEnv(TeleopEnv(), Compose(StepCounter(), ActionInversion(_base(), num_iters=30, max_recon_error=1e-6)))
    check_env_specs(env)
    rollout = env.rollout(3)
    assert rollout["next", keys.STEP_COUNT][-1].item() == 3 and rollout["next", keys.KEEP].all()


def test_env_without_expert_chunks_is_refused_naming_the_key():
    env = TeleopEnv()
    env.observation_spec = Composite({keys.OBS: Unbounded(shape=(OBS_DIM,))}, shape=())
    with pytest.raises(KeyError, match="expert_chunk"):
        TransformedEnv(env, ActionInversion(_base())).observation_spec


def test_env_with_wrong_chunk_shape_is_refused_naming_the_shape():
    env = TeleopEnv()
    env.observation_spec = Composite({keys.OBS: Unbounded(shape=(OBS_DIM,)), keys.EXPERT_CHUNK: Unbounded(shape=(5, 2))}, shape=())
    with pytest.raises(ValueError, match=r"\(5, 2\).*\(4, 2\)"):
        TransformedEnv(env, ActionInversion(_base())).observation_spec


def test_clone_is_independent_and_read_path_is_identity():
    inversion = ActionInversion(_base(), num_iters=30)
    copy = inversion.clone()
    data, _ = _corrections(4)
    copy(data.clone())
    assert copy.num_kept == 4 and inversion.num_kept == 0
    stored = inversion(data.clone())
    read = inversion.inv(stored)
    assert (read == stored).all() and inversion.num_kept == 4  # inv neither re-inverts nor counts


def test_dropping_needs_a_flat_batch():
    data, _ = _corrections(4)
    with pytest.raises(ValueError, match=r"batch \[N\].*\[2, 2\]"):
        ActionInversion(_base())(data.reshape(2, 2))


# --- replay buffers -----------------------------------------------------------------------------


class CountingInversion(ActionInversion):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.rows_inverted = 0

    def invert(self, td):
        self.rows_inverted += td.batch_size.numel()
        return super().invert(td)


@pytest.mark.parametrize("memmap", [False, True])
def test_replay_buffer_write_path_drops_refused_rows_and_a_batch_refused_whole_is_a_no_op(tmp_path, memmap):
    storage = LazyMemmapStorage(100, scratch_dir=tmp_path) if memmap else LazyTensorStorage(100)
    rb = TensorDictReplayBuffer(storage=storage, batch_size=6)
    inversion = CountingInversion(_base(), num_iters=30, max_recon_error=1e-6)
    rb.append_transform(inversion, invert=True)

    data, _ = _corrections(4, seed=1)
    data[keys.EXPERT_CHUNK] += 50.0  # reachable only from noise far outside the typical set
    inversion.max_noise_sq_norm = 3.0
    index = rb.extend(data)  # refused whole, into a storage not yet initialised
    assert index.numel() == 0 and len(rb) == 0 and not rb.storage.initialized
    assert (inversion.num_kept, inversion.num_dropped) == (0, 4)

    good, noise = _corrections(6, seed=2)
    mixed = torch.cat([good, data[:2]])
    index = rb.extend(mixed)
    assert len(index) == 6 and len(rb) == 6 and (inversion.num_kept, inversion.num_dropped) == (6, 6)
    assert keys.NOISE_TARGET not in mixed.keys()  # the caller's data is left as it was
    torch.testing.assert_close(rb[:][keys.NOISE_TARGET], noise, rtol=0, atol=1e-5)
    assert set(inversion.out_keys) - {keys.KEEP} <= set(rb[:].keys())

    assert rb.extend(data).numel() == 0 and len(rb) == 6  # refused whole, into an initialised storage

    inverted = inversion.rows_inverted
    for _ in range(3):
        batch = rb.sample()
        rows = batch["index"]
        torch.testing.assert_close(batch[keys.NOISE_TARGET], noise[rows], rtol=0, atol=1e-5)
    assert inversion.rows_inverted == inverted  # sampling reads stored targets back, never inverts


def test_replay_buffer_write_path_runs_inside_a_chain_of_transforms():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), batch_size=2)
    rb.append_transform(lambda td: td.set(keys.SUCCESS, td[keys.NOISE_SQ_NORM] < 100))  # read path, after the inversion's
    inversion = ActionInversion(_base(), num_iters=30, max_recon_error=1e-6)
    rb.append_transform(inversion, invert=True)
    data, noise = _corrections(3)
    assert len(rb.extend(data)) == 3
    torch.testing.assert_close(rb[:][keys.NOISE_TARGET], noise, rtol=0, atol=1e-5)
    batch = rb.sample()
    assert batch[keys.NOISE_TARGET].shape == torch.Size([2, 4, 2]) and batch[keys.SUCCESS].all()
