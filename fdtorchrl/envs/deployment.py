"""What any TorchRL env needs to run a deployed chunk policy: a step counter and the per-env state.

The deployed policy (:class:`~fdtorchrl.policies.steered.ChunkExecutor`, inside an
:class:`~fdtorchrl.operators.intervention.InterventionPolicy` during adaptation)
keeps its per-env state in the tensordict: the chunk being played, its noise, how
far into it the env is, and how long the operator still holds control.
:func:`deployment_primer` declares that state in the env's specs (TorchRL's
:class:`~torchrl.envs.TensorDictPrimer`), so the env resets it with each episode and
carries it from one step to the next in any collector, worker or Ray actor.

A user's env enters through :func:`check_env` (its specs against the base), :func:`env_bounds`
(its action bounds, from its action spec), :func:`check_env_step` (one real reset and step against those specs) and
:class:`DeploymentEnv` (a picklable factory that batches copies of it and adds the
transforms), which is what the session hands to TorchRL's collectors.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, EnvBase, SerialEnv, StepCounter, TensorDictPrimer, Transform, TransformedEnv

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.limits import cut
from fdtorchrl.observations import check_observation, describe
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.randomness import reseed

EnvFn = Callable[[], EnvBase]


def deployment_primer(action_shape: tuple[int, int], noise_shape: tuple[int, ...]) -> TensorDictPrimer:
    """A primer for the deployed policy's per-env state, for a base's ``action_shape`` and ``noise_shape``."""
    long = {"shape": (1,), "dtype": torch.long}
    return TensorDictPrimer(
        Composite(
            {
                keys.ACTION_CHUNK: Unbounded(shape=tuple(action_shape)),
                keys.NOISE: Unbounded(shape=tuple(noise_shape)),
                keys.CHUNK_OFFSET: Unbounded(**long),
                keys.TAKEOVER_LEFT: Unbounded(**long),
                keys.TAKEOVER_AT: Unbounded(**long),
            }
        ),
        expand_specs=True,
    )


def _has(spec, key) -> bool:
    return key in spec.keys(True, True)


def build_env(env_fn, *, name: str = "env_fn") -> EnvBase:
    """``env_fn()``, once it is a callable that returned a TorchRL env; else one ``TypeError`` naming ``name`` and what it got."""
    if not callable(env_fn):
        raise TypeError(f"{name} must be a callable that returns a TorchRL env, got {type(env_fn).__name__}")
    env = env_fn()
    if not isinstance(env, EnvBase):
        raise TypeError(f"{name}() returned {type(env).__name__}, expected a TorchRL env (torchrl.envs.EnvBase; a gymnasium env: torchrl.envs.GymWrapper(env))")
    return env


def check_env_keys(env: EnvBase, *, name: str = "env") -> int | None:
    """Check that ``env`` has what a session reads; returns the observation size (``None`` for a dict observation).

    An ``"observation"`` (a vector, or a ``Composite`` of named entries: :mod:`fdtorchrl.observations`),
    an ``"action"`` vector and a boolean ``"success"`` (in the observation or done specs). Each failure
    is one ``ValueError`` naming the spec.
    """
    obs_spec = env.full_observation_spec
    if keys.OBS not in obs_spec.keys():
        hint = " (TorchRL's 'pixels': fdtorchrl.observations.torchrl_names(env) moves it into the observation)" if "pixels" in obs_spec.keys() else ""
        raise ValueError(f"{name} has no {keys.OBS!r} in its observation spec (keys: {sorted(map(str, obs_spec.keys(True, True)))}){hint}; rename it, e.g. with torchrl.envs.RenameTransform")
    if isinstance(obs_spec[keys.OBS], Composite):
        obs_dim = None
    else:
        obs_shape = tuple(obs_spec[keys.OBS].shape[env.batch_dims :])
        if len(obs_shape) != 1:
            raise ValueError(f"{name}'s {keys.OBS!r} has shape {list(obs_shape)} per env, expected a vector [obs_dim] or a Composite of named entries (fdtorchrl.observations)")
        obs_dim = obs_shape[0]
    if not _has(env.full_action_spec, keys.ACTION) or len(env.full_action_spec[keys.ACTION].shape[env.batch_dims :]) != 1:
        raise ValueError(f"{name} needs an {keys.ACTION!r} vector in its action spec (keys: {sorted(map(str, env.full_action_spec.keys(True, True)))})")
    if not (_has(obs_spec, keys.SUCCESS) or _has(env.full_done_spec, keys.SUCCESS)):
        raise ValueError(f"{name} reports no {keys.SUCCESS!r} (a bool per step, in its observation or done spec): success rates and successful chunks need it")
    success = _spec(env, keys.SUCCESS)
    if success.dtype != torch.bool or success.shape[env.batch_dims :].numel() != 1:
        raise ValueError(
            f"{name}'s {keys.SUCCESS!r} spec is {_what(success)}, expected {_SUCCESS}: declare it so, "
            f"e.g. default_info_dict_reader([{keys.SUCCESS!r}], spec=[Categorical(2, shape=(1,), dtype=torch.bool)])"
        )
    return obs_dim


def env_bounds(env: EnvBase, *, name: str = "env") -> ActionBounds:
    """``env``'s action bounds (:class:`~fdtorchrl.bounds.ActionBounds`: its ``"action"`` spec's ``Bounded``
    low and high, or none for ``Unbounded``); any other spec, or bounds that are no box, is one ``ValueError`` naming ``name``."""
    try:
        return ActionBounds.of_env(env)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: {err}") from None


#: what a session reads as ``"success"``: one flag per step, like ``"done"``
_SUCCESS = "torch.bool of shape [1]"


def _spec(env: EnvBase, key: str):
    return env.full_observation_spec[key] if _has(env.full_observation_spec, key) else env.full_done_spec[key]


def _what(x) -> str:
    """A tensor's (or spec's) dtype and shape, as an error quotes it."""
    return f"{x.dtype} of shape {list(x.shape)}"


def check_env_step(env: EnvBase, *, name: str = "env") -> None:
    """One real reset and one real step of ``env`` (a random action; torch's generator is put back):
    the ``"observation"`` and ``"success"`` it returns must have the dtypes and shapes of its specs
    (which :func:`check_env_keys` checked). Each failure, the env's own error included, is one ``ValueError`` naming the key.
    """
    out = {}
    for stage in ("reset", "step"):
        try:
            with torch.random.fork_rng(devices=[]):
                out[stage] = env.reset() if stage == "reset" else env.rand_step(out["reset"].clone()).get(keys.NEXT)
        except Exception as err:
            raise ValueError(f"{name} failed at its first {stage}{_reading(err)}: {type(err).__name__}: {cut(str(err), 200)}") from None
        obs_spec = env.full_observation_spec[keys.OBS]
        if isinstance(obs_spec, Composite):
            check_observation(out[stage].get(keys.OBS, None), env.full_observation_spec_unbatched[keys.OBS], name=f"{name}'s {keys.OBS!r} after its first {stage}", batch_dims=env.batch_dims)
        for key in (keys.OBS, keys.SUCCESS) if not isinstance(obs_spec, Composite) else (keys.SUCCESS,):
            spec, value = _spec(env, key), out[stage].get(key, None)
            if value is None and (stage == "step" or key == keys.OBS):
                raise ValueError(f"{name} returned no {key!r} after its first {stage}, though its specs declare it ({_what(spec)})")
            if value is not None and (not isinstance(value, torch.Tensor) or value.dtype != spec.dtype or value.shape != spec.shape):
                found = _what(value) if isinstance(value, torch.Tensor) else type(value).__name__
                raise ValueError(f"{name}'s {key!r} after its first {stage} is {found}, but its spec says {_what(spec)}")


def _reading(err: BaseException) -> str:
    """`` reading info['key']`` when ``err`` was raised inside a TorchRL info-dict reader (a gymnasium env's
    info values must be numpy arrays: TorchRL's reader fails on a Python ``bool`` or ``float``), else ``""``."""
    import traceback

    from torchrl.envs.gym_like import BaseInfoDictReader

    for frame, _ in traceback.walk_tb(err.__traceback__):
        if isinstance(frame.f_locals.get("self"), BaseInfoDictReader):
            key = frame.f_locals.get("key")
            return f" reading info[{key!r}] (expected a numpy array, for {keys.SUCCESS!r} np.array([flag]))" if key is not None else " in its info-dict reader"
    return ""


def check_env(env: EnvBase, base: GenerativePolicy, *, name: str = "env") -> int | None:
    """:func:`check_env_keys`, then the env against ``base``: its action size and observation (its size,
    or for a dict every entry the base's ``observation_spec`` names); returns the size (``None``: a dict)."""
    obs_dim = check_env_keys(env, name=name)
    act_dim = env.full_action_spec[keys.ACTION].shape[-1]
    if act_dim != base.action_shape[1]:
        raise ValueError(f"{name}'s {keys.ACTION!r} has {act_dim} dims, but the base's chunks have {base.action_shape[1]} (action_shape {list(base.action_shape)})")
    if obs_dim is None:
        unbatched = env.full_observation_spec_unbatched[keys.OBS]
        wanted = base.observation_spec
        if not isinstance(wanted, Composite):
            raise ValueError(f"{name}'s {keys.OBS!r} is a dict {describe(unbatched)}, but the base reads a vector {describe(wanted)}")
        check_observation(unbatched.zero(), wanted, name=f"{name}'s {keys.OBS!r} (its spec)", batch_dims=0)
        probe = unbatched.zero((1,))
    else:
        probe = torch.zeros(1, obs_dim)
    try:
        with torch.no_grad():
            base.sample(probe, torch.zeros(1, *base.noise_shape))
    except Exception as err:  # the base's own error, named
        what = f"of size {obs_dim}" if obs_dim is not None else describe(env.full_observation_spec_unbatched[keys.OBS])
        raise ValueError(f"the base cannot act on {name}'s observations {what}: {type(err).__name__}: {err}") from None
    return obs_dim


class DeploymentEnv:
    """A picklable env factory: ``num_envs`` copies of the user's env, ready for a deployed policy.

    Calls ``env_fn.batched(num_envs)`` when the factory has such a method (the built-in
    task envs batch their copies in one vector env), else batches ``env_fn()`` copies
    in a :class:`~torchrl.envs.SerialEnv`; then adds a
    :class:`~torchrl.envs.StepCounter` if the env has none, and :func:`deployment_primer`.
    The result is what TorchRL's collectors build in each worker.

    Args:
        env_fn: returns one unbatched TorchRL env (a callable, or an ``EnvCreator``).
        base: the frozen base (for the state's shapes).

    Keyword Args:
        num_envs: copies per worker.
        seed: ``env.set_seed(seed)`` after building (``None``: not seeded).
        episode_rng_state: then restore the built-in task envs' episode generators to this
            (:func:`~fdtorchrl.envs.common.episode_rng_state`), so the first episode is the one a
            checkpointed session would have run next.
        transforms: returns further transforms to append, new ones for each env built (``None``: none);
            e.g. :meth:`~fdtorchrl.operators.env_reported.EnvOperator.env_transforms`.
        transforms_seed: reseed the generators those transforms declare (:func:`~fdtorchrl.randomness.reseed`;
            ``None``: they keep their states). A scripted person inside the env (its gate's draws) is built from a
            copy in each collector worker: the session gives worker ``i > 0`` its own seed, as it does the policy's
            generators, so workers do not replay each other's takeovers.
    """

    def __init__(
        self,
        env_fn: EnvFn,
        base: GenerativePolicy,
        *,
        num_envs: int = 1,
        seed: int | None = None,
        episode_rng_state: list | None = None,
        transforms: Callable[[], Sequence[Transform]] | None = None,
        transforms_seed: int | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.env_fn, self.num_envs, self.seed, self.episode_rng_state = env_fn, num_envs, seed, episode_rng_state
        self.transforms, self.transforms_seed = transforms, transforms_seed
        self.action_shape, self.noise_shape = tuple(base.action_shape), tuple(base.noise_shape)

    def __call__(self) -> TransformedEnv:
        batched = getattr(self.env_fn, "batched", None)
        env = batched(self.num_envs) if batched is not None else SerialEnv(self.num_envs, self.env_fn)
        if env.batch_size != torch.Size([self.num_envs]):
            raise ValueError(f"the env factory built an env of batch size {list(env.batch_size)}, expected [{self.num_envs}]: env_fn must return one unbatched env")
        transforms = [] if _has(env.full_observation_spec, keys.STEP_COUNT) else [StepCounter()]
        extra = list(self.transforms()) if self.transforms is not None else []
        if self.transforms_seed is not None:
            reseed(extra, self.transforms_seed)
        env = env.append_transform(Compose(*transforms, deployment_primer(self.action_shape, self.noise_shape), *extra))  # in place if the factory built a TransformedEnv
        if self.seed is not None:
            env.set_seed(self.seed)
        if self.episode_rng_state is not None:
            from fdtorchrl.envs.common import set_episode_rng_state

            set_episode_rng_state(env, self.episode_rng_state)
        return env
