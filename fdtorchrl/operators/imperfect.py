"""Imperfect operators: noisy, biased, late, early, inattentive or sloppy versions of any operator.

Two kinds of model, composable on top of any :class:`~fdtorchrl.operators.base.Operator` (a scripted
expert, a :class:`~fdtorchrl.operators.replay.ReplayOperator`, a teleop or console operator):

* **Action models** change what the operator does once in control, and nothing else. Each is an
  :class:`Operator` wrapping an :class:`Operator` (stack them by nesting):
  :class:`NoisyOperator` (Gaussian noise, ``sigma`` per dim), :class:`BiasedOperator` (a constant
  offset per dim) and :class:`SloppyOperator` (slower, wobblier: actions scaled down plus a
  low-frequency sinusoidal wobble of random phase). Their output is clamped to the env's action
  bounds (:class:`~fdtorchrl.bounds.ActionBounds`, which :class:`~fdtorchrl.operators.intervention.InterventionPolicy`
  accepts; the session passes them through :meth:`~fdtorchrl.operators.base.Operator.set_bounds`).
* **Control models** change when the operator holds control, and nothing else:
  :class:`ImperfectControl` wraps ``(operator, gate, takeover_steps)`` into one object that is both
  the operator and its own gate (deploy it with ``takeover_steps=None``, as any self-gating operator;
  :func:`fdtorchrl.experiment.gated` does so). It keeps, per env, the control state that
  :class:`InterventionPolicy` would keep (with every model off it takes over and hands back at
  exactly the same steps: tested), and changes it in three ways:

  - ``lag=k`` (reaction lag): the operator takes over exactly ``k`` steps after the gate fires. The
    decision is latched: the takeover happens at ``t + k`` whatever the gate says in between (the
    person has decided and is reaching for the device), and the gate's firings during the wait
    are ignored. The policy keeps acting meanwhile. The takeover then lasts as usual (``takeover_steps``).
  - ``hand_back=f`` (early hand-back): "the recovery" is the takeover's planned length,
    ``takeover_steps``; the operator hands back after ``max(1, round(f * takeover_steps))`` steps of it.
    It needs a ``takeover_steps`` (an operator that decides its own hand-back, a device or a replay,
    has no planned length: refused).
  - ``attention=p`` (intermittent attention): each step the gate fires while the operator is idle
    is one *firing*, noticed with probability ``p`` independently (draws from the model's
    generator); an unnoticed firing is ignored. With a gate that fires once (``"random"``) a miss is
    a missed takeover; with one that keeps firing while the policy is wrong (``"disagreement"``) it is
    a random extra delay, ``(1 - p) / p`` steps on average.

The models that draw (noise, sloppy's phases, attention) own a :class:`torch.Generator` and declare
it with ``generators()``; a wrapper declares its own, then its parts' (:mod:`fdtorchrl.randomness`).
Since the composed object is the operator, a session checkpoints and restores all of them.

:func:`apply_operator_model` builds them from ``ExperimentConfig.operator_model`` (a dict such as
``{"noise": 0.2, "lag": 3, "seed": 0}``); :func:`check_operator_model` validates that dict.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.limits import closest, cut
from fdtorchrl.operators.base import Gate, Operator
from fdtorchrl.randomness import generators


def _per_dim(value: float | Sequence[float], like: torch.Tensor) -> torch.Tensor:
    """``value`` (a number, or one per action dim) as a tensor broadcastable to ``like`` ``[B, A]``."""
    t = torch.as_tensor(value, dtype=like.dtype)
    if t.ndim == 1 and t.shape[0] != like.shape[-1]:
        raise ValueError(f"got {t.shape[0]} values per dim {t.tolist()}, expected one number or {like.shape[-1]} (the action's dims)")
    return t


class ActionModel(Operator):
    """An :class:`Operator` wrapping another: :meth:`act` is the inner action, changed by :meth:`change`.

    Args:
        operator: the operator it wraps.

    Keyword Args:
        bounds: the output is clamped into these (``None``: not clamped until :meth:`set_bounds`).
        generator: the model's draws (``None``: a model that draws none).
    """

    def __init__(self, operator: Operator, *, bounds: ActionBounds | None = None, generator: torch.Generator | None = None):
        if not isinstance(operator, Operator):
            raise TypeError(f"{type(self).__name__} wraps an Operator, got {type(operator).__name__}")
        self.operator, self.bounds, self.generator = operator, bounds, generator

    def change(self, action: torch.Tensor) -> torch.Tensor:
        """The changed action ``[B, A]`` (override)."""
        return action

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.change(self.operator.act(obs))
        return out if self.bounds is None else self.bounds.clamp(out)

    def reset(self, mask: torch.Tensor) -> None:
        self.operator.reset(mask)

    def set_bounds(self, bounds: ActionBounds) -> None:
        """Clamp to ``bounds`` from now on, and pass them on to the wrapped operator."""
        self.bounds = bounds
        self.operator.set_bounds(bounds)

    def generators(self) -> list[torch.Generator]:
        """Its own generator (if any), then the wrapped operator's."""
        return generators(self.generator, self.operator)


