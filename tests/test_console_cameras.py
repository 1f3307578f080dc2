"""The console's policy view: the policy's camera images, at their resolution, only where they are fresh.

A camera env (two MetaWorld cameras, 48 px) is stepped through the console in this process,
with the render flag on every third step; a websocket client (and, where Debian's chromium is
there, a headless page) reads what the console sends. No assertion is on timing.
"""
from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import threading

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

import numpy as np
import pytest
import torch

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.testing import wait_until

pytest.importorskip("websockets")
pytest.importorskip("metaworld")

from fdtorchrl.console.app import Console  # noqa: E402
from fdtorchrl.console.config import ConsoleConfig  # noqa: E402
from fdtorchrl.envs import TaskEnv  # noqa: E402
from fdtorchrl.envs.cameras import render_cameras  # noqa: E402
from test_console import _wait, browser, needs_browser  # noqa: E402,F401 - the browser fixture
from tiny import render_every  # noqa: E402

TASK, SIZE, STEPS = "reach-v3", 48, 12
CAMERAS = ("corner", "gripperPOV")
IMAGES = (keys.OBS, keys.IMAGES)



def _console_env(cameras):
    console = Console(ConsoleConfig(port=0, control_hz=200, render_size=32), bounds=ActionBounds.box(-1.0, 1.0, 4), info={"task": TASK, "algorithm": "a", "episodes": 1}).start()
    console.attach(None)  # the next batched env is the console's
    env = console.env_fn(TaskEnv(TASK, max_episode_steps=20, cameras=cameras, image_size=SIZE)).batched(1)
    return console, env


class Reader:
    """A websocket client of ``console`` that keeps every JSON message it gets."""

    def __init__(self, console):
        from websockets.sync.client import connect

        self._stack = contextlib.ExitStack()  # websockets 17 deprecates a connection not entered as a context manager
        self.ws = self._stack.enter_context(connect(f"ws://127.0.0.1:{console.server.port}/ws?token={console.server.token}", open_timeout=10))
        self.messages: list[dict] = []
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        try:
            for raw in self.ws:
                if isinstance(raw, str):
                    self.messages.append(json.loads(raw))
        except Exception:  # noqa: BLE001 - closed
            pass

    def of(self, kind: str) -> list[dict]:
        return [m for m in self.messages if m["type"] == kind]

    def close(self):
        self._stack.close()
        self._thread.join(timeout=10)


@pytest.mark.parametrize("cameras", [CAMERAS, ()], ids=["two-cameras", "vector"])
def test_policy_view_is_sent_only_where_the_images_are_fresh(cameras):
    console, env = _console_env(cameras)
    reader = Reader(console)
    closed = False
    try:
        assert wait_until(lambda: console.page_seen.is_set())
        rollout = env.rollout(STEPS, render_every(env, 3), break_when_any_done=False)
        view = console.policy_view
        if not cameras:  # a vector observation: no policy view, nothing else changes
            assert wait_until(lambda: len(reader.of("state")) >= STEPS)  # one per step
            assert view.submitted == 0 and reader.of("policy_view") == [] and reader.of("hello")[0]["policy_view"] is None
            return
        flags = rollout[keys.RENDER][0, :, 0].tolist()
        fresh_steps = [0] + [t + 1 for t, flag in enumerate(flags) if flag]  # the reset, then the steps that asked
        assert 0 < sum(flags) < STEPS
        assert view.submitted == len(fresh_steps) == int(render_cameras(env).renders[0])  # one view per render of the cameras
        assert wait_until(lambda: view.sent + view.skipped == view.submitted and len(reader.of("policy_view")) == view.sent)
        messages = reader.of("policy_view")
        steps = [m["step"] for m in messages]
        assert steps == sorted(set(steps)) and set(steps) <= set(fresh_steps) and steps[-1] == fresh_steps[-1]  # the newest is never skipped
        for m in messages:
            assert [(c["name"], c["width"], c["height"]) for c in m["cameras"]] == [(c, SIZE, SIZE) for c in CAMERAS]
        last = rollout[0, -1]  # the last step (of the one copy) asked for its observation (STEPS is a multiple of 3): exactly those pixels
        assert flags[-1]
        for cam in messages[-1]["cameras"]:
            from PIL import Image

            pixels = np.asarray(Image.open(io.BytesIO(base64.b64decode(cam["png"]))))
            assert np.array_equal(pixels, last["next", *IMAGES, cam["name"]].permute(1, 2, 0).numpy())
        console.close()  # publishes a last state, after the last view left (each step's state precedes its view)
        closed = True
        assert wait_until(lambda: reader.of("state")[-1]["counters"]["policy_views"] == view.sent)
    finally:
        reader.close()
        env.close()
        if not closed:
            console.close()


@needs_browser
@pytest.mark.slow
def test_page_shows_each_policy_camera_at_its_size(browser):
    console, env = _console_env(CAMERAS)
    stepper = threading.Thread(target=lambda: env.rollout(STEPS, render_every(env, 3), break_when_any_done=False), daemon=True)
    stepper.start()  # waits for the page in the console's first step
    try:
        page = browser.new_page(bypass_csp=True)  # Playwright's polling evaluates strings; the page's own policy forbids that
        page.goto(console.url)
        _wait(page, "fdConsole.policyViews >= 2")
        _wait(page, "Array.from(document.querySelectorAll('#policy-cams img')).every(i => i.complete && i.naturalWidth > 0)")
        shown = page.evaluate("""Array.from(document.querySelectorAll('#policy-cams figure')).map(f => {
            const img = f.querySelector('img'), style = getComputedStyle(img);
            return [f.dataset.camera, f.querySelector('figcaption').textContent, img.naturalWidth, img.naturalHeight,
                    img.width, style.imageRendering, getComputedStyle(document.getElementById('policy')).display]; })""")
        assert [s[:4] for s in shown] == [[c, f"{c} ({SIZE}x{SIZE})", SIZE, SIZE] for c in CAMERAS]
        assert all(s[4] == SIZE * 5 and s[5] == "pixelated" and s[6] != "none" for s in shown)  # scaled up by whole pixels, shown
        _wait(page, "document.getElementById('frame').naturalWidth === 32")  # the operator's view beside it, as before
    finally:
        stepper.join(timeout=120)
        env.close()
        console.close()
