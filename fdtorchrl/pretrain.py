"""Make a frozen base policy here: scripted demonstrations, then flow matching.

No weights are downloaded: a small flow-matching head is trained from
the task's scripted expert (MetaWorld's, or :class:`~fdtorchrl.operators.scripted.LiftExpert`) with execution noise, deterministically for a
seed, and cached on disk under a name derived from its settings.

With ``tasks`` (a :class:`~fdtorchrl.envs.conditioning.TaskSet`'s name, e.g. ``"mt17"``) it is a
generalist base: scripted demos of every task of the set (each task's own count), each
observation with the task's one-hot appended, tasks sampled equally in training.

With ``cameras`` (e.g. ``"corner"``) it is a pixel base (:mod:`fdtorchrl.policies.pixels`): the demos
run on the camera env, rendered only where a chunk starts (every ``demo_stride`` steps); the
scripted teacher reads the privileged state, the base the images and the proprioception.
"""

from __future__ import annotations

import gc
import hashlib
import json
import logging
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType
from tqdm.auto import tqdm

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.collection import make_collector
from fdtorchrl.data.chunks import episode_segments
from fdtorchrl.envs import make_env
from fdtorchrl.envs.conditioning import TaskSet, task_set
from fdtorchrl.limits import BATCH, DEPTH, LR, SEED, STEPS, WIDTH, check_lengths, check_ranges
from fdtorchrl.operators.base import Operator
from fdtorchrl.operators.scripted import scripted_expert
from fdtorchrl.policies import FAMILIES, get_family, own_family
from fdtorchrl.policies.flow_matching import FlowMatchingPolicy
from fdtorchrl.randomness import generators

log = logging.getLogger(__name__)


#: Bumped whenever the code that turns a PretrainConfig into a base changes its result, so a cache
#: never serves a base the current code would not train. 2: demos collected with the vector env's
#: autoreset disabled (bases cached before that fix were trained on other demos).
PIPELINE_VERSION = 2

#: the family of a pixel base (``PretrainConfig.cameras``)
PIXEL_FAMILY = "pixel_flow_matching"