class NoisyOperator(ActionModel):
    """Adds ``N(0, sigma^2)`` noise to every action, independently per env, step and dim.

    Args:
        operator: the operator it wraps.
        sigma: standard deviation, one number or one per action dim.

    Keyword Args:
        generator: where the noise is drawn from.
        bounds: see :class:`ActionModel`.
    """

    def __init__(self, operator: Operator, sigma: float | Sequence[float], *, generator: torch.Generator, bounds: ActionBounds | None = None):
        super().__init__(operator, bounds=bounds, generator=generator)
        self.sigma = sigma

    def change(self, action: torch.Tensor) -> torch.Tensor:
        noise = torch.randn(action.shape, generator=self.generator, dtype=action.dtype)
        return action + _per_dim(self.sigma, action) * noise


class BiasedOperator(ActionModel):
    """Adds a constant ``bias`` (one number or one per action dim) to every action (no draws)."""

    def __init__(self, operator: Operator, bias: float | Sequence[float], *, bounds: ActionBounds | None = None):
        super().__init__(operator, bounds=bounds)
        self.bias = bias

    def change(self, action: torch.Tensor) -> torch.Tensor:
        return action + _per_dim(self.bias, action)


class SloppyOperator(ActionModel):
    """Slower and wobblier: ``scale * action + wobble * sin(2 pi t / period + phase)``.

    A "sloppy but successful" operator: it moves at a fraction of the expert's speed and weaves
    around its path at a low frequency, yet (at the levels of ``benchmarks/operator_models.py``)
    still succeeds. ``t`` counts the env's steps since its episode started; ``phase`` is drawn
    per env and dim, uniformly in ``[0, 2 pi)``, when its episode starts.

    Args:
        operator: the operator it wraps.

    Keyword Args:
        scale: action scale, one number or one per dim (e.g. ``[0.5, 0.5, 0.5, 1.0]`` leaves a gripper alone).
        wobble: wobble amplitude, one number or one per dim.
        period: wobble period in steps.
        generator: where the phases are drawn from.
        bounds: see :class:`ActionModel`.
    """

    def __init__(
        self, operator: Operator, *, scale: float | Sequence[float] = 1.0, wobble: float | Sequence[float] = 0.0, period: float = 40.0, generator: torch.Generator, bounds: ActionBounds | None = None
    ):
        super().__init__(operator, bounds=bounds, generator=generator)
        if not period > 0:
            raise ValueError(f"period must be > 0 steps, got {period}")
        self.scale, self.wobble, self.period = scale, wobble, period
        self._t: torch.Tensor | None = None  # per env: steps since its episode started
        self._phase: torch.Tensor | None = None
        self._redraw: torch.Tensor | None = None  # per env: draw a new phase at the next step

    def reset(self, mask: torch.Tensor) -> None:
        super().reset(mask)
        if self._t is not None and self._t.shape[0] == mask.shape[0]:  # before the first step, every env starts anyway
            self._t[mask] = 0
            self._redraw = mask.clone() if self._redraw is None else self._redraw | mask

    def change(self, action: torch.Tensor) -> torch.Tensor:
        b, a = action.shape
        t, phase = self._t, self._phase
        if t is None or phase is None or t.shape[0] != b or phase.shape[1] != a:
            t, phase = self._t, self._phase = torch.zeros(b, dtype=torch.long), torch.zeros(b, a)
            self._redraw = torch.ones(b, dtype=torch.bool)
        if self._redraw is not None and self._redraw.any():
            fresh = torch.rand(int(self._redraw.sum()), a, generator=self.generator) * (2 * math.pi)
            phase[self._redraw] = fresh
        self._redraw = None
        wave = torch.sin(2 * math.pi * t[:, None].to(action.dtype) / self.period + phase.to(action.dtype))
        t += 1
        return _per_dim(self.scale, action) * action + _per_dim(self.wobble, action) * wave


