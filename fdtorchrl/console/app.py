"""The operator console: a normal :class:`~fdtorchrl.session.Session` with a person at a browser page.

:class:`Console` owns the server, the page's device (:class:`~fdtorchrl.console.live.PageDevice`)
and the :class:`~fdtorchrl.operators.teleop.TeleopOperator` that reads it (operator and gate at
once, with its deadman rule), and wraps the session's env factory so the training env, and only
it, runs at ``control_hz`` and is shown on the page. :func:`create_session` and
:func:`open_session` build a console session (new, or resumed from its run directory);
``config.json`` records ``operator="console"``, so ``recipes/session.py resume`` brings the
console back. The session itself is unchanged: corrections are recorded raw and checkpointed
after every episode, and a killed server loses at most the episode in progress.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import threading
import time
from collections import deque
from contextlib import closing
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import SerialEnv

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.console.config import ConsoleConfig
from fdtorchrl.console.live import ConsoleTransform, FrameRenderer, PageDevice, PageEvent, PolicyView, mujoco_handles, policy_images
from fdtorchrl.console.server import ConsoleServer
from fdtorchrl.envs.common import tasks
from fdtorchrl.operators.teleop import TeleopOperator, keymap, short_repr

log = logging.getLogger(__name__)

MAX_SEQ = 2**53 - 1  # the page's seq is a JavaScript number: larger ones are not the page's


def page_bounds(bounds: ActionBounds) -> dict[str, list]:
    """What the page needs of the env's action bounds, JSON-safe: ``low`` and ``high`` (``None`` on an
    unbounded side), ``rest`` and ``reach`` (``[down, up]``, how far a full stick moves each dim from rest)."""
    down, up = bounds.reach(unbounded=1.0)
    return {"low": _finite(bounds.low), "high": _finite(bounds.high), "rest": bounds.rest.tolist(), "reach": [down.tolist(), up.tolist()]}


def _finite(values: torch.Tensor) -> list[float | None]:
    return [v if math.isfinite(v) else None for v in values.tolist()]


class ConsoleEnv:
    """The session's env factory with the console on its training env.

    Unbatched copies (probes) and batched ones built before :meth:`Console.attach` (the
    evaluation envs) are the inner factory's own; the first batched env built after it (the
    training env of the in-process collector) gets a :class:`ConsoleTransform`.
    """

    def __init__(self, inner, console: Console):
        self.inner, self.console = inner, console

    def __call__(self):
        return self.inner()

    def batched(self, num_envs: int):
        batched = getattr(self.inner, "batched", None)
        env = batched(num_envs) if batched is not None else SerialEnv(num_envs, self.inner)
        if self.console.take_armed():
            try:
                handles = mujoco_handles(tasks(env)[0])
            except TypeError:  # a user's env: no task objects, no frames
                handles = None
            self.console.bind(handles)
            env = env.append_transform(ConsoleTransform(self.console))
        return env


class Console:
    """A person at a browser page, as the session's operator; see the module's docstring.

    Args:
        config: the console's settings.

    Keyword Args:
        bounds: the env's action bounds (:meth:`ActionBounds.of_env <fdtorchrl.bounds.ActionBounds.of_env>`): its size,
            what the page's keys and gamepad command (:func:`~fdtorchrl.operators.teleop.keymap`), what the operator accepts.
        info: shown on the page (task, algorithm, episodes).
        token: the session's secret (default: a fresh ``secrets.token_urlsafe``).

    Attributes:
        operator: the :class:`TeleopOperator` to give the session (``operator=``).
        periods: seconds between consecutive ``env.step`` calls within an episode.
        step_latency: seconds from the server receiving a page event to its action reaching ``env.step``.
    """

    def __init__(self, config: ConsoleConfig, *, bounds: ActionBounds, info: dict[str, Any] | None = None, token: str | None = None):
        if not isinstance(bounds, ActionBounds):
            raise TypeError(f"Console needs the env's ActionBounds (ActionBounds.of_env(env)), got {type(bounds).__name__}")
        self.config, self.bounds, self.action_dim, self.info = config, bounds, bounds.dim, dict(info or {})
        self.device = PageDevice()
        self.operator = TeleopOperator(self.device, bounds=bounds, deadman_s=config.deadman_s, on_deadman=config.on_deadman)
        self.server = ConsoleServer(self._on_message, host=config.host, port=config.port, hello=self._hello, token=token)
        self.keymap, self.defaults = keymap(bounds, config.speed)
        self.period = 1.0 / config.control_hz
        self.periods: list[float] = []
        self.step_latency: list[float] = []
        self.session = None
        self.phase = "starting"
        self.page_seen = threading.Event()
        self._paused = threading.Event()
        self._armed = False
        self._renderer: FrameRenderer | None = None
        self.policy_view = PolicyView(self.server.send_json)  # what the policy sees, where its observation has images
        self._handles = None  # (MjModel, MjData, upside-down cameras) of the training env's scene
        self._last_step: float | None = None  # when the last action reached env.step
        self._next_tick: float | None = None  # when the next one is due (a fixed grid of control periods)
        self._woke: float | None = None  # when the sleep before the policy's turn ended
        self._leads: deque[float] = deque(maxlen=16)  # recent policy turns (poll to env.step), seconds: that sleep ends that early
        self._acked = -1
        self._episode_intervened = 0
        self._state: dict[str, Any] = {}

    # --- wiring ------------------------------------------------------------------
    def start(self) -> Console:
        self.server.start()
        return self

    @property
    def url(self) -> str:
        return self.server.url

    def env_fn(self, inner) -> ConsoleEnv:
        """The session's env factory: ``inner`` (e.g. a :class:`~fdtorchrl.envs.TaskEnv`) with the console."""
        return ConsoleEnv(inner, self)

    def attach(self, session) -> None:
        """Show ``session`` (its episode, totals, evaluations); the next batched env built is its training env."""
        self.session, self._armed, self.phase = session, True, "ready"
        self._publish()
        collect_garbage()

    def take_armed(self) -> bool:
        armed, self._armed = self._armed, False
        return armed

    def bind(self, handles) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = (
            None if handles is None else FrameRenderer(handles[0], self._send_frame, size=self.config.render_size, camera=self.config.camera, quality=self.config.jpeg_quality, upside_down=handles[2])
        )
        self._handles = handles

    def close(self, phase: str = "done") -> None:
        self.phase = phase
        self._publish()
        if self._renderer is not None:
            self._renderer.close()
        self.policy_view.close()
        time.sleep(0.2)  # let the last message leave
        self.server.stop()

    @property
    def frames_rendered(self) -> int:
        return 0 if self._renderer is None else self._renderer.rendered

    @property
    def render_ms(self) -> float | None:
        """Mean milliseconds to render and encode a frame (``None`` before the first)."""
        r = self._renderer
        return None if r is None or not r.rendered else 1000 * r.seconds / r.rendered

    # --- the page ----------------------------------------------------------------
    def _hello(self) -> dict[str, Any]:
        self.page_seen.set()
        return {
            "type": "hello",
            **self.info,
            "action_dim": self.action_dim,
            "bounds": page_bounds(self.bounds),
            "keymap": self.keymap,
            "defaults": self.defaults,
            "control_hz": self.config.control_hz,
            "render_size": self.config.render_size,
            "deadman_s": self.config.deadman_s,
            "on_deadman": self.config.on_deadman,
            "state": self._state_message(),
            "policy_view": self.policy_view.last,
        }

    def _on_message(self, msg: dict[str, Any]) -> str | None:
        if msg["type"] == "pause":
            if not isinstance(msg.get("value"), bool):
                return f"pause value {short_repr(msg.get('value'))}: expected true or false"
            if msg["value"]:
                self._paused.set()
            elif self._paused.is_set():  # resuming is input: the deadman clock restarts from it
                self.device.push(PageEvent())
                self._paused.clear()
            self._publish()
            return None
        seq = msg.get("seq")  # the payload is the operator's to check: malformed events are dropped and counted there
        sane = isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq <= MAX_SEQ  # the page counts from 0; a hostile seq just goes unmeasured
        self.device.push(PageEvent(action=msg.get("action"), takeover=msg.get("takeover"), seq=seq if sane else None))
        return None

    def _send_frame(self, jpeg: bytes) -> None:
        self.server.send_frame(jpeg)

    def _state_message(self) -> dict[str, Any]:
        s = self.session
        totals = dict(s.totals) if s is not None else {}
        evals = [[e["episode"], e["success_rate"]] for e in s.evals] if s is not None else []
        return {
            "type": "state",
            **self._state,
            "phase": "paused" if self._paused.is_set() else self.phase,
            "episode": (s.episode + 1) if s is not None else 0,
            "episodes": s.cfg.episodes if s is not None else 0,
            "in_control": self.operator.in_control,
            "episode_intervened_steps": self._episode_intervened,
            "intervened_steps": totals.get("intervened_steps", 0) + self._episode_intervened,
            "intervened_episodes": totals.get("intervened_episodes", 0) + int(self._episode_intervened > 0),
            "evals": evals,
            "ack": self._acked,
            "counters": {
                "events": self.operator.num_events,
                "dropped": self.operator.num_dropped + self.device.discarded,
                "deadman": self.operator.num_deadman,
                "refused": self.server.refused,
                "frames": self.frames_rendered,
                "render_ms": self.render_ms,
                "policy_views": self.policy_view.sent,
            },
        }

    def _publish(self) -> None:
        self.server.send_json(self._state_message())

    # --- the training env's hook (the session's thread) -----------------------------
    def _wait_while_held(self) -> None:
        """Block while the page paused the session, or until a first page has connected."""
        while self._paused.is_set() or not self.page_seen.is_set():
            self.phase = "paused" if self.page_seen.is_set() else "waiting for a page"
            self._publish()
            self._last_step = self._next_tick = self._woke = None  # a pause is no control period
            time.sleep(0.1)

    def before_step(self, td: TensorDictBase) -> None:
        self._wait_while_held()
        now = time.perf_counter()
        if self._woke is not None:
            self._leads.append(min(now - self._woke, self.period / 2))
        if self._next_tick is not None and now < self._next_tick:  # the policy was quicker than the longest recent turn
            time.sleep(self._next_tick - now)
            now = time.perf_counter()
        period_ms = None
        if self._last_step is not None:
            self.periods.append(now - self._last_step)
            period_ms = 1000 * self.periods[-1]
        on_grid = self._next_tick is not None and now - self._next_tick < self.period / 2
        self._next_tick = (self._next_tick if on_grid else now) + self.period  # late by half a period: a new grid, no catching up
        self._last_step, self._woke = now, None
        polled = self.device.polled_seq
        for seq, t in self.device.received_at.copy().items():  # the events whose action is in force from this step (at most the last 1000)
            if self._acked < seq <= polled:
                self.step_latency.append(now - t)
        self._acked = max(self._acked, polled)
        self.phase = "acting"
        intervened = bool(_first(td, keys.INTERVENED, False))
        self._episode_intervened += int(intervened)
        self._state = {
            "step": int(_first(td, keys.STEP_COUNT, 0)),
            "intervened": intervened,
            "action": _list(td, keys.ACTION),
            "proposed": _list(td, keys.PROPOSED_ACTION),
            "chunk": _list(td, keys.ACTION_CHUNK),
            "chunk_offset": int(_first(td, keys.CHUNK_OFFSET, 0)),
            "period_ms": period_ms,
        }
        self._publish()

    def after_step(self, next_td: TensorDictBase, td: TensorDictBase | None = None) -> None:
        """After ``env.step(td)``: frames (the policy's only where ``td``'s render flag asked for them), then the control rate."""
        if self._renderer is not None:
            self._renderer.submit(self._handles[1])
        if td is None or _first(td, keys.RENDER, True):  # no flag: the cameras render every step
            self.policy_view.submit(policy_images(next_td), step=int(_first(next_td, keys.STEP_COUNT, 0)))
        if bool(_first(next_td, keys.DONE, False)):
            self.phase, self._last_step, self._next_tick = "training", None, None  # the session trains (and evaluates) before the next episode
            self._publish()
            collect_garbage()
            return
        if self._next_tick is not None:  # hold the control rate: sleep until the policy's turn, which polls the page's events, ends on the tick
            delay = self._next_tick - max(self._leads, default=0.0) - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            self._woke = time.perf_counter()

    def after_reset(self, td: TensorDictBase, td_in: TensorDictBase | None = None) -> None:
        """After a reset (``td``: its output, ``td_in``: its input): fresh frames of the first copy, if it was reset."""
        self._episode_intervened, self._last_step, self._next_tick, self._woke = 0, None, None, None
        if self._renderer is not None:
            self._renderer.submit(self._handles[1])
        if td_in is None or _first(td_in, "_reset", True):  # a reset renders the cameras of the copies it resets
            self.policy_view.submit(policy_images(td), step=0)