@dataclass
class PretrainConfig:
    """How the base policy is made.

    Attributes:
        task: a MetaWorld v3 task, robosuite's ``"Lift"`` or a gym-hil task (:func:`fdtorchrl.envs.make_env`).
        num_demos: scripted demonstrations (successful ones are kept).
        action_noise: std of Gaussian noise added to the executed expert action.
        labels: ``"executed"`` (the noisy actions that were executed: the base learns an
            action distribution with spread, whose noise FlowDAgger can steer) or
            ``"expert"`` (the clean expert actions, DART-style: a near-deterministic base).
        max_episode_steps: demo horizon.
        horizon: chunk length H.
        num_steps: Euler steps K.
        hidden: MLP width.
        depth: velocity MLP depth.
        train_steps: flow-matching gradient steps.
        batch_size: chunks per step.
        lr: Adam learning rate.
        seed: seeds demos and training.
        family: the base's generative family (:data:`fdtorchrl.policies.FAMILIES`):
            ``"flow_matching"``, ``"ddim"`` or ``"wam"``.
        tasks: ``""`` (a base for ``task`` alone) or a generalist's task set
            (:func:`~fdtorchrl.envs.conditioning.task_set`: ``"mt17"`` or ``"task:demos,..."``);
            its per-task demo counts replace ``num_demos`` and ``task`` plays no part.
        cameras: ``""`` (a state base) or the cameras of a pixel base, comma-separated
            (``"corner"``, ``"corner,gripperPOV"``); cameras with the default family pick
            ``"pixel_flow_matching"``, the flow-matching family that reads them.
        image_size: a pixel base's image height and width.
        demo_stride: a pixel base's demos are rendered, and give a chunk, every ``demo_stride``
            steps (``0``: every ``horizon`` steps, at the chunk boundaries).
        demos_from: ``""`` (scripted demos) or a local LeRobotDataset directory whose episodes are the
            demos instead (:func:`fdtorchrl.data.lerobot.read_demos`; needs the ``lerobot`` extra):
            ``observation.state`` (the env's observation vector, or a pixel base's state),
            ``observation.images.<camera>`` for each of ``cameras``, ``action``, and ``next.success``
            where it has one (else every episode counts as a success). ``num_demos``,
            ``action_noise`` and ``labels`` then play no part; the cache name holds the dataset's SHA-256.
        demos_fps: the fps ``demos_from`` must record (``0``: the task's control rate,
            :func:`~fdtorchrl.envs.tasks.task_fps`).

    ``train_steps=None`` is 3000 for one task, the task set's own count for a generalist.

    Ranges (:mod:`fdtorchrl.limits`): ``num_demos`` in ``[1, 10**5]``, ``action_noise`` finite in
    ``[0, 10]``, ``max_episode_steps`` in ``[1, 10**5]``, ``horizon`` in ``[1, 1024]``, ``num_steps``
    in ``[1, 10**4]``, ``hidden`` in ``[1, 2**14]``, ``depth`` in ``[1, 64]``, ``train_steps`` in
    ``[1, 10**8]``, ``batch_size`` in ``[1, 2**20]``, ``lr`` finite in ``(0, 10]``, ``seed`` in ``[0, 2**31 - 1]``,
    ``image_size`` in ``[8, 1024]``, ``demo_stride`` in ``[0, 1024]``.
    """

    task: str = "assembly-v3"
    num_demos: int = 20
    action_noise: float = 0.2
    labels: str = "executed"
    max_episode_steps: int = 300
    horizon: int = 4
    num_steps: int = 10
    hidden: int = 256
    depth: int = 3
    train_steps: int | None = None
    batch_size: int = 256
    lr: float = 1e-3
    seed: int = 0
    family: str = "flow_matching"
    tasks: str = ""
    cameras: str = ""
    image_size: int = 64
    demo_stride: int = 0
    demos_from: str = ""
    demos_fps: int = 0

    def __post_init__(self):
        check_lengths(self, ("task", "labels", "family", "tasks", "cameras", "demos_from"))
        check_ranges(
            self,
            {
                "num_demos": (1, 10**5),
                "action_noise": (0, 10.0),
                "max_episode_steps": STEPS,
                "horizon": (1, 1024),
                "num_steps": (1, 10**4),
                "hidden": WIDTH,
                "depth": DEPTH,
                "train_steps": (1, 10**8),
                "batch_size": BATCH,
                "lr": LR,
                "seed": SEED,
                "image_size": (8, 1024),
                "demo_stride": (0, 1024),
                "demos_fps": (0, 10**5),
            },
        )
        if self.cameras and self.family == "flow_matching":
            self.family = PIXEL_FAMILY  # cameras name a pixel base: the one flow-matching family that reads them
        if not own_family(self.family):  # one line: an unknown name, or an adapter of another library's checkpoints
            raise ValueError(
                FAMILIES.unknown(self.family)
                if self.family not in FAMILIES
                else f"base.family {self.family!r} adapts LeRobot checkpoints, which are loaded (base_path=, from_pretrained), not pretrained here"
            )
        if self.labels not in ("executed", "expert"):
            raise ValueError(f"labels must be 'executed' or 'expert', got {self.labels!r}")
        if self.tasks:
            task_set(self.tasks)  # raises on an unknown set
        if bool(self.cameras) != (self.family == PIXEL_FAMILY):
            raise ValueError(f"cameras={self.cameras!r} with family={self.family!r}: a pixel base needs both cameras and family {PIXEL_FAMILY!r}, a state base neither")
        if self.cameras and self.tasks:
            raise ValueError(f"cameras={self.cameras!r} with tasks={self.tasks!r}: a pixel base is for one task")
        if self.demos_from and self.tasks:
            raise ValueError(f"demos_from={self.demos_from!r} with tasks={self.tasks!r}: a dataset's demos are for one task")

    @property
    def stride(self) -> int:
        """Steps between a pixel base's rendered demo observations (``demo_stride``, or ``horizon``)."""
        return self.demo_stride or self.horizon

    @property
    def task_set(self) -> TaskSet | None:
        """The generalist's task set, ``None`` for a single-task base."""
        return task_set(self.tasks) if self.tasks else None

    @property
    def steps(self) -> int:
        """The gradient steps ``train_steps`` resolves to."""
        if self.train_steps is not None:
            return self.train_steps
        return self.task_set.train_steps if self.tasks else 3000

    @property
    def name(self) -> str:
        """What the cache file is named after: the task, or the generalist's task set."""
        return self.task_set.name if self.tasks else self.task

    def digest(self) -> str:
        """Names the cached base: these settings and :data:`PIPELINE_VERSION`.

        ``family`` is left out (the cache file's prefix names it), so flow-matching bases
        cached before families were selectable keep their names; so is ``tasks`` for a
        single-task base, and ``train_steps`` enters resolved. A generalist's digest holds its
        per-task demo counts instead of ``task`` and ``num_demos``. A pixel base's fields
        (``cameras``, ``image_size``, ``demo_stride``) enter only for a pixel base, so a state base's
        digest is the one it had before they existed.
        """
        payload = {**asdict(self), "pipeline_version": PIPELINE_VERSION, "train_steps": self.steps}
        payload.pop("family")
        if not self.cameras:
            for name in ("cameras", "image_size", "demo_stride"):
                del payload[name]
        if payload.pop("demos_from"):  # the dataset's content, not its path, names the base
            from fdtorchrl.data.lerobot import dataset_digest

            payload["dataset"] = dataset_digest(self.demos_from) if Path(self.demos_from).is_dir() else self.demos_from
        else:
            del payload["demos_fps"]
        if payload.pop("tasks"):
            del payload["task"], payload["num_demos"]
            payload["demos"] = self.task_set.demos
        return hashlib.sha1(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:10]

    def describe(self, family: str | None = None) -> str:
        """What this base is, in words: its family (``family``, default ``self.family``), size, demos and training steps."""
        if self.tasks:
            ts = self.task_set
            what = f"task set {ts.name} ({len(ts.demos)} tasks, {sum(ts.demos.values())} scripted demos)"
        elif self.cameras:
            what = f"{self.task} (camera(s) {self.cameras} at {self.image_size}x{self.image_size}, {self.num_demos} scripted demos rendered every {self.stride} steps)"
        else:
            what = f"{self.task} ({self.num_demos} scripted demos)"
        if self.demos_from:
            what = f"{self.task}{' (camera(s) ' + self.cameras + ')' if self.cameras else ''} (the demos of the LeRobotDataset {self.demos_from})"
        size = f"hidden {self.hidden}, depth {self.depth}, H={self.horizon}, K={self.num_steps}"
        return f"{family or self.family} base ({size}) for {what}, {self.steps} training steps"