class ImperfectControl(Operator, Gate):
    """``(operator, gate, takeover_steps)`` as one self-gating operator, with a late, early or inattentive person.

    See the module's docstring for what ``lag``, ``hand_back`` and ``attention`` do. Deploy it as
    both operator and gate with ``takeover_steps=None``; :class:`InterventionPolicy` then intervenes
    exactly where this object says (``__call__`` True) and nowhere else. The step's decision is made
    once, by the first of :meth:`release` / :meth:`__call__` after :meth:`act` (which
    :class:`InterventionPolicy` calls first, every step).

    Args:
        operator: who acts (an action model, or any operator).
        gate: when they are needed (the operator itself for a self-gating one: a replay, a device).
        takeover_steps: steps a takeover lasts (``None``: until ``gate.release``).

    Keyword Args:
        lag: reaction lag in steps (``>= 0``).
        hand_back: fraction of ``takeover_steps`` after which the operator hands back (in ``(0, 1]``).
        attention: probability a firing is noticed (in ``[0, 1]``).
        generator: the attention draws (needed when ``attention < 1``).
    """

    def __init__(self, operator: Operator, gate: Gate, takeover_steps: int | None, *, lag: int = 0, hand_back: float = 1.0, attention: float = 1.0, generator: torch.Generator | None = None):
        if not (isinstance(lag, int) and not isinstance(lag, bool) and lag >= 0):
            raise ValueError(f"lag must be an integer >= 0 (steps), got {cut(lag)}")
        if not 0 < hand_back <= 1:
            raise ValueError(f"hand_back must be a fraction in (0, 1] of takeover_steps, got {cut(hand_back)}")
        if hand_back < 1 and takeover_steps is None:
            raise ValueError(
                f"hand_back={hand_back} is a fraction of takeover_steps, but this operator holds control until it hands back itself "
                "(takeover_steps=None: a device, a replay, or takeover_steps unset): set takeover_steps, or drop hand_back"
            )
        if not 0 <= attention <= 1:
            raise ValueError(f"attention must be a probability in [0, 1], got {cut(attention)}")
        if attention < 1 and generator is None:
            raise ValueError("attention < 1 draws which firings are noticed: pass generator=")
        self.operator, self.gate, self.takeover_steps = operator, gate, takeover_steps
        self.lag, self.hand_back, self.attention, self.generator = lag, hand_back, attention, generator
        self.control_steps = None if takeover_steps is None else max(1, round(hand_back * takeover_steps))
        self._left: torch.Tensor | None = None  # per env: control steps left
        self._pending: torch.Tensor | None = None  # per env: steps to a latched takeover (-1: none)
        self._decision: torch.Tensor | None = None
        #: counters: firings the gate made while the operator was idle, and those noticed
        self.firings = self.noticed = 0

    # --- operator -------------------------------------------------------------------------
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        self._decision = None  # a new step: decide again
        return self.operator.act(obs)

    def reset(self, mask: torch.Tensor) -> None:
        self.operator.reset(mask)
        if not _wraps(self.operator, self.gate):  # a replay or a device is both: reset it once
            self.gate.reset(mask)
        if self._left is not None and self._pending is not None and self._left.shape == mask.shape:
            self._left[mask], self._pending[mask] = 0, -1

    def set_bounds(self, bounds: ActionBounds) -> None:
        self.operator.set_bounds(bounds)
        if not _wraps(self.operator, self.gate):  # a replay or a device is both: it has them
            self.gate.set_bounds(bounds)

    def generators(self) -> list[torch.Generator]:
        """Its own generator (attention), then the operator's, then the gate's."""
        return generators(self.generator, self.operator, self.gate)

    # --- gate -----------------------------------------------------------------------------
    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        return self._decide(td)

    def release(self, td: TensorDictBase) -> torch.Tensor:
        return ~self._decide(td)

    def _decide(self, td: TensorDictBase) -> torch.Tensor:
        """True where the operator is in control at this step (computed once per step)."""
        if self._decision is not None:
            return self._decision
        n = td.batch_size[0]
        if self._left is None or self._pending is None or self._left.shape[0] != n:
            self._left, self._pending = torch.zeros(n, dtype=torch.long), torch.full((n,), -1, dtype=torch.long)
        started = td.get(keys.STEP_COUNT).reshape(n) == 0
        self._left[started], self._pending[started] = 0, -1
        release, fire = self.gate.release(td), self.gate(td)  # both every step, as InterventionPolicy calls them
        left = torch.where(release & (self._left > 0), 0, self._left)
        pending = torch.where(self._pending > 0, self._pending - 1, self._pending)  # a latched takeover counts down
        firing = fire & (left == 0) & (pending < 0)
        noticed = firing
        if self.attention < 1 and firing.any():
            noticed = firing & (torch.rand(n, generator=self.generator) < self.attention)
        self.firings += int(firing.sum())
        self.noticed += int(noticed.sum())
        pending = torch.where(noticed, self.lag, pending)
        start = pending == 0
        steps = self.control_steps if self.control_steps is not None else torch.iinfo(torch.long).max
        left = torch.where(start, steps, left)
        pending = torch.where(start, -1, pending)
        control = left > 0
        self._left, self._pending = left - control.long(), pending
        self._decision = control
        return control