def collect_garbage() -> None:
    """A full garbage collection now, between episodes, then every live object frozen (``gc.freeze``).

    Python's full collections scan the whole heap; in a session's process they took 170-300 ms
    every ~100 s, each one stretching a control period to 2-4 times its length (the console soak).
    Run here, while the session trains, and with what survives frozen, the collections inside an
    episode only scan what the episode allocated.
    """
    gc.unfreeze()
    gc.collect()
    gc.freeze()


def _first(td: TensorDictBase, key, default):
    value = td.get(key, None)
    return default if value is None else value.reshape(-1)[0].item()


def _list(td: TensorDictBase, key) -> list | None:
    value = td.get(key, None)
    return None if value is None else torch.as_tensor(value)[0].tolist()


# --- building a console session -------------------------------------------------------
def _env_fn(cfg):
    from fdtorchrl.envs import TaskEnv

    return TaskEnv(cfg.task, max_episode_steps=cfg.max_episode_steps)


def _console_for(cfg, config: ConsoleConfig, env_fn, token: str | None) -> Console:
    if cfg.backend != "direct":
        raise ValueError(f"the console steps the env in this process: it needs backend='direct', got {cfg.backend!r}")
    with closing(env_fn()) as probe:
        bounds = ActionBounds.of_env(probe)
    info = {"task": cfg.task, "algorithm": cfg.algorithm, "episodes": cfg.episodes}
    return Console(config, bounds=bounds, info=info, token=token).start()