class NoisyExpertPolicy(TensorDictModuleBase):
    """Executes the operator's action plus Gaussian noise; records the clean one as ``"expert_action"``.

    The operator reads ``"privileged_state"`` where the env gives it (a scripted teacher of a
    camera env), else ``"observation"``. With ``render_every``, it writes ``"render"``: True
    where the next observation's step count is a multiple of ``render_every`` (a camera env
    renders only there). The executed action is clamped into ``bounds``, the env's action bounds
    (:class:`~fdtorchrl.bounds.ActionBounds`; ``None``: not clamped), which the operator is also given.
    """

    def __init__(self, operator: Operator, *, noise_std: float, generator: torch.Generator | None = None, render_every: int | None = None, bounds: ActionBounds | None = None):
        super().__init__()
        self.operator, self.bounds = operator, bounds
        if bounds is not None:
            operator.set_bounds(bounds)
        self.noise_std = noise_std
        self.generator = generator
        self.render_every = render_every
        self.in_keys = [keys.OBS]
        self.out_keys = [keys.ACTION, keys.EXPERT_ACTION] + ([keys.RENDER] if render_every else [])

    def reset_state(self) -> None:
        """Episode-boundary hook of the adaptation loop; the operator is reset per env on ``step_count == 0``."""

    def generators(self) -> list[torch.Generator]:
        """The noise's generator, then the operator's (:mod:`fdtorchrl.randomness`)."""
        return generators(self.generator, self.operator)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if keys.STEP_COUNT in td.keys():
            started = td.get(keys.STEP_COUNT).reshape(td.batch_size[0]) == 0
            if started.any():
                self.operator.reset(started)
        expert = self.operator.act(td.get(keys.PRIVILEGED) if keys.PRIVILEGED in td.keys() else td.get(keys.OBS))
        noise = torch.randn(expert.shape, generator=self.generator) * self.noise_std
        td.set(keys.EXPERT_ACTION, expert)
        td.set(keys.ACTION, expert + noise if self.bounds is None else self.bounds.clamp(expert + noise))
        if self.render_every and keys.STEP_COUNT in td.keys():  # without a step count the env renders every step
            td.set(keys.RENDER, (td.get(keys.STEP_COUNT) + 1) % self.render_every == 0)
        return td