def _wraps(operator: Any, part: Any) -> bool:
    """Whether ``part`` is ``operator`` or one of the operators it wraps."""
    while operator is not None:
        if operator is part:
            return True
        operator = getattr(operator, "operator", None) if isinstance(operator, (ActionModel, ImperfectControl)) else None
    return False


# --- ExperimentConfig.operator_model ------------------------------------------------------
#: the settings of ``ExperimentConfig.operator_model``: name -> what it takes
OPERATOR_MODEL_KEYS = {
    "noise": "sigma of Gaussian action noise, a number or one per action dim, >= 0",
    "bias": "a constant added to every action, a number or one per action dim",
    "lag": "reaction lag in steps, an integer >= 0",
    "hand_back": "hand back after this fraction of takeover_steps, in (0, 1]",
    "attention": "probability a gate firing is noticed, in [0, 1]",
    "sloppy": "action scale of a slower operator, a number or one per action dim, in (0, 1]",
    "wobble": "amplitude of a low-frequency wobble, a number or one per action dim, >= 0",
    "wobble_period": "period of the wobble in steps, > 0",
    "seed": "seed of the models' draws, an integer in [0, 2**31 - 1] (default: ExperimentConfig.seed + 3)",
}


def _number(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


def _numbers(x: Any) -> list[float] | None:
    """``x`` as a list of finite numbers (a number is one), or ``None`` if it is not that."""
    if _number(x):
        return [float(x)]
    if isinstance(x, (list, tuple)) and 0 < len(x) <= 64 and all(_number(v) for v in x):
        return [float(v) for v in x]
    return None


def check_operator_model(spec: Any, takeover_steps: int | None = 16) -> None:
    """Raise ``ValueError``, one line naming the key and the value, for a bad ``ExperimentConfig.operator_model``.

    Args:
        spec: the dict (keys: :data:`OPERATOR_MODEL_KEYS`).
        takeover_steps: the config's; ``hand_back`` needs one.
    """
    if not isinstance(spec, dict):
        raise ValueError(f"ExperimentConfig.operator_model must be a dict such as {{'noise': 0.2, 'lag': 3}}, got {cut(spec)}")
    for key, value in spec.items():
        if key not in OPERATOR_MODEL_KEYS:
            raise ValueError(f"operator_model has no setting {cut(key)}; {closest(key, OPERATOR_MODEL_KEYS, listed_by='fdtorchrl.operators.imperfect.OPERATOR_MODEL_KEYS')}")
        vals = _numbers(value)
        ok = {
            "noise": vals is not None and min(vals) >= 0,
            "bias": vals is not None,
            "lag": isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 10**5,
            "hand_back": _number(value) and 0 < value <= 1,
            "attention": _number(value) and 0 <= value <= 1,
            "sloppy": vals is not None and all(0 < v <= 1 for v in vals),
            "wobble": vals is not None and min(vals) >= 0,
            "wobble_period": _number(value) and 0 < value <= 10**6,
            "seed": isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 2**31 - 1,
        }[key]
        if not ok:
            raise ValueError(f"operator_model[{key!r}] = {cut(value)}: expected {OPERATOR_MODEL_KEYS[key]}")
    if spec.get("hand_back", 1) < 1 and takeover_steps is None:
        raise ValueError(f"operator_model['hand_back'] = {spec['hand_back']} is a fraction of takeover_steps, but takeover_steps is None: set takeover_steps")


def action_model(spec: dict[str, Any], operator: Operator, *, seed: int, bounds: ActionBounds | None = None) -> Operator:
    """``operator`` with the action models ``spec`` names (bias, then sloppy, then noise outermost), and
    none of the control models (lag, hand-back, attention): how a demonstrator who drives whole
    episodes is imperfect (SFT's demonstrations). ``operator`` itself where ``spec`` names none.

    Keyword Args:
        seed: noise draws from ``seed``, sloppy's phases from ``seed + 1`` (``spec["seed"]`` wins when given).
        bounds: the env's action bounds the models clamp to (``None``: until :meth:`~fdtorchrl.operators.base.Operator.set_bounds`).
    """
    check_operator_model(spec)
    seed = spec.get("seed", seed)
    op = operator
    if "bias" in spec:
        op = BiasedOperator(op, spec["bias"], bounds=bounds)
    if any(k in spec for k in ("sloppy", "wobble")):
        op = SloppyOperator(op, scale=spec.get("sloppy", 1.0), wobble=spec.get("wobble", 0.0), period=spec.get("wobble_period", 40.0), generator=torch.Generator().manual_seed(seed + 1), bounds=bounds)
    if "noise" in spec:
        op = NoisyOperator(op, spec["noise"], generator=torch.Generator().manual_seed(seed), bounds=bounds)
    return op


def apply_operator_model(spec: dict[str, Any], operator: Operator, gate: Gate, takeover_steps: int | None, *, seed: int, bounds: ActionBounds | None = None) -> tuple[Operator, Gate, int | None]:
    """``(operator, gate, takeover_steps)`` with the models ``spec`` names (unchanged if it names none).

    The action models wrap ``operator`` (noise outermost: bias, then sloppy, then noise); the result
    is an :class:`ImperfectControl` gating itself, returned as ``(it, it, None)``. Each model that
    draws has a generator of its own: noise from ``seed``, sloppy's phases from ``seed + 1``,
    attention from ``seed + 2`` (``seed`` is ``spec["seed"]`` when given).

    Args:
        spec: ``ExperimentConfig.operator_model`` (checked by :func:`check_operator_model`).
        operator, gate, takeover_steps: as :func:`fdtorchrl.experiment.gated` returns them.

    Keyword Args:
        seed: the default seed (``ExperimentConfig.seed + 3``).
        bounds: the env's action bounds, which the action models clamp to (``None``: set later
            through :meth:`~fdtorchrl.operators.base.Operator.set_bounds`, as the session does).
    """
    check_operator_model(spec, takeover_steps)
    if not any(k != "seed" for k in spec):
        return operator, gate, takeover_steps
    seed = spec.get("seed", seed)
    op = action_model(spec, operator, seed=seed, bounds=bounds)
    attention = spec.get("attention", 1.0)
    control = ImperfectControl(
        op, gate, takeover_steps, lag=spec.get("lag", 0), hand_back=spec.get("hand_back", 1.0), attention=attention, generator=torch.Generator().manual_seed(seed + 2) if attention < 1 else None
    )
    return control, control, None