def create_session(cfg, config: ConsoleConfig, *, token: str | None = None, announce=print):
    """A new console session: the server starts (``announce(url)``), then ``Session.create``.

    Returns ``(console, session)``; ``session.run()`` runs it with the person in the loop.
    """
    from fdtorchrl.session import Session

    cfg = dataclasses.replace(cfg, operator="console")
    env_fn = _env_fn(cfg)
    console = _console_for(cfg, config, env_fn, token)
    announce(console.url)
    try:
        session = Session.create(cfg, env_fn=console.env_fn(env_fn), operator=console.operator)
    except BaseException:
        console.close("failed")
        raise
    console.attach(session)
    return console, session


def open_session(run_dir: str | Path, config: ConsoleConfig, *, token: str | None = None, announce=print, **resume: Any):
    """Resume the console session in ``run_dir`` (or any in-process session, now with a person at the console).

    ``resume`` are :meth:`~fdtorchrl.session.Session.open`'s ``restart``, ``device``, ``progress`` and ``logger``.
    """
    from fdtorchrl.experiment import load_config_json
    from fdtorchrl.io import CONFIG
    from fdtorchrl.session import Session, config_from_dict

    path = Path(run_dir) / CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} holds no session: {CONFIG} is missing")
    cfg = config_from_dict(load_config_json(path))
    env_fn = _env_fn(cfg)
    console = _console_for(cfg, config, env_fn, token)
    announce(console.url)
    try:
        session = Session.open(run_dir, env_fn=console.env_fn(env_fn), operator=console.operator, **resume)
    except BaseException:
        console.close("failed")
        raise
    console.attach(session)
    return console, session


def run(console: Console, session) -> dict[str, Any]:
    """``session.run()`` with the console up; the page shows ``done`` at the end."""
    try:
        metrics = session.run()
    except BaseException:
        console.close("stopped")
        raise
    console.close("done")
    return metrics