@torch.no_grad()
def collect_demos(operator: Operator, env, *, max_steps: int, noise_std: float, seed: int, render_every: int | None = None) -> TensorDictBase:
    """``max_steps`` steps of every env of a batched env, ``[B, T]``, through the TorchRL collector that
    runs every other rollout (:func:`~fdtorchrl.collection.make_collector`); only each env's first
    episode is meaningful (``render_every``: see :class:`NoisyExpertPolicy`). The same steps as
    ``env.rollout(max_steps, policy, break_when_any_done=False)``."""
    env.set_seed(seed)
    policy = NoisyExpertPolicy(operator, noise_std=noise_std, generator=torch.Generator().manual_seed(seed), render_every=render_every, bounds=ActionBounds.of_env(env))
    frames = env.batch_size.numel() * max_steps
    # no frame budget: a collector that reaches its total_frames closes the env, which is the caller's; one batch is taken
    collector = make_collector(env, policy, frames_per_batch=frames, trajs_per_batch=None, total_frames=-1, exploration_type=ExplorationType.RANDOM)
    try:
        return next(iter(collector)).exclude("collector")
    finally:
        collector.shutdown(close_env=False)  # the caller's env


def demo_chunks(rollout: TensorDictBase, horizon: int, *, labels: str = "executed", gamma: float = 0.99, stride: int = 1) -> TensorDict:
    """``(observation, chunk)`` pairs from the first episode of each env, if it succeeded.

    ``labels`` picks the chunk: the ``"executed"`` actions or the clean ``"expert"`` ones.
    Each pair also carries what a world-action model predicts: ``"future_observation"``, the
    observation ``horizon`` steps later (the episode's last one where it ends sooner), and
    ``"value"``, ``gamma ** (steps from the chunk's start to the success)``. A chunk starts
    every ``stride`` steps (where a camera env rendered). An observation TensorDict (a camera
    env's) gets no ``"future_observation"``: the observation ``horizon`` steps on may not be rendered.
    """
    obs, chunks, future, value = [], [], [], []
    seen: set[int] = set()
    source = rollout.get(keys.ACTION if labels == "executed" else keys.EXPERT_ACTION)
    vector = isinstance(rollout.get(keys.OBS), torch.Tensor)
    for b, start, stop, success in episode_segments(rollout):
        if b in seen:
            continue
        seen.add(b)
        if not success or stop - start < horizon:
            continue
        t = torch.arange(start, stop - horizon + 1, stride)
        obs.append(rollout.get(keys.OBS)[b, t])
        chunks.append(source[b, t[:, None] + torch.arange(horizon)])
        if vector:
            future.append(rollout.get((keys.NEXT, keys.OBS))[b, (t + horizon - 1).clamp(max=stop - 1)])
        value.append(gamma ** (stop - t).to(torch.float32))
    if not obs:
        raise RuntimeError("no successful demonstration: lower action_noise or raise max_episode_steps")
    obs_t = torch.cat(obs)
    data = {keys.OBS: obs_t, keys.EXPERT_CHUNK: torch.cat(chunks), keys.VALUE: torch.cat(value)}
    if vector:
        data[keys.FUTURE_OBS] = torch.cat(future)
    return TensorDict(data, batch_size=[obs_t.shape[0]])


