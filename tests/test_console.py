"""The browser operator console: its server's token and validation, and a real session driven from headless Chromium.

The browser tests run Debian's ``chromium`` through Playwright's Python package
(``executable_path``, never ``playwright install``); ``.ci/run`` installs the package.
Every wait is generous and no assertion is on timing: the machine may be loaded.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from fdtorchrl.testing import wait_until
from fdtorchrl.bounds import ActionBounds

pytest.importorskip("websockets")

from fdtorchrl.console.app import Console, keymap  # noqa: E402
from fdtorchrl.console.config import ConsoleConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
W_ACTION = [1, 0, 0, -1]  # key "w" held, gripper open


# --- the server alone ---------------------------------------------------------------
@pytest.fixture
def console():
    c = Console(ConsoleConfig(port=0), bounds=ActionBounds.box(-1.0, 1.0, 4), info={"task": "t", "algorithm": "a", "episodes": 1}).start()
    yield c
    c.close()


def _get(url: str) -> int:
    try:
        return urllib.request.urlopen(url, timeout=10).status
    except urllib.error.HTTPError as err:
        return err.code




def test_page_and_websocket_need_the_token(console):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    base = f"http://127.0.0.1:{console.server.port}"
    assert _get(console.url) == 200
    assert _get(f"{base}/console.js?token={console.server.token}") == 200
    assert _get(f"{base}/") == 403 and _get(f"{base}/?token=wrong") == 403
    with pytest.raises(InvalidStatus):
        connect(f"ws://127.0.0.1:{console.server.port}/ws?token=wrong", open_timeout=10)
    assert console.server.refused == 3


def test_control_messages_are_checked_where_they_enter(console):
    """Envelope errors are refused by the server; payload errors reach the operator, which drops and counts them."""
    from websockets.sync.client import connect

    token = console.server.token
    with connect(f"ws://127.0.0.1:{console.server.port}/ws?token={token}", open_timeout=10) as ws:
        assert json.loads(ws.recv())["type"] == "hello"
        bad = ["not json", json.dumps([1, 2]), json.dumps({"type": "device", "takeover": True}),
               json.dumps({"type": "device", "takeover": True, "token": "wrong"}), json.dumps({"type": "reboot", "token": token}),
               json.dumps({"type": "pause", "value": "yes", "token": token})]
        for raw in bad:
            ws.send(raw)
            reply = json.loads(ws.recv())
            while reply["type"] != "refused":
                reply = json.loads(ws.recv())
        assert console.server.refused == len(bad)
        for payload in ([1e9, 0, 0, 0], "wwww", [0, 0, 0], {"x": 1}, [float("nan")] * 4):
            ws.send(json.dumps({"type": "device", "action": payload, "token": token}))
        ws.send(json.dumps({"type": "device", "action": [0.5, 0, 0, 1], "takeover": "yes", "token": token}))
        ws.send(json.dumps({"type": "device", "action": [0.5, 0, 0, 1], "takeover": True, "token": token, "seq": 7}))
        assert wait_until(lambda: console.server.accepted == 7)
    import torch

    out = console.operator.act(torch.zeros(1, 39))
    assert console.operator.num_dropped == 6 and console.operator.num_events == 1
    assert console.operator.in_control and out.tolist() == [[0.5, 0, 0, 1]]
    assert console.device.polled_seq == 7


def test_keymap_covers_each_dimension():
    mapping, defaults = keymap(ActionBounds.box(-1.0, 1.0, 4), 0.5)
    assert mapping["w"] == [0, 0.5] and mapping["f"] == [2, -0.5] and mapping["g"] == [3, 1.0] and defaults == [0, 0, 0, -1]
    mapping, defaults = keymap(ActionBounds.box(-1.0, 1.0, 7), 1.0)
    assert {d for d, _ in mapping.values()} == set(range(7)) and defaults == [0.0] * 7


def test_console_settings_are_checked():
    with pytest.raises(ValueError, match="control_hz"):
        ConsoleConfig(control_hz=0)
    with pytest.raises(ValueError, match="on_deadman"):
        ConsoleConfig(on_deadman="stop")


@pytest.mark.parametrize("argv, message", [
    (["--console.port", "70000"], "console port must be in 0..65535, got 70000"),
    (["--console.on_deadman", "stop"], "on_deadman must be 'hand_back' or 'pause'"),
    (["--backend", "process", "--workers", "2"], "operator='console' needs backend='direct'"),
    (["resume"], "got no RUN_DIR"),
])
def test_console_recipe_refuses_bad_settings_in_one_line(argv, message, monkeypatch, capsys):
    import runpy

    monkeypatch.setattr(sys, "argv", ["recipes/console.py", *argv])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(ROOT / "recipes" / "console.py"), run_name="__main__")
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(err) == 1 and err[0].startswith("error: ") and message in err[0]


def test_a_console_session_needs_the_console():
    from fdtorchrl.experiment import ExperimentConfig, make_operator

    with pytest.raises(ValueError, match="recipes/console.py"):
        make_operator(ExperimentConfig(operator="console"))


# --- a real session in a real browser --------------------------------------------------
needs_browser = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="needs Debian's chromium (apt-get install -y chromium)")


def _tiny_args(tmp_path: Path, episodes: int) -> list[str]:
    return [
        "--episodes", str(episodes), "--eval_every", "1", "--eval_episodes", "1", "--max_episode_steps", "60",
        "--base.num_demos", "2", "--base.train_steps", "30", "--base.hidden", "32", "--base.depth", "1", "--base.batch_size", "32",
        "--algo.updates_per_episode", "4", "--algo.batch_size", "16", "--algo.hidden", "32", "--algo.successful_only", "false",
        "--algo.max_recon_error", "1.0", "--run_dir", str(tmp_path / "run"), "--cache_dir", str(tmp_path.parent / "console-cache"),
        "--progress", "false", "--logger", "", "--console.port", "0", "--console.deadman_s", "30",
    ]


def _start(cmd: list[str]) -> tuple[subprocess.Popen, str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}  # the recipes choose MUJOCO_GL=egl themselves
    proc = subprocess.Popen([sys.executable, *cmd], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 300
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("console: open "):
            return proc, line.split()[-1]
    proc.kill()
    raise AssertionError("the console printed no URL:\n" + "".join(lines))


@pytest.fixture
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def _wait(page, expression: str, timeout_s: float = 120):
    page.wait_for_function(expression, timeout=timeout_s * 1000, polling=100)


def _finish(proc: subprocess.Popen, timeout: float = 300) -> str:
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out
    return out


@needs_browser
@pytest.mark.slow
def test_browser_takeover_is_recorded_as_a_correction(tmp_path, browser):
    import torch

    from fdtorchrl.data.corrections import load_corrections

    proc, url = _start(["recipes/console.py", *_tiny_args(tmp_path, episodes=1)])
    try:
        page = browser.new_page(bypass_csp=True)  # Playwright's polling evaluates strings; the page's own policy forbids that
        page.goto(url)
        _wait(page, "fdConsole.hello && fdConsole.state && fdConsole.state.phase === 'acting' && fdConsole.state.step >= 2")
        # frames arrive and change (the arm moves)
        _wait(page, "fdConsole.frames >= 3 && new Set(fdConsole.frameSizes).size >= 2")
        # a control message without the token is refused and counted; a malformed command is dropped and counted
        refused_before = page.evaluate("fdConsole.state.counters.refused")
        page.evaluate("""() => { const ws = new WebSocket(`ws://${location.host}/ws?token=${new URLSearchParams(location.search).get('token')}`);
            ws.onopen = () => { ws.send(JSON.stringify({type: 'device', takeover: true}));
                                ws.send(JSON.stringify({type: 'device', action: [9, 9, 9, 9], token: new URLSearchParams(location.search).get('token')})); }; }""")
        _wait(page, f"fdConsole.state.counters.refused >= {refused_before + 1} && fdConsole.state.counters.dropped >= 1")
        assert page.evaluate("fetch('/').then(r => r.status)") == 403
        assert not page.evaluate("fdConsole.state.in_control")  # the refused takeover changed nothing
        # pause from the page: the env stops stepping (at most the step in flight lands), then resumes
        page.keyboard.press("p")
        _wait(page, "fdConsole.state.phase === 'paused'")
        paused_at = page.evaluate("fdConsole.steps.length")
        time.sleep(1.0)
        assert page.evaluate("fdConsole.steps.length") <= paused_at + 1
        page.keyboard.press("p")
        _wait(page, f"fdConsole.steps.length > {paused_at + 1}")
        # take over with the key, drive with "w", hand back
        page.keyboard.press("t")
        _wait(page, "fdConsole.state.in_control")
        page.keyboard.down("w")
        _wait(page, f"fdConsole.steps.filter(s => s.intervened && JSON.stringify(s.action) === '{json.dumps(W_ACTION, separators=(',', ':'))}').length >= 6")
        page.keyboard.up("w")
        page.click("#handback")
        _wait(page, "!fdConsole.state.in_control")
        steps = page.evaluate("fdConsole.steps")
        _wait(page, "fdConsole.phases.includes('training')")
        phases = page.evaluate("fdConsole.phases")
    finally:
        out = _finish(proc)
    assert "interventions (episodes / steps)  1 /" in out
    assert {"acting", "training"} <= set(phases)
    driven = {s["step"] for s in steps if s["intervened"] and s["action"] == W_ACTION and s["episode"] == 1}
    corrections, _ = load_corrections(tmp_path / "run")
    rows = [i for i in range(corrections.batch_size[0]) if (corrections["expert_chunk"][i] == torch.tensor(W_ACTION)).all()]
    assert rows, f"no correction of the page's actions among {corrections['expert_chunk'].tolist()}"
    horizon = corrections["expert_chunk"].shape[1]
    for i in rows:
        step = int(corrections["step"][i])
        assert int(corrections["episode"][i]) == 0  # the page's episode 1, the session's first
        assert set(range(step, step + horizon)) <= driven, (step, sorted(driven))


@needs_browser
@pytest.mark.slow
def test_killed_console_session_resumes_with_recipes_session(tmp_path, browser):
    """kill -9 in the second episode loses at most that episode; recipes/session.py resume serves the console again."""
    import torch

    from fdtorchrl.data.corrections import load_corrections

    run = tmp_path / "run"
    proc, url = _start(["recipes/console.py", *_tiny_args(tmp_path, episodes=2)])
    try:
        page = browser.new_page(bypass_csp=True)  # Playwright's polling evaluates strings; the page's own policy forbids that
        page.goto(url)
        _wait(page, "fdConsole.state && fdConsole.state.phase === 'acting'")
        page.keyboard.press("t")
        page.keyboard.down("w")
        _wait(page, "fdConsole.steps.filter(s => s.intervened).length >= 6")
        page.keyboard.up("w")
        page.click("#handback")
        _wait(page, "fdConsole.state.episode === 2 && fdConsole.state.phase === 'acting' && fdConsole.state.step >= 3")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    state = torch.load(run / "session.pt", weights_only=True)
    assert state["episode"] == 1
    before, _ = load_corrections(run)
    assert before.batch_size[0] >= 1
    proc, url = _start(["recipes/session.py", "resume", str(run), "--console.port", "0"])
    try:
        page = browser.new_page(bypass_csp=True)  # Playwright's polling evaluates strings; the page's own policy forbids that
        page.goto(url)
        _wait(page, "fdConsole.state && fdConsole.state.episode === 2 && fdConsole.state.phase === 'acting'")
    finally:
        _finish(proc)
    metrics = json.loads((run / "metrics.json").read_text())
    assert [e["episode"] for e in metrics["evaluations"]] == [0, 1, 2]
    assert [json.loads(line)["episode"] for line in (run / "episodes.jsonl").read_text().splitlines()] == [1, 2]
    after, _ = load_corrections(run)
    assert torch.equal(after["expert_chunk"][: before.batch_size[0]], before["expert_chunk"])  # the first episode's corrections kept
