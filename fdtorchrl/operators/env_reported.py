"""Interventions the env reports: an env whose step says whether a person drove it, and with what action.

Some envs carry their operator inside: gym-hil's keyboard and gamepad wrappers (and LeRobot's
HIL-SERL envs built on them) replace the policy's action with the person's while the person
holds the device's intervention button, and report per step ``info["is_intervention"]`` (a bool) and
``info["teleop_action"]`` (the action executed; LeRobot's processors call it ``action_intervention``).
:class:`EnvOperator` makes any such env the session's operator: ``ExperimentConfig(operator="env")``,
``--operator env`` on the command line, or ``Session.create(cfg, env_fn=..., operator=EnvOperator())``.
The gate is then the env's: no policy-side gate runs. Both key names are settings
(defaults: gym-hil's, :data:`FLAG_KEY` and :data:`ACTION_KEY`).

The parts, all TorchRL's own mechanisms:

* :class:`InterventionInfoReader`, a TorchRL info-dict reader: ``GymWrapper(env).set_info_dict_reader(
  InterventionInfoReader(action_dim))`` (or :func:`read_interventions`) writes the two info entries into each
  step's ``"next"`` (no flag: ``False``; the action is read only where the flag is set).
  A TorchRL env of a user's may instead write them into ``"next"`` itself.
* :class:`InterventionReport`, a :class:`~torchrl.envs.Transform`, appended to the training env: each
  step it checks the report (below). Used as the collector's ``postproc``, its :meth:`~InterventionReport.forward`
  maps every collected step onto the library's keys (see "The mapping").
* :class:`EnvInterventionPolicy`, the deployed policy during adaptation: the chunk executor, replanning
  from the current state at the first step after any step the person drove (as
  :class:`~fdtorchrl.operators.intervention.InterventionPolicy` does at a hand-back).
* :class:`ScriptedTakeover`, a :class:`~torchrl.envs.Transform`: a scripted "human" that drives the same two
  keys, for benchmarks and tests. Before each step it asks a scripted expert (any
  :class:`~fdtorchrl.operators.base.Operator`) for its action, lets a :class:`~fdtorchrl.operators.base.Gate`
  decide (the library's gates: :class:`~fdtorchrl.operators.gating.RandomStepGate`,
  :class:`~fdtorchrl.operators.gating.DisagreementGate`, ...; the action the env received is the proposal),
  replaces the action with the expert's on takeover for ``takeover_steps`` steps, and reports both keys.
  ``ExperimentConfig(operator="env_scripted")`` adds it (the task's scripted expert under ``cfg.gate``) to
  the training env only: the evaluation episodes run without it.

The mapping, per step ``t`` (the env's report of step ``t`` is in ``("next", flag)``, ``("next", action)``):

* ``"intervened"`` = the flag;
* ``"proposed_action"`` = what the policy asked for (the ``"action"`` it wrote);
* ``"action"`` = what the env executed: the reported action where the flag is set, else the proposal;
* ``"expert_action"`` = the same executed action (the env reports the person's action only where they drove).

Everything downstream is the library's, unchanged: :func:`~fdtorchrl.data.chunks.correction_chunks`
cuts the operator's steps into correction chunks, inversion, the buffers, the raw corrections under
``buffers/`` (so :meth:`~fdtorchrl.session.Session.reinvert` re-inverts them later), export and the totals.
So the chunk rules are those of a policy-side takeover (``docs/how-to/env-interventions.md`` has the
worked cases). A correction chunk is ``H`` (the base's horizon) consecutive operator steps of one episode,
starting on an operator step: the first starts on the takeover's first step, and each next one is the first
full window at least ``chunk_stride`` steps (FlowDAgger's setting, default 1: every window) after the last.
A takeover of ``L >= H`` steps gives ``1 + (L - H) // chunk_stride`` chunks (with the default, ``L - H + 1``,
overlapping, every operator step in one); its last ``(L - H) % chunk_stride`` steps are in none. (A takeover
that follows the episode's previous one by fewer than ``chunk_stride`` steps from that one's last chunk start
starts its first chunk that many steps later: the stride counts within the episode.) The chunks
follow the takeover, not the policy's chunk boundaries: a takeover that starts or ends inside one of the
policy's executed chunks keeps all its windows, the policy's chunk it cut short is no autonomous chunk (it
was not played out), and the policy starts a new chunk at the hand-back. A takeover shorter than ``H`` gives
no correction chunk (inversion needs a whole chunk: the noise of ``H`` actions); its steps count in the
session's ``intervened_steps``. Autonomous and operator steps may alternate in an episode any number of
times; no correction chunk spans a policy step, and no autonomous chunk an operator step.

Bad reports, each a one-line ``ValueError`` raised in the env step, so the episode in progress reaches
no buffer and nothing of it is written (a session's last checkpoint stands): a flag set without an action,
a flag that is not a bool, an action of the wrong size, a NaN or inf, an action outside the env's
``action_spec`` where it is :class:`~torchrl.data.Bounded`.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase, Transform
from torchrl.envs.gym_like import BaseInfoDictReader

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.limits import cut
from fdtorchrl.operators.base import Gate, Operator
from fdtorchrl.operators.intervention import check_operator_actions, control_step, operator_view
from fdtorchrl.policies.steered import ChunkExecutor
from fdtorchrl.randomness import generators

#: gym-hil's info key of the per-step intervention flag
FLAG_KEY = "is_intervention"
#: gym-hil's info key of the action executed at the step (the person's where the flag is set)
ACTION_KEY = "teleop_action"


def _flag_spec(batch: tuple[int, ...] = ()) -> Categorical:
    return Categorical(2, shape=torch.Size((*batch, 1)), dtype=torch.bool)


class InterventionInfoReader(BaseInfoDictReader):
    """A TorchRL info-dict reader of an env's intervention report (``GymWrapper.set_info_dict_reader``).

    Writes ``flag_key`` (bool ``[1]``; ``False`` where the info has no such entry, e.g. at a reset) and
    ``action_key`` (float32 ``[action_dim]``; read only where the flag is set, zeros elsewhere) into the
    step's tensordict. A flag that is not a bool, a set flag without an action and an action of another
    size raise a one-line ``ValueError``; :class:`InterventionReport` checks the action's values.

    Args:
        action_dim: the env's action size.

    Keyword Args:
        flag_key, action_key: the info entries (defaults: gym-hil's).
    """

    def __init__(self, action_dim: int, *, flag_key: str = FLAG_KEY, action_key: str = ACTION_KEY):
        self.action_dim, self.flag_key, self.action_key = int(action_dim), flag_key, action_key

    @property
    def info_spec(self) -> Any:  # a Composite, as TorchRL's own readers return
        return Composite({self.flag_key: _flag_spec(), self.action_key: Unbounded(shape=torch.Size((self.action_dim,)))}, shape=torch.Size(()))

    def __call__(self, info_dict, tensordict: TensorDictBase) -> TensorDictBase:
        flag = info_dict.get(self.flag_key, False)
        if isinstance(flag, np.ndarray) and flag.size == 1 and flag.dtype == np.bool_:
            flag = flag.reshape(())
        if not isinstance(flag, (bool, np.bool_)) and not (isinstance(flag, np.ndarray) and flag.shape == () and flag.dtype == np.bool_):
            raise ValueError(f"info[{self.flag_key!r}] is {cut(flag)}, expected a bool")
        action = np.zeros(self.action_dim, dtype=np.float32)
        if bool(flag):
            given = info_dict.get(self.action_key, None)
            if given is None:
                raise ValueError(f"info[{self.flag_key!r}] is True but info has no {self.action_key!r}: an env that reports an intervention reports the action it executed")
            try:
                action = np.asarray(given, dtype=np.float32).reshape(-1)
            except (TypeError, ValueError) as err:
                raise ValueError(f"info[{self.action_key!r}] is {cut(given)}, expected {self.action_dim} numbers ({err})") from None
            if action.shape != (self.action_dim,):
                raise ValueError(f"info[{self.action_key!r}] has {action.size} values, expected {self.action_dim} (the env's action size)")
        tensordict.set(self.flag_key, torch.tensor([bool(flag)]))
        tensordict.set(self.action_key, torch.from_numpy(action.copy()))
        return tensordict

    def reset(self) -> None:
        """Nothing to forget (TorchRL calls this on a reader after probing its specs)."""


def read_interventions(env, *, flag_key: str = FLAG_KEY, action_key: str = ACTION_KEY):
    """``env`` (a TorchRL ``GymWrapper`` / ``GymEnv``) reading its intervention report, with an
    :class:`InterventionInfoReader` of its action size; returns ``env``."""
    action_dim = env.full_action_spec[keys.ACTION].shape[-1]
    return env.set_info_dict_reader(InterventionInfoReader(action_dim, flag_key=flag_key, action_key=action_key))


class InterventionReport(Transform):
    """Checks an env's per-step intervention report and maps collected steps onto the library's keys.

    In an env (appended to it), every step checks ``("next", flag_key)`` and, where it is set,
    ``("next", action_key)``: a bool flag of the env's batch, an action of the env's action size,
    finite, and inside the env's action spec where that is :class:`~torchrl.data.Bounded`; each
    failure a one-line ``ValueError`` naming the key, the env and the value. A reset without a report
    gets ``False`` and zeros. On a collected ``[B, T]`` rollout (the collector's ``postproc``, or
    called directly), :meth:`forward` writes ``"intervened"``, ``"proposed_action"``,
    ``"expert_action"`` and the executed ``"action"`` (the mapping of :mod:`fdtorchrl.operators.env_reported`);
    applied twice, it changes nothing more.

    Keyword Args:
        flag_key, action_key: the keys of the report in ``"next"`` (defaults: gym-hil's).
    """

    def __init__(self, *, flag_key: str = FLAG_KEY, action_key: str = ACTION_KEY):
        super().__init__(in_keys=[], out_keys=[])
        self.flag_key, self.action_key = flag_key, action_key

    def _action_spec(self):
        return None if self.parent is None else self.parent.full_action_spec[keys.ACTION]

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = tensordict_reset.batch_size
        if tensordict_reset.get(self.flag_key, None) is None:
            tensordict_reset.set(self.flag_key, torch.zeros(*shape, 1, dtype=torch.bool))
        if tensordict_reset.get(self.action_key, None) is None and (spec := self._action_spec()) is not None:
            tensordict_reset.set(self.action_key, torch.zeros(spec.shape, dtype=torch.float32))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        check_report(next_tensordict, self._action_spec(), flag_key=self.flag_key, action_key=self.action_key)
        return next_tensordict

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        """Declares the report where the env's specs do not (TorchRL carries only declared keys from step to step)."""
        action = self._action_spec()
        if isinstance(observation_spec, Composite) and action is not None:
            declared = set(observation_spec.keys(True, True))
            if self.flag_key not in declared:
                observation_spec[self.flag_key] = _flag_spec(tuple(observation_spec.shape))
            if self.action_key not in declared:
                observation_spec[self.action_key] = Unbounded(shape=action.shape, dtype=torch.float32, device=action.device)
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        nxt = tensordict.get(keys.NEXT)
        flag = nxt.get(self.flag_key).bool().reshape(*tensordict.batch_size, 1)
        proposed = tensordict.get(keys.PROPOSED_ACTION, None)
        proposed = tensordict.get(keys.ACTION) if proposed is None else proposed
        executed = torch.where(flag, nxt.get(self.action_key).to(proposed.dtype), proposed)
        tensordict.set(keys.PROPOSED_ACTION, proposed)
        tensordict.set(keys.ACTION, executed)
        tensordict.set(keys.EXPERT_ACTION, executed)
        tensordict.set(keys.INTERVENED, flag)
        return tensordict


def check_report(next_td: TensorDictBase, action_spec=None, *, flag_key: str = FLAG_KEY, action_key: str = ACTION_KEY) -> None:
    """Raise a one-line ``ValueError`` unless ``next_td`` holds a well-formed intervention report (see :class:`InterventionReport`)."""
    flag = next_td.get(flag_key, None)
    if flag is None:
        raise ValueError(f"the env reported no {flag_key!r} at this step (keys: {sorted(map(str, next_td.keys()))[:8]}): an env that is the operator reports it at every step")
    n = next_td.batch_size.numel()
    if not isinstance(flag, torch.Tensor) or flag.dtype != torch.bool or flag.numel() != n:
        found = f"{flag.dtype} of shape {list(flag.shape)}" if isinstance(flag, torch.Tensor) else type(flag).__name__
        raise ValueError(f"the env's {flag_key!r} is {found}, expected one bool per env ({n})")
    on = flag.reshape(n)
    if not on.any():
        return
    action = next_td.get(action_key, None)
    if action is None:
        raise ValueError(f"the env reported {flag_key!r} True but no {action_key!r}: an env that reports an intervention reports the action it executed")
    dim = action_spec.shape[-1] if action_spec is not None else action.shape[-1]
    if not isinstance(action, torch.Tensor) or not action.is_floating_point() or action.numel() != n * dim:
        found = f"{action.dtype} of shape {list(action.shape)}" if isinstance(action, torch.Tensor) else type(action).__name__
        raise ValueError(f"the env's {action_key!r} is {found}, expected float actions of {dim} values per env")
    act = action.reshape(n, dim)
    bad, what = outside_spec(act, action_spec)
    bad &= on
    if bad.any():
        b = int(bad.nonzero()[0, 0])
        raise ValueError(f"the env's {action_key!r} for env {b} is {act[b].tolist()}, expected {what}")


def outside_spec(actions: torch.Tensor, action_spec=None) -> tuple[torch.Tensor, str]:
    """``(bad [B], what is expected)`` for actions ``[B, A]``: not finite, or outside ``action_spec`` where it is
    :class:`~torchrl.data.Bounded` (any other spec, or ``None``: finiteness only)."""
    bad = ~torch.isfinite(actions).all(-1)
    if not isinstance(action_spec, Bounded):
        return bad, "finite"
    dim = actions.shape[-1]
    low, high = action_spec.low.reshape(-1, dim)[0].to(actions), action_spec.high.reshape(-1, dim)[0].to(actions)
    return bad | ((actions < low) | (actions > high)).any(-1), f"finite and within the env's action spec [{low.min().item():g}, {high.max().item():g}]"


class ScriptedTakeover(Transform):
    """A scripted "human" inside the env: takes over with a scripted expert where a gate says so, and reports it.

    Before each step, ``expert`` acts on the observation (the simulator's ``"privileged_state"`` where the
    env has one) and ``gate`` decides, as under :class:`~fdtorchrl.operators.intervention.InterventionPolicy`
    (the same control rule, :func:`~fdtorchrl.operators.intervention.control_step`: with the same expert,
    gate draws and ``takeover_steps`` it takes over and hands back at the same steps); the action the env
    received is the gate's ``"proposed_action"``. On a takeover the expert's action replaces it. After the
    step, ``("next", flag_key)`` says whether it did and ``("next", action_key)`` is the action executed,
    as gym-hil's wrappers report. Its control state is per env, kept here; an episode's first step
    (``"step_count"`` 0) resets it, and the expert's and the gate's.

    Args:
        expert: who acts on a takeover.
        gate: when to take over (and, through its ``release``, to hand back).

    Keyword Args:
        takeover_steps: steps the expert keeps control (``None``: until the gate's release or the episode's end).
        flag_key, action_key: the report's keys (defaults: gym-hil's).
        action_bound: the expert's actions must lie in ``[-action_bound, action_bound]`` (``None``: inside the env's
            action spec where it is :class:`~torchrl.data.Bounded`, as gym-hil's gripper range may differ from the arm's).

    Examples:
        >>> from torchrl.envs import StepCounter, TransformedEnv
        >>> from fdtorchrl.operators.gating import RandomStepGate
        >>> env = TransformedEnv(my_env, StepCounter())  # doctest: +SKIP
        >>> env.append_transform(ScriptedTakeover(my_expert, RandomStepGate(low=5, high=10), takeover_steps=8))  # doctest: +SKIP
    """

    def __init__(self, expert: Operator, gate: Gate, *, takeover_steps: int | None, flag_key: str = FLAG_KEY, action_key: str = ACTION_KEY, action_bound: float | None = None):
        super().__init__(in_keys=[], out_keys=[])
        if takeover_steps is not None and takeover_steps < 1:
            raise ValueError(f"takeover_steps must be >= 1 or None, got {takeover_steps}")
        self.expert, self.gate, self.takeover_steps = expert, gate, takeover_steps
        self.flag_key, self.action_key, self.action_bound = flag_key, action_key, action_bound
        self._left: torch.Tensor | None = None  # per env: steps the expert still holds control
        self._at: torch.Tensor | None = None  # per env: a RandomStepGate's drawn step
        self._taken: torch.Tensor | None = None  # per env: whether the expert drove the step in progress
        self._gate_bounded = False  # the gate has had the env's action bounds (Gate.set_bounds)

    def generators(self) -> list[torch.Generator]:
        """The gate's generators, then the expert's (:mod:`fdtorchrl.randomness`)."""
        return generators(self.gate, self.expert)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        flat = tensordict.reshape(-1)
        n = flat.batch_size[0]
        step = flat.get(keys.STEP_COUNT, None)
        if step is None:
            raise ValueError("ScriptedTakeover reads 'step_count': put a torchrl.envs.StepCounter before it")
        started = step.reshape(n) == 0
        if not self._gate_bounded and self.gate is not self.expert:  # as InterventionPolicy gives its gate the env's bounds
            self.gate.set_bounds(ActionBounds.from_spec(self._parent_action()))
            self._gate_bounded = True
        if self._left is None or self._left.shape[0] != n:
            self._left, self._at, started = torch.zeros(n, dtype=torch.long), None, torch.ones(n, dtype=torch.bool)
        left = torch.where(started, 0, self._left)
        if started.any():
            self.expert.reset(started)
            if self.gate is not self.expert:
                self.gate.reset(started)
        proposed = flat.get(keys.ACTION)
        expert = self.expert.act(operator_view(flat))
        name = type(self.expert).__name__
        check_operator_actions(name, expert, proposed, None if self.action_bound is None else ActionBounds.box(-self.action_bound, self.action_bound, proposed.shape[-1]))
        bad, what = outside_spec(expert, self._parent_action() if self.action_bound is None else None)
        if bad.any():
            b = int(bad.nonzero()[0, 0])
            raise ValueError(f"{name}.act returned {expert[b].tolist()} for env {b}, expected {what}")
        expert = expert.to(proposed)
        view = TensorDict({keys.OBS: flat.get(keys.OBS), keys.STEP_COUNT: step.reshape(n, 1), keys.PROPOSED_ACTION: proposed, keys.EXPERT_ACTION: expert}, [n])
        if self._at is not None:
            view.set(keys.TAKEOVER_AT, self._at)
        taken, self._left = control_step(self.gate, view, left, self.takeover_steps)
        self._at = view.get(keys.TAKEOVER_AT, None)
        self._taken = taken
        tensordict.set(keys.ACTION, torch.where(taken[:, None], expert, proposed).reshape(tensordict.get(keys.ACTION).shape))
        render = tensordict.get(keys.RENDER, None)
        if render is not None:  # the policy replans after the expert's step: it reads the next frame
            tensordict.set(keys.RENDER, render | taken.reshape(render.shape))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        shape = next_tensordict.batch_size
        taken = self._taken if self._taken is not None else torch.zeros(shape.numel(), dtype=torch.bool)
        next_tensordict.set(self.flag_key, taken.reshape(*shape, 1))
        next_tensordict.set(self.action_key, tensordict.get(keys.ACTION).clone())
        return next_tensordict

    def _parent_action(self):
        if self.parent is None:
            raise ValueError("ScriptedTakeover acts inside an env: append it to a TransformedEnv")
        return self.parent.full_action_spec[keys.ACTION]

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = tensordict_reset.batch_size
        tensordict_reset.set(self.flag_key, torch.zeros(*shape, 1, dtype=torch.bool))
        tensordict_reset.set(self.action_key, torch.zeros(self._parent_action().shape, dtype=torch.float32))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if not isinstance(observation_spec, Composite):
            raise ValueError(f"ScriptedTakeover adds its report to a Composite observation spec, got {type(observation_spec).__name__}")
        action = self._parent_action()
        observation_spec[self.flag_key] = _flag_spec(tuple(observation_spec.shape))
        observation_spec[self.action_key] = Unbounded(shape=action.shape, dtype=torch.float32, device=action.device)
        return observation_spec


class EnvOperator(Operator, Gate):
    """The env is the operator: it reports per step whether a person drove it (``flag_key``) and the action (``action_key``).

    No policy-side operator or gate runs (it is its own :class:`~fdtorchrl.operators.base.Gate`, which never
    fires). The session deploys :class:`EnvInterventionPolicy`, appends :meth:`env_transforms` to the training
    env and maps each collected episode with :meth:`report` (see :mod:`fdtorchrl.operators.env_reported`).
    :meth:`scripted` builds one whose "person" is a :class:`ScriptedTakeover` added to the training env.

    Keyword Args:
        flag_key, action_key: the report's keys (defaults: gym-hil's ``"is_intervention"``, ``"teleop_action"``).
    """

    def __init__(self, *, flag_key: str = FLAG_KEY, action_key: str = ACTION_KEY):
        self.flag_key, self.action_key = flag_key, action_key
        self.expert: Operator | None = None
        self.gate: Gate | None = None
        self.takeover_steps: int | None = None

    @classmethod
    def scripted(cls, expert: Operator, gate: Gate, *, takeover_steps: int | None, flag_key: str = FLAG_KEY, action_key: str = ACTION_KEY) -> EnvOperator:
        """An env operator whose person is ``expert`` under ``gate`` (a :class:`ScriptedTakeover` in the training env)."""
        if takeover_steps is not None and takeover_steps < 1:
            raise ValueError(f"takeover_steps must be >= 1 or None, got {takeover_steps}")
        op = cls(flag_key=flag_key, action_key=action_key)
        op.expert, op.gate, op.takeover_steps = expert, gate, takeover_steps
        return op

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        raise TypeError("EnvOperator: the env acts for its operator; deploy it with EnvInterventionPolicy, not InterventionPolicy")

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        return torch.zeros(td.batch_size, dtype=torch.bool)

    def generators(self) -> list[torch.Generator]:
        """The scripted person's gate's and expert's generators (none for a real env's person)."""
        return generators(self.gate, self.expert) if self.expert is not None else []

    def env_transforms(self) -> list[Transform]:
        """New transforms for one training env: the :class:`ScriptedTakeover` (if scripted; it shares this
        operator's expert and gate), then the :class:`InterventionReport` check."""
        person = [] if self.expert is None or self.gate is None else [ScriptedTakeover(self.expert, self.gate, takeover_steps=self.takeover_steps, flag_key=self.flag_key, action_key=self.action_key)]
        return [*person, self.report()]

    def report(self) -> InterventionReport:
        """The transform that maps collected episodes (a collector's ``postproc``)."""
        return InterventionReport(flag_key=self.flag_key, action_key=self.action_key)

    def check_env(self, env: EnvBase, *, name: str = "env") -> None:
        """One line if ``env`` (with its reader, before :meth:`env_transforms`) declares no report: a real env's
        person must be in it. A scripted one is added by :meth:`env_transforms`: nothing to check."""
        if self.expert is not None:
            return
        declared = set(env.full_observation_spec.keys(True, True))
        missing = [k for k in (self.flag_key, self.action_key) if k not in declared]
        if missing:
            raise ValueError(
                f"operator 'env' needs {name} to report {missing} per step in its specs (observation keys: {sorted(map(str, declared))[:8]}); "
                "for a gymnasium env: fdtorchrl.operators.env_reported.read_interventions(GymWrapper(env))"
            )


class EnvInterventionPolicy(TensorDictModuleBase):
    """Deploy ``executor`` in an env that is its own operator (:class:`EnvOperator`).

    Writes what the executor writes and ``"timestamp"``. The env's report of the previous step
    (``flag_key``, carried into this step by TorchRL's ``step_mdp``) marks where the person drove it:
    there the executor replans from the current state (:meth:`~fdtorchrl.policies.steered.ChunkExecutor.replan`),
    so the policy's first step after a hand-back starts a new chunk.

    Args:
        executor: the deployed policy.
        operator: the env's report's keys (and, for a scripted person, its generators).

    Keyword Args:
        clock: wall-clock source of ``"timestamp"``.
    """

    def __init__(self, executor: ChunkExecutor, operator: EnvOperator, *, clock=time.time):
        super().__init__()
        self.executor, self.operator, self.clock = executor, operator, clock
        self.in_keys = [*executor.in_keys, operator.flag_key]
        self.out_keys = [*executor.out_keys, keys.TIMESTAMP]

    def generators(self) -> list[torch.Generator]:
        """The executor's generators, then the operator's."""
        return generators(self.executor, self.operator)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size[0]
        driven = td.get(self.operator.flag_key, None)
        if driven is not None and td.get(keys.CHUNK_OFFSET, None) is not None:
            driven = driven.reshape(n).bool()
            if keys.STEP_COUNT in td.keys():
                driven = driven & (td.get(keys.STEP_COUNT).reshape(n) > 0)
            if driven.any():
                self.executor.replan(td, driven)
        td = self.executor(td)
        td.set(keys.TIMESTAMP, torch.full((n,), self.clock(), dtype=torch.float64))
        return td