def train_flow_matching(
    policy: FlowMatchingPolicy,
    data: TensorDictBase,
    *,
    steps: int,
    batch_size: int,
    lr: float,
    seed: int,
    progress: bool = True,
    weights: torch.Tensor | None = None,
) -> list[float]:
    """Fit ``policy`` to ``data`` (``"observation"``, ``"expert_chunk"``, ...) with its family's ``demo_loss``; returns losses.

    ``weights`` (one per item of ``data``): batches are drawn with these probabilities instead of uniformly.
    """
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = []
    policy.train()
    for _ in tqdm(range(steps), desc="pretrain base", disable=not progress, leave=False):
        if weights is None:
            idx = torch.randint(0, data.batch_size[0], (batch_size,), generator=gen)
        else:
            idx = torch.multinomial(weights, batch_size, replacement=True, generator=gen)
        loss = policy.demo_loss(data[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    policy.eval()
    return losses


def task_demo_chunks(cfg: PretrainConfig, task: str, num_demos: int) -> TensorDict:
    """:func:`demo_chunks` of ``num_demos`` noisy scripted demos of ``task`` under ``cfg``'s settings."""
    pixels = {"cameras": tuple(cfg.cameras.split(",")), "image_size": cfg.image_size} if cfg.cameras else {}
    env = make_env(task, num_envs=num_demos, max_episode_steps=cfg.max_episode_steps, **pixels)
    stride = cfg.stride if cfg.cameras else None
    rollout = collect_demos(scripted_expert(task), env, max_steps=cfg.max_episode_steps, noise_std=cfg.action_noise, seed=cfg.seed, render_every=stride)
    env.close()
    del env
    gc.collect()  # a closed batch of MetaWorld envs sits in reference cycles until collected (one per task of a generalist)
    return demo_chunks(rollout, cfg.horizon, labels=cfg.labels, stride=stride or 1)


def dataset_demo_chunks(cfg: PretrainConfig) -> TensorDict:
    """:func:`demo_chunks` of the episodes of the LeRobotDataset ``cfg.demos_from``, checked against the task env's
    observation and action (and its fps) before any frame is read."""
    from fdtorchrl.data.lerobot import expected_features, read_demos
    from fdtorchrl.envs.tasks import task_fps

    cameras = tuple(cfg.cameras.split(",")) if cfg.cameras else ()
    env = make_env(cfg.task, num_envs=1, max_episode_steps=cfg.max_episode_steps, **({"cameras": cameras, "image_size": cfg.image_size} if cameras else {}))
    try:
        obs_spec, action_dim = env.observation_spec[keys.OBS], int(env.action_spec.shape[-1])
    finally:
        env.close()
    state_dim = int((obs_spec[keys.STATE] if cameras else obs_spec).shape[-1])
    expected = expected_features(state_dim=state_dim, action_dim=action_dim, cameras=cameras, image_size=cfg.image_size)
    what = f"the base for {cfg.task!r}" + (f" (camera(s) {cfg.cameras} at {cfg.image_size}x{cfg.image_size})" if cameras else "")
    rollout = read_demos(cfg.demos_from, expected, fps=cfg.demos_fps or task_fps(cfg.task), what=what)
    return demo_chunks(rollout, cfg.horizon, labels="executed", stride=cfg.stride if cameras else 1)


def generalist_demo_chunks(cfg: PretrainConfig) -> tuple[TensorDict, torch.Tensor]:
    """Every task's demo chunks, the task's one-hot appended to ``"observation"`` (and
    ``"future_observation"``); with per-chunk sampling weights that draw every task equally."""
    ts = cfg.task_set
    parts, weights = [], []
    for task, n in ts.demos.items():
        try:
            data = task_demo_chunks(cfg, task, n)
        except RuntimeError as err:
            raise RuntimeError(f"task {task!r} of task set {ts.name!r}: {err}") from None
        vec = ts.one_hot(task).expand(data.batch_size[0], -1)
        for key in (keys.OBS, keys.FUTURE_OBS):
            data.set(key, torch.cat([data.get(key), vec], dim=-1))
        parts.append(data)
        weights.append(torch.full((data.batch_size[0],), 1.0 / data.batch_size[0]))
    return torch.cat(parts), torch.cat(weights)


def pretrain_base(cfg: PretrainConfig, *, progress: bool = True, family: type | None = None) -> FlowMatchingPolicy:
    """Collect ``cfg.num_demos`` scripted demos and train a base of ``family`` on them (its ``demo_loss``);
    for a generalist (``cfg.tasks``), every task's demos (:func:`generalist_demo_chunks`); with
    ``cfg.demos_from``, a LeRobotDataset's episodes (:func:`dataset_demo_chunks`).

    ``family``: a policy class (default: the one ``cfg.family`` names), :class:`FlowMatchingPolicy`
    or a head built on its networks, e.g. :class:`~fdtorchrl.policies.diffusion.DDIMPolicy`.
    """
    family = family or get_family(cfg.family)
    torch.manual_seed(cfg.seed)
    if cfg.demos_from:
        data, weights = dataset_demo_chunks(cfg), None
    elif cfg.tasks:
        data, weights = generalist_demo_chunks(cfg)
    else:
        data, weights = task_demo_chunks(cfg, cfg.task, cfg.num_demos), None
    sizes = dict(action_dim=data.get(keys.EXPERT_CHUNK).shape[-1], horizon=cfg.horizon, num_steps=cfg.num_steps, hidden=cfg.hidden, depth=cfg.depth)
    if cfg.cameras:
        state = data.get((keys.OBS, keys.STATE))
        policy = family.build(state_dim=state.shape[-1], cameras=cfg.cameras, image_size=cfg.image_size, **sizes)
        policy.state_norm.fit(state)
    else:
        policy = family.build(obs_dim=data.get(keys.OBS).shape[-1], **sizes)
        policy.obs_norm.fit(data.get(keys.OBS))
    train_flow_matching(policy, data, steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, seed=cfg.seed, progress=progress, weights=weights)
    return policy.freeze()


def default_cache_dir() -> Path:
    """``$FDTORCHRL_CACHE`` or ``~/.cache/fdtorchrl``."""
    return Path(os.environ.get("FDTORCHRL_CACHE", Path.home() / ".cache" / "fdtorchrl"))


def cache_path(cfg: PretrainConfig, cache_dir: str | Path | None = None, family: type | None = None) -> Path:
    """Where :func:`load_or_pretrain` caches the base of ``family`` (default: ``cfg.family``) for ``cfg``."""
    family = family or get_family(cfg.family)
    prefix = "base" if family is FlowMatchingPolicy else f"base-{family.family}"
    return Path(cache_dir or default_cache_dir()) / f"{prefix}-{cfg.name.replace('/', '_')}-{cfg.digest()}.pt"  # gym-hil's ids hold a slash


@contextmanager
def torch_threads(n: int | None):
    """Run the block with ``n`` intra-op torch threads (``None``: as set), restoring the setting after."""
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _say(message: str, progress: bool) -> None:
    """A stage's line: on stderr beside the progress bars when ``progress``, else logged at INFO (tests and benchmarks stay quiet)."""
    if progress:
        tqdm.write(message, file=sys.stderr)
    else:
        log.info(message)


def load_or_pretrain(
    cfg: PretrainConfig,
    *,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    family: type | None = None,
    threads: int | None = 1,
) -> FlowMatchingPolicy:
    """The cached base of ``family`` (default: ``cfg.family``) for ``cfg`` if there is one, else pretrain it and cache it.

    Says which, in a line naming the base (:meth:`PretrainConfig.describe`) and the cache file, and
    when pretrained, how long it took. ``threads``: intra-op torch threads while pretraining (restored
    after; ``None``: as set). One thread is the default: on a loaded 2-core machine two threads ran
    the training steps several times slower (``benchmarks/results/pretrain_threads.md``).
    """
    family = family or get_family(cfg.family)
    path = cache_path(cfg, cache_dir, family)
    if path.is_file():
        _say(f"base: the cached {cfg.describe(family.family)}: {path}", progress)
        return family.load(path).freeze()
    _say(f"pretraining the {cfg.describe(family.family)}: collecting the demos, then training; caches it at {path}", progress)
    start = time.perf_counter()
    with torch_threads(threads):
        policy = pretrain_base(cfg, progress=progress, family=family)
    policy.save(path)
    _say(f"pretrained in {time.perf_counter() - start:.0f} s on {threads or torch.get_num_threads()} torch thread(s): {path}", progress)
    return policy
