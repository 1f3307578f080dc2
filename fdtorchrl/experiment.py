"""The adaptation experiment, top to bottom: base, operator, deploy / correct / invert / train, evaluate.

``run(ExperimentConfig())`` is the main job: it pretrains (or loads) the base,
evaluates it, adapts it with the chosen algorithm for ``episodes`` episodes
with the operator in the loop, evaluates every ``eval_every`` episodes on the
same fixed initial states, and writes a run directory. This module holds the settings and
turns them into the session's parts (env factory, operator and gate, logger); the loop itself is
:class:`fdtorchrl.session.Session` (checkpointed after every episode; ``run`` and ``resume`` live there).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from fdtorchrl.algorithms import ALGORITHMS, make_config, owners_of, settings_of
from fdtorchrl.algorithms.flowdagger import steer_gate_for
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.data.corrections import load_corrections
from fdtorchrl.envs import TaskEnv, task_names
from fdtorchrl.inversion.common import TYPICAL_SQ_NORM
from fdtorchrl.io import RunDirError, dataclass_problem, read_json
from fdtorchrl.limits import BATCH, COUNT, SEED, STEPS, check_lengths, check_ranges, closest, cut
from fdtorchrl.operators.base import Gate, Operator
from fdtorchrl.operators.env_reported import EnvInterventionPolicy, EnvOperator
from fdtorchrl.operators.gating import AnyGate, DisagreementGate, RandomStepGate
from fdtorchrl.operators.imperfect import action_model, apply_operator_model, check_operator_model
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.operators.scripted import scripted_expert
from fdtorchrl.policies import load_policy
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.steered import ChunkExecutor
from fdtorchrl.pretrain import NoisyExpertPolicy, PretrainConfig, cache_path, load_or_pretrain
from fdtorchrl.registry import Registry, load_plugins
from fdtorchrl.workers import GUARD_HINT, unguarded_main

log = logging.getLogger(__name__)


_LOGGER_PACKAGES = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb"}


@dataclass
class ExperimentConfig:
    """The main job's settings; every field can be overridden from the command line.

    Attributes:
        task: a MetaWorld v3 task or robosuite's ``"Lift"`` (:func:`fdtorchrl.envs.make_env`).
        algorithm: registered algorithm name (``fdtorchrl.algorithms.ALGORITHMS``).
        seed: seeds the adaptation episodes, the noise policy and (unless ``base_seed``) the base.
        base_seed: seed of the base policy (``None``: ``seed``).
        episodes: adaptation episodes.
        eval_every: evaluate after every this many episodes.
        eval_episodes: evaluation episodes (one batched env each).
        eval_seed: initial states of the evaluation episodes (the same at every evaluation).
        max_episode_steps: episode horizon.
        execute_steps: actions played per chunk before resampling (receding horizon).
        gate: ``"disagreement"``, ``"random"``, ``"both"``, or a gate registered in :data:`GATES`.
        disagreement_threshold: action gap above which the operator takes over (L2, each dim in units of its half range in
            the env's action bounds: on a ``[-1, 1]`` box, the plain L2 distance; :class:`~fdtorchrl.operators.gating.DisagreementGate`).
        random_takeover: ``(low, high)`` step range of the random gate.
        takeover_steps: steps the operator keeps control (``None``: rest of the episode).
        base: how the base policy is made: a :class:`PretrainConfig`, or a dict of its settings
            (stored as one). ``base.task`` follows ``task``, whatever it was given as: the base is
            pretrained on the task it adapts, so ``base.task`` is stored equal to ``task`` (and
            ``dataclasses.replace(cfg, task=...)`` moves it along).
            ``base.tasks`` (e.g. ``"mt17"``) makes it a generalist, pretrained on that task set, and
            ``task`` then picks the adapted task and its conditioning.
        updates_per_episode: optimiser steps after each episode, for every algorithm that trains (its
            config's field of that name; the frozen base ignores it). With ``batch_size``, the
            learning budget: it stays what it is when ``algorithm`` changes.
        batch_size: samples per optimiser step, for every algorithm that trains.
        algo: the algorithm's own settings: a dict of some fields of its config dataclass, or an
            instance of that dataclass (stored as the dict of its fields). A field that is no setting
            of ``algorithm`` is one error naming the algorithms it belongs to; the budget fields
            (``updates_per_episode``, ``batch_size``) given here move to the experiment's own, and
            one given in both places with two values is an error.
        run_dir: output directory (default ``runs/<task>-<algorithm>-s<seed>-<time>``).
        cache_dir: where pretrained bases are cached (default ``$FDTORCHRL_CACHE`` or ``~/.cache/fdtorchrl``).
        progress: show progress bars.
        torch_threads: intra-op threads of torch, pretraining included (1 is fastest for these small
            networks on 2 cores, and keeps its speed beside other processes: ``benchmarks/results/pretrain_threads.md``).
        logger: TorchRL logger for per-episode and evaluation metrics under ``<run_dir>/logs``:
            ``"csv"``, ``"tensorboard"`` or ``"wandb"`` (when installed), ``""`` for none.
        persist: keep the replay buffers on disk under ``<run_dir>/buffers`` and checkpoint
            after every episode, so the session can be resumed (see :mod:`fdtorchrl.session`).
        operator: who corrects: ``"scripted"`` (the task's scripted expert), ``"replay"`` (a recorded
            session, ``replay_from``), ``"keyboard"`` (teleoperation; needs ``pynput``) or ``"console"``
            (a person at the browser console, :mod:`fdtorchrl.console`, started by ``recipes/console.py``);
            ``"env"``: the env reports its interventions per step (gym-hil's keyboard or gamepad wrappers,
            a user's teleop: :mod:`fdtorchrl.operators.env_reported`; no policy-side gate), or
            ``"env_scripted"``: the task's scripted expert under ``gate`` inside the training env, reporting
            the same way (benchmarks and tests).
        replay_from: session directory or exported corrections played back by ``operator="replay"``.
        base_path: a saved base policy (a run's ``base.pt``, or any checkpoint
            :func:`fdtorchrl.policies.load_policy` reads) to adapt instead of pretraining one. A
            session records ``"base.pt"`` here, its own copy, and a resumed one reads its base
            only from there (``config.json`` is not trusted: a path outside the run directory
            is refused; pass ``Session.open(run_dir, base=...)`` for another).
        backend: where rollouts and evaluations run: ``"direct"`` (this process), ``"process"``
            (``workers`` processes) or ``"ray"`` (``workers`` Ray actors); see :mod:`fdtorchrl.collection`.
        workers: collector workers of the ``"process"`` and ``"ray"`` backends.
        ray_address: the Ray cluster to join (``"auto"``, ``"ray://host:10001"``; ``None``: start a local one).
        frames_per_batch: env steps per collector poll (``None``: 1 in-process, so each episode
            starts after the previous one's update; 32 per worker otherwise).
        update_every: train after every this many episodes (and after the last), each time for as many
            episodes' optimiser steps as were collected since (``updates_per_episode`` each), so the
            optimiser steps per episode stay the same in fewer, longer updates (1: after every episode).
        device: where the networks run and train (``"cpu"``, ``"cuda"``, ``"cuda:1"``); envs, replay
            buffers and files stay on the CPU and every noise draw is made on the CPU
            (:mod:`fdtorchrl.devices`).
        eval_in_background: run the evaluations in a worker process beside the adaptation loop
            (in-process backend, CPU, a picklable env factory and base; otherwise, or with
            ``False``, in this process between episodes). Each evaluates the policy as it was
            when its episode ended, and gives the same numbers either way.
        plugins: modules imported before anything is looked up by name (``--plugin my_package.plugin``):
            they register a user's algorithms, losses, inverters, families, operators, gates or envs
            (:mod:`fdtorchrl.registry`). Recorded in ``config.json``; a resumed session does not
            import them from there (a run directory runs no code): it asks for them again.
        operator_model: an imperfect operator, on top of any (:mod:`fdtorchrl.operators.imperfect`): e.g.
            ``{"noise": 0.2, "lag": 3, "seed": 0}``; keys ``noise``, ``bias``, ``sloppy``, ``wobble``,
            ``wobble_period`` (what it does), ``lag``, ``hand_back``, ``attention`` (when it holds control) and
            ``seed`` (of its draws; default ``seed + 3``). ``{}``: the operator as it is. An algorithm
            that learns from demonstrations (SFT) gets them from the operator with the action models
            alone (:func:`~fdtorchrl.operators.imperfect.action_model`): a demonstrator drives every step.

    Ranges (checked when the config is built, a resumed session's ``config.json`` included; see
    :mod:`fdtorchrl.limits`): seeds in ``[0, 2**31 - 1]``; ``episodes`` in ``[0, 10**6]``, ``eval_every``
    in ``[1, 10**6]``, ``eval_episodes`` in ``[1, 1000]``; ``max_episode_steps``, ``takeover_steps`` and
    ``random_takeover``'s bounds at most ``10**5``; ``execute_steps`` in ``[1, 1024]``;
    ``disagreement_threshold`` finite in ``[0, 10**6]``; ``torch_threads`` and ``workers`` in
    ``[1, 256]``; ``frames_per_batch`` and ``update_every`` at most ``10**6``; names at most 256 characters, paths 4096.
    """

    task: str = "assembly-v3"
    algorithm: str = "flowdagger"
    seed: int = 0
    base_seed: int | None = None
    episodes: int = 50
    eval_every: int = 10
    eval_episodes: int = 25
    eval_seed: int = 10_000
    max_episode_steps: int = 300
    execute_steps: int = 4
    gate: str = "disagreement"
    disagreement_threshold: float = 0.5
    random_takeover: tuple[int, int] = (20, 120)
    takeover_steps: int | None = 16
    base: PretrainConfig = field(default_factory=PretrainConfig)
    updates_per_episode: int = 100
    batch_size: int = 256
    algo: dict[str, Any] = field(default_factory=dict)
    run_dir: str | None = None
    cache_dir: str | None = None
    progress: bool = True
    torch_threads: int = 1
    logger: str = "csv"
    persist: bool = True
    operator: str = "scripted"
    replay_from: str | None = None
    base_path: str | None = None
    backend: str = "direct"
    workers: int = 1
    ray_address: str | None = None
    frames_per_batch: int | None = None
    update_every: int = 1
    device: str = "cpu"
    eval_in_background: bool = True
    plugins: tuple[str, ...] = ()
    operator_model: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        from fdtorchrl.collection import check_backend
        from fdtorchrl.devices import check_device

        check_lengths(self, ("task", "algorithm", "gate", "logger", "operator", "backend", "device"), paths=("run_dir", "cache_dir", "replay_from", "base_path", "ray_address"))
        check_ranges(
            self,
            {
                "seed": SEED,
                "base_seed": SEED,
                "eval_seed": SEED,
                "episodes": COUNT,
                "eval_every": (1, COUNT[1]),
                "eval_episodes": (1, 1000),
                "max_episode_steps": STEPS,
                "execute_steps": (1, 1024),
                "disagreement_threshold": (0, 1e6),
                "takeover_steps": STEPS,
                "torch_threads": (1, 256),
                "workers": (1, 256),
                "frames_per_batch": (1, COUNT[1]),
                "updates_per_episode": COUNT,
                "batch_size": BATCH,
                "update_every": (1, COUNT[1]),
            },
        )
        self.base = _base_for(self.base, self.task)
        takeover = self.random_takeover
        if not (isinstance(takeover, (tuple, list)) and len(takeover) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in takeover) and 0 <= takeover[0] <= takeover[1] <= STEPS[1]):
            raise ValueError(f"ExperimentConfig.random_takeover must be two integers low <= high in [0, {STEPS[1]}], got {cut(takeover)}")
        if not (isinstance(self.plugins, (tuple, list)) and all(isinstance(p, str) for p in self.plugins)):
            raise ValueError(f"ExperimentConfig.plugins must be module paths, got {cut(self.plugins)}")
        self.plugins = tuple(self.plugins)
        load_plugins(self.plugins)  # before the names below are looked up
        self.algo = _algo_settings(self)
        check_backend(self.backend, self.workers)
        check_device(self.device)
        if self.operator == "keyboard" and self.backend != "direct":
            raise ValueError(f"a person at the keyboard operates in this process: operator='keyboard' needs backend='direct', got {self.backend!r}")
        if self.frames_per_batch is not None and (self.frames_per_batch < 1 or self.frames_per_batch % self.workers):
            raise ValueError(f"frames_per_batch must be a positive multiple of workers={self.workers} or None, got {self.frames_per_batch}")
        gate = self.steer_gate()
        if gate not in (None, "always") and self.backend != "direct":  # the gate is refit from this process's corrections, not synced as weights
            how = f"steer_gate='auto' picks {gate!r} for the generalist base {self.base.tasks!r}; " if self.algo.get("steer_gate", "auto") == "auto" else ""
            raise ValueError(
                f"{how}steer_gate={gate!r} is refit in this process and worker processes would steer with a closed gate: it needs backend='direct', got {self.backend!r}"
                + (" (or --algo.steer_gate always: ungated)" if how else "")
            )
        if self.operator not in OPERATORS:
            raise ValueError(OPERATORS.unknown(self.operator))
        if self.operator == "console" and self.backend != "direct":
            raise ValueError(f"a person at the browser console operates in this process: operator='console' needs backend='direct', got {self.backend!r}")
        if self.logger and self.logger not in _LOGGER_PACKAGES:
            raise ValueError(f"logger must be one of {sorted(_LOGGER_PACKAGES)} or '', got {self.logger!r}")
        if self.gate not in GATES:
            raise ValueError(GATES.unknown(self.gate))
        if self.operator in ("env", "env_scripted") and self.operator_model:
            raise ValueError(f"operator={self.operator!r} is the env's own person: operator_model {cut(self.operator_model)} models a policy-side operator; set operator_model={{}}")
        check_operator_model(self.operator_model, self.takeover_steps)
        if self.base.tasks:
            self.base_conditioning()  # the adapted task must be one of the generalist's

    def algo_config(self) -> Any:
        """The algorithm's config dataclass: its defaults, ``algo``, and the budget fields it has; a
        ``steer_gate`` of ``"auto"`` resolved for this base (:meth:`steer_gate`)."""
        own = settings_of(self.algorithm)
        budget = {name: getattr(self, name) for name in BUDGET if name in own}
        gate = self.steer_gate()
        return make_config(self.algorithm, **{**self.algo, **budget, **({} if gate is None else {"steer_gate": gate})})

    def steer_gate(self) -> str | None:
        """Where the algorithm's noise policy steers (``None``: it has no ``steer_gate`` setting).

        ``"auto"``, the default, is resolved here, the one place that knows the base: the density gate
        for a task-conditioned generalist (``base.tasks``), ungated (``"always"``) for any other base
        (:func:`~fdtorchrl.algorithms.flowdagger.steer_gate_for`). A session records the resolved name in
        its ``config.json``, so a run reloads with the gate it was trained with.
        """
        if "steer_gate" not in settings_of(self.algorithm):
            return None
        return steer_gate_for(self.algo.get("steer_gate", "auto"), conditioned=bool(self.base.tasks))

    def resolved(self) -> ExperimentConfig:
        """This config with the settings a session records resolved: ``algo``'s ``steer_gate`` (:meth:`steer_gate`)."""
        gate = self.steer_gate()
        if gate is None or self.algo.get("steer_gate") == gate:
            return self
        return dataclasses.replace(self, algo={**self.algo, "steer_gate": gate})

    def base_conditioning(self) -> torch.Tensor | None:
        """What the env appends to the observation for the base: ``task``'s one-hot for a generalist base, else ``None``."""
        return self.base.task_set.one_hot(self.task) if self.base.tasks else None

    def base_config(self) -> PretrainConfig:
        """What the base is pretrained (or found in the cache) with: ``base`` on ``task``, seeded by ``base_seed`` or ``seed``."""
        seed = self.seed if self.base_seed is None else self.base_seed
        return dataclasses.replace(self.base, task=self.task, seed=seed)


def load_config_json(path: str | Path) -> dict[str, Any]:
    """Read a session's ``config.json`` and check it against :class:`ExperimentConfig`.

    Every field must be present, none may be extra, and each value must have its field's JSON type
    (nested :class:`~fdtorchrl.pretrain.PretrainConfig` included); the ``algo`` overrides must be
    fields of the registered algorithm's config dataclass, of their types. The dict is returned
    as read: building the config (and its ``__post_init__`` checks) is the caller's.

    Args:
        path: the ``config.json`` file.

    Raises:
        RunDirError: one line naming the file and the first thing wrong (undecodable bytes,
            truncated JSON, a missing, extra or mistyped key).

    Examples:
        >>> import dataclasses, json, tempfile
        >>> from pathlib import Path
        >>> p = Path(tempfile.mkdtemp()) / "config.json"
        >>> _ = p.write_text(json.dumps(dataclasses.asdict(ExperimentConfig())))
        >>> load_config_json(p)["task"]
        'assembly-v3'
    """
    d = read_json(path)
    if isinstance(d, dict):
        d = {**_ADDED, **d}  # a file from before these fields existed
    problem = dataclass_problem(ExperimentConfig, d, "")
    entry = None if problem else ALGORITHMS.get(d["algorithm"])  # an algorithm registered elsewhere is left to its builder
    if entry is not None:
        problem = dataclass_problem(entry.config_cls, d["algo"], "algo.", partial=True)
    if not problem and entry is not None and "steer_gate" in {f.name for f in dataclasses.fields(entry.config_cls)} and "steer_gate" not in d["algo"]:
        d = {**d, "algo": {**d["algo"], "steer_gate": "always"}}  # written before sessions recorded it, when the default was ungated
    if problem:
        raise RunDirError(path, problem)
    missing = [p for p in d["plugins"] if p not in load_plugins()]
    if missing:  # named, never imported: a run directory runs no code of its own accord
        raise RunDirError(path, f"names plugin(s) {cut(missing, 200)} that are not loaded: pass --plugin {cut(missing[0])} (or install the package that provides it)")
    return d


#: fields added to ``config.json`` after the first sessions were saved, with the value an older file means.
_ADDED = {"plugins": [], "updates_per_episode": 100, "batch_size": 256, "update_every": 1, "operator_model": {}}


#: the learning budget every training algorithm shares: fields of :class:`ExperimentConfig` and of the algorithms' configs.
BUDGET = ("updates_per_episode", "batch_size")


def _algo_settings(cfg: ExperimentConfig) -> dict[str, Any]:
    """``cfg.algo`` as the dict of ``cfg.algorithm``'s own settings; its budget fields moved to ``cfg``'s (see ``ExperimentConfig.algo``)."""
    cls = ALGORITHMS[cfg.algorithm].config_cls  # an unknown algorithm: one line naming the closest
    algo = cfg.algo
    if dataclasses.is_dataclass(algo) and not isinstance(algo, type):
        if type(algo) is not cls:
            raise ValueError(f"ExperimentConfig.algo is a {type(algo).__name__}, but algorithm {cfg.algorithm!r} takes a {cls.__name__}")
        algo = {f.name: getattr(algo, f.name) for f in dataclasses.fields(algo)}
    if not isinstance(algo, dict):
        raise ValueError(f"ExperimentConfig.algo must be a dict of the algorithm's settings or its {cls.__name__}, got {cut(algo)}")
    algo, defaults = dict(algo), {f.name: f.default for f in dataclasses.fields(ExperimentConfig)}
    for name in BUDGET:
        if name in algo:
            value, ours = algo.pop(name), getattr(cfg, name)
            if ours != defaults[name] and ours != value:
                raise ValueError(f"{name} is given twice, {ours} and algo.{name}={cut(value)}: give it once, as ExperimentConfig.{name} (--{name})")
            setattr(cfg, name, value)
    own = settings_of(cfg.algorithm)
    for name in algo:
        if name not in own:
            owners = owners_of(name)
            whose = f"a setting of {', '.join(owners)}" if owners else "no algorithm's setting"
            raise ValueError(f"algo.{str(name)[:80]} is {whose}, not of {cfg.algorithm} (its settings: {sorted(own - set(BUDGET))})")
    return algo


def _base_for(base: Any, task: str) -> PretrainConfig:
    """``ExperimentConfig.base`` (a :class:`PretrainConfig` or a dict of its settings) as a
    :class:`PretrainConfig` of ``task``; see ``ExperimentConfig``'s ``base``."""
    if isinstance(base, dict):
        names = [f.name for f in dataclasses.fields(PretrainConfig)]
        unknown = [k for k in base if k not in names]
        if unknown:
            raise ValueError(f"ExperimentConfig.base has no setting {cut(unknown[0])}; {closest(unknown[0], names, listed_by='PretrainConfig')}")
        base = PretrainConfig(**base)
    if not isinstance(base, PretrainConfig):
        raise ValueError(f"ExperimentConfig.base must be a PretrainConfig or a dict of its settings, got {cut(base)}")
    return base if base.task == task else dataclasses.replace(base, task=task)  # task wins: the base is pretrained on the task it adapts


def lift_config(**fields) -> ExperimentConfig:
    """The main job's settings for robosuite's Lift with a DDIM base (``fields`` override them).

    80-step episodes (the scripted expert lifts in ~40); a DDIM base (epsilon-prediction,
    eta = 0) from 60 demos at action noise 0.4. Demo diversity matters more than the success
    rate it buys: from 20 demos the base memorises its noisy chunks, 62-79% of the expert's
    clean chunks are reachable only from atypical noise (median ``||w*||^2 / d`` 15-90) and
    FlowDAgger lost SR; from 60 the clean chunk sits at typical noise (median 0.25, 98% kept)
    while the base, as noisy as its demos, still fails often (benchmarks/README.md, "Lift DDIM").
    The expert takes over at an action gap of 1.0 (a gripper command of the wrong sign alone
    is a gap of 2). At 1.5 it corrected fewer episodes and steps, and on the states it reached
    by itself the noise policy learnt from them stayed farther from the expert: on tuning
    seeds FlowDAgger gained +0.00-0.03 after 50 episodes at 1.5 and +0.23-0.30 at 1.0
    (benchmarks/README.md, "Lift DDIM"). 15 evaluation rollouts, as in the paper's Lift figure.
    """
    horizon = fields.pop("max_episode_steps", 80)
    base = fields.pop("base", PretrainConfig(task="Lift", family="ddim", num_demos=60, action_noise=0.4, max_episode_steps=horizon))
    settings = dict(task="Lift", max_episode_steps=horizon, base=base, disagreement_threshold=1.0, eval_episodes=15, eval_every=5)
    return ExperimentConfig(**{**settings, **fields})


def task_env(cfg: ExperimentConfig, task: str | None = None) -> TaskEnv:
    """The env factory of ``task`` (default ``cfg.task``), conditioned as ``cfg``'s base expects
    (a generalist base: the task's one-hot appended to ``"observation"``), with the cameras of a
    pixel base (``--base.cameras corner``: images plus proprioception, :mod:`fdtorchrl.envs.cameras`)."""
    cfg = cfg if task is None else dataclasses.replace(cfg, task=task, base=dataclasses.replace(cfg.base, task=task))
    cameras = tuple(c.strip() for c in cfg.base.cameras.split(",")) if cfg.base.cameras else ()  # a pixel base: the env renders its cameras
    return TaskEnv(cfg.task, max_episode_steps=cfg.max_episode_steps, conditioning=cfg.base_conditioning(), cameras=cameras, image_size=cfg.base.image_size)


# --- assembly: (settings | a user's objects) -> the session's parts --------------------------
def check_parts(cfg: ExperimentConfig, *, env_fn=None, operator: Operator | None = None) -> None:
    """Refuse, in one line each and before any env is built or file written, what the parts named by
    ``cfg`` cannot be: an algorithm setting, a process backend under an unguarded script, a task
    that is none of the registered envs (without ``env_fn``), a task without a scripted expert for
    the ``"scripted"`` operator, a missing or damaged replay recording."""
    cfg.algo_config()
    script = unguarded_main() if cfg.backend == "process" else None
    if script is not None:  # each worker would start this session again, and never come up
        raise ValueError(f"backend='process' spawns workers that re-run {script}; {GUARD_HINT}")
    if env_fn is None and cfg.task not in task_names():
        how = "env_fn= (your TorchRL env)" + ("" if operator is not None else " and operator= (your Operator)")
        raise ValueError(
            f"task {cut(cfg.task)} is none of fdtorchrl's: for your own env, pass {how} to Session.create; "
            "or register it (fdtorchrl.envs.ENVS); " + closest(cfg.task, task_names(), listed_by="fdtorchrl.envs.task_names()")
        )
    if operator is None and cfg.operator in ("scripted", "env_scripted") and env_fn is None:
        scripted_expert(cfg.task)  # a task without a scripted expert is refused before any work
    if operator is None and cfg.operator == "replay" and (cfg.replay_from is None or not Path(cfg.replay_from).exists()):
        raise FileNotFoundError(f"operator='replay' plays back replay_from, a session directory or exported corrections; got {cfg.replay_from!r}")
    if operator is None and cfg.operator == "replay":
        load_corrections(cfg.replay_from)  # a damaged or planted recording is refused before the run directory is made


def make_base(cfg: ExperimentConfig, base: GenerativePolicy | None = None) -> tuple[GenerativePolicy, dict[str, Any]]:
    """``(frozen base, where it came from)``: ``base`` itself, else the one at ``cfg.base_path`` (a relative
    path names a file of the run directory when it has one, e.g. its own ``base.pt``), else pretrained
    or read from the cache. The second item is ``{"origin": "given" | "cached" | "pretrained", "s": seconds pretraining}``."""
    if base is not None or cfg.base_path is not None:
        origin = "given"
    else:
        origin = "cached" if cache_path(cfg.base_config(), cfg.cache_dir).is_file() else "pretrained"
    start = time.perf_counter()
    if base is None and cfg.base_path is not None:
        path = Path(cfg.base_path)
        if not path.is_absolute() and cfg.run_dir is not None and (Path(cfg.run_dir) / path).is_file():
            path = Path(cfg.run_dir) / path  # the run directory's own copy
        base = load_policy(path)
    elif base is None:
        base = load_or_pretrain(cfg.base_config(), cache_dir=cfg.cache_dir, progress=cfg.progress, threads=cfg.torch_threads)
    return base.freeze(), {"origin": origin, "s": time.perf_counter() - start if origin == "pretrained" else 0.0}


def make_logger(cfg: ExperimentConfig, run_dir: Path):
    """TorchRL's logger named by ``cfg.logger`` (``None`` for ``""``); a missing package is named."""
    if not cfg.logger:
        return None
    from torchrl.record.loggers import get_logger

    try:
        return get_logger(cfg.logger, logger_name=str(run_dir / "logs"), experiment_name=f"{cfg.task}-{cfg.algorithm}-s{cfg.seed}")
    except ImportError as err:
        pkg = _LOGGER_PACKAGES[cfg.logger]
        raise ImportError(f"logger {cfg.logger!r} needs the {pkg!r} package (pip install {pkg}), or pick --logger csv") from err


#: gates by name (``ExperimentConfig.gate``): ``@GATES.register(name)`` on ``factory(cfg, generator) -> Gate``.
GATES: Registry = Registry("gate", name="GATES")
#: operators by name (``ExperimentConfig.operator``): ``@OPERATORS.register(name)`` on ``factory(cfg) -> Operator``.
#: An operator that is also a :class:`Gate` decides itself when to take over and hand back; any
#: other takes over where ``cfg.gate`` fires, for ``cfg.takeover_steps``. The env's action bounds
#: reach the operator through :meth:`Operator.set_bounds <fdtorchrl.operators.base.Operator.set_bounds>`
#: (:func:`make_behaviour`), so a factory needs only the config.
OPERATORS: Registry = Registry("operator", name="OPERATORS")


@GATES.register("disagreement")
def disagreement_gate(cfg: ExperimentConfig, generator: torch.Generator) -> Gate:
    """Takes over where the operator's action is farther than ``cfg.disagreement_threshold`` from the policy's."""
    return DisagreementGate(threshold=cfg.disagreement_threshold)


@GATES.register("random")
def random_gate(cfg: ExperimentConfig, generator: torch.Generator) -> Gate:
    """Takes over once per episode at a step drawn in ``cfg.random_takeover``."""
    return RandomStepGate(low=cfg.random_takeover[0], high=cfg.random_takeover[1], generator=generator)


@GATES.register("both")
def both_gates(cfg: ExperimentConfig, generator: torch.Generator) -> Gate:
    """Either of ``"disagreement"`` and ``"random"``."""
    return AnyGate(disagreement_gate(cfg, generator), random_gate(cfg, generator))


def make_gate(cfg: ExperimentConfig, generator: torch.Generator | None = None) -> Gate:
    """The gate ``cfg.gate`` names (its draws from ``generator``, default seeded by ``cfg.seed + 1``)."""
    gen = torch.Generator().manual_seed(cfg.seed + 1) if generator is None else generator
    return GATES[cfg.gate](cfg, gen)


@OPERATORS.register("scripted")
def scripted_operator(cfg: ExperimentConfig) -> Operator:
    """The task's scripted expert."""
    return scripted_expert(cfg.task)


@OPERATORS.register("replay")
def replay_operator(cfg: ExperimentConfig) -> Operator:
    """The corrections recorded in ``cfg.replay_from`` (a session directory or an exported dataset),
    taking over and handing back where they did."""
    from fdtorchrl.operators.replay import ReplayOperator

    if cfg.replay_from is None:
        raise ValueError("operator='replay' needs replay_from: a session directory or exported corrections")
    return ReplayOperator.from_path(cfg.replay_from)


@OPERATORS.register("keyboard")
def keyboard_operator(cfg: ExperimentConfig) -> Operator:
    """A person at the keyboard (:class:`~fdtorchrl.operators.teleop.KeyboardDevice`, mapped onto the env's
    action and its bounds; ``t`` takes over and hands back, a deadman rule hands back after a second without input)."""
    from fdtorchrl.operators.teleop import KeyboardDevice, TeleopOperator

    return TeleopOperator(KeyboardDevice().start())


@OPERATORS.register("env")
def env_operator(cfg: ExperimentConfig) -> Operator:
    """The env itself: it reports per step ``info["is_intervention"]`` and ``info["teleop_action"]`` (gym-hil's
    keyboard and gamepad wrappers, a user's teleop), read as :mod:`fdtorchrl.operators.env_reported` says; its
    gate is the env's (``cfg.gate`` and ``cfg.takeover_steps`` are not used)."""
    return EnvOperator()


@OPERATORS.register("env_scripted")
def env_scripted_operator(cfg: ExperimentConfig) -> Operator:
    """A scripted person inside the training env: the task's scripted expert under ``cfg.gate`` for
    ``cfg.takeover_steps``, reporting through the env's keys (:class:`~fdtorchrl.operators.env_reported.ScriptedTakeover`);
    the evaluation episodes run without it. Its gate draws from a generator of its own, seeded by ``cfg.seed + 1``."""
    return EnvOperator.scripted(scripted_expert(cfg.task), make_gate(cfg), takeover_steps=cfg.takeover_steps)


@OPERATORS.register("console")
def console_operator(cfg: ExperimentConfig) -> Operator:
    """A person at the browser console: built by ``recipes/console.py``, never from the config alone."""
    raise ValueError("operator='console' is a person at the browser console: start or resume it with recipes/console.py (recipes/session.py resume does so for a console session), or pass operator=")


def make_operator(cfg: ExperimentConfig, generator: torch.Generator | None = None) -> tuple[Operator, Gate, int | None]:
    """``(operator, gate, takeover_steps)`` as ``cfg.operator`` names them (:data:`OPERATORS`): an
    operator that is also a :class:`Gate` gates itself, any other is gated by ``cfg.gate``."""
    return gated(cfg, OPERATORS[cfg.operator](cfg), generator)


def gated(cfg: ExperimentConfig, operator: Operator, generator: torch.Generator | None = None) -> tuple[Operator, Gate, int | None]:
    """``(operator, gate, takeover_steps)``: ``operator`` gating itself when it is a :class:`Gate`, else under ``cfg.gate``;
    with the imperfections ``cfg.operator_model`` names (:func:`fdtorchrl.operators.imperfect.apply_operator_model`, seeded
    by ``operator_model["seed"]``, default ``cfg.seed + 3``)."""
    parts = (operator, operator, None) if isinstance(operator, Gate) else (operator, make_gate(cfg, generator), cfg.takeover_steps)
    return apply_operator_model(cfg.operator_model, *parts, seed=cfg.seed + 3)


def make_behaviour(cfg: ExperimentConfig, adapter, executor: ChunkExecutor, rngs: dict[str, torch.Generator] | None = None, operator: Operator | None = None, bounds: ActionBounds | None = None):
    """What runs the adaptation episodes, as the adapter asks (see ``Adapter.collects``).

    ``rngs`` (``"gate"``, ``"demos"``) are the generators a resumed session restores.
    ``operator`` replaces the one ``cfg.operator`` names: a user's :class:`Operator`, under
    ``cfg.gate``, or one that is also a :class:`Gate` (a device deciding itself when to take over).
    ``bounds`` (the env's action bounds) go to the operator (:meth:`~fdtorchrl.operators.base.Operator.set_bounds`),
    to the intervention wrapper, which refuses an operator's action outside them, and to the demonstrations' clamp.
    """
    rngs = rngs or {}
    if adapter.collects == "intervention":
        operator = OPERATORS[cfg.operator](cfg) if operator is None else operator
        if isinstance(operator, EnvOperator):  # the env reports its interventions (and checks them against its action spec): no policy-side operator or gate
            return EnvInterventionPolicy(executor, operator)
        operator, gate, takeover_steps = gated(cfg, operator, rngs.get("gate"))
        if bounds is not None:
            operator.set_bounds(bounds)
        return InterventionPolicy(executor, operator, gate, takeover_steps=takeover_steps, bounds=bounds)
    if adapter.collects == "demonstration":  # demos collected like the base's own (same noise, same labels), by the imperfect operator where one is set
        gen = rngs.get("demos") or torch.Generator().manual_seed(cfg.seed + 2)
        demonstrator = action_model(cfg.operator_model, operator or scripted_expert(cfg.task), seed=cfg.seed + 3)
        return NoisyExpertPolicy(demonstrator, noise_std=cfg.base.action_noise, generator=gen, bounds=bounds)
    return executor


def plot_success(evals: list[dict], base_sr: float, path: Path, *, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([e["episode"] for e in evals], [e["success_rate"] for e in evals], marker="o", color="tab:green", label="adapted")
    ax.axhline(base_sr, ls="--", color="gray", label="frozen base")
    ax.set_xlabel("adaptation episodes")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


#: the summary's rows of session totals: label, the totals it shows (see ``Adapter.reports``).
_TOTAL_ROWS = (
    ("interventions (episodes / steps)", ("intervened_episodes", "intervened_steps")),
    ("inverted chunks kept / dropped", ("kept", "dropped")),
    ("kept off N(0, I)'s typical set", ("off_support",)),
    ("autonomous chunks stored", ("autonomous",)),
    ("chunks stored for regression", ("corrections",)),
    ("optimiser steps", ("updates",)),
)
_REPORTED_BEFORE = ("intervened_episodes", "intervened_steps", "kept", "dropped", "autonomous", "updates")  # every run's rows before "reported"
_ORIGINS = {"cached": "none (cached base)", "given": "none (base given)"}


def format_summary(m: dict[str, Any]) -> str:
    """The main job's summary of ``metrics.json``: the totals the algorithm reports (``m["reported"]``;
    for a run from before that was recorded, the rows every summary had then), pretraining and session times apart."""
    t, reported = m["totals"], set(m.get("reported", _REPORTED_BEFORE))
    totals = [(label, " / ".join(str(t[k]) for k in ks)) for label, ks in _TOTAL_ROWS if set(ks) <= reported]
    origin = m.get("base_origin")
    rows = [
        ("base SR", f"{m['base_sr']:.2f}"),
        ("adapted SR", f"{m['adapted_sr']:.2f}"),
        ("gain", f"{m['gain']:+.2f}"),
        *([("untrained actor SR / gain over it", f"{m['start_sr']:.2f} / {m['gain_over_start']:+.2f}")] if "start_sr" in m else []),
        *totals,
        ("pretraining", f"{m['pretrain_s']:.0f} s" if origin == "pretrained" else _ORIGINS.get(origin, "not recorded")),
        ("session time", f"{m['wall_time_s']:.0f} s"),
        ("run directory", m["run_dir"]),
    ]
    rows += off_support_note(t) + eval_intervention_note(m.get("evaluations", []))
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def eval_intervention_note(evaluations: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """A ``("note", ...)`` row when the evaluation env reported a person in control in some evaluation episode, else none."""
    counted = [e for e in evaluations if "intervened_episodes" in e]
    taken = sum(e["intervened_episodes"] for e in counted)
    if not taken:
        return []
    episodes = sum(len(e["successes"]) for e in counted)
    return [
        (
            "note",
            f"the env reported a person in control in {taken} of {episodes} evaluation episodes (base {evaluations[0].get('intervened_episodes', 0)}, "
            f"last {evaluations[-1].get('intervened_episodes', 0)}): those success rates are not the policy's alone; "
            "Session.create(..., eval_env_fn=...) evaluates on an env without the person.",
        )
    ]


def off_support_note(totals: dict[str, Any]) -> list[tuple[str, str]]:
    """A ``("note", ...)`` row when most kept corrections invert to noise outside N(0, I)'s typical set, else none."""
    kept, off = totals.get("kept", 0), totals.get("off_support", 0)
    if not kept or off <= kept / 2:
        return []
    return [
        (
            "note",
            f"{off} of {kept} corrections invert to noise outside N(0, I)'s typical set (||w*||^2/d > {TYPICAL_SQ_NORM:g}): the base makes those "
            "actions at those states only from noise it never saw, and steering toward them leaves its support. If fresh demos of its own "
            "expert invert there too, the base memorised too few demos: pretrain it from more (docs/concepts.md). Else an operator who acts "
            f"like the base's demonstrations helps; --algo.project_noise_sq_norm {TYPICAL_SQ_NORM:g} keeps the targets typical; sft changes the base itself.",
        )
    ]
