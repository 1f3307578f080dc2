"""Issue 29, the console: a hostile console message neither crashes nor stalls the session, and only this server's pages get in.

Defects 1 (a 4,000-digit integer action raised out of the operator), 2 (a huge ``seq`` looped
the training thread up to it) and 11 (neither ``Host`` nor ``Origin`` was checked). Every wait
has a timeout; nothing asserts on timing.
"""
from __future__ import annotations

import json
import logging
import socket
import threading
import urllib.error
import urllib.request

import pytest
import torch
from tensordict import TensorDict

from fdtorchrl.bounds import ActionBounds
from fdtorchrl.operators.teleop import DeviceEvent, QueueDevice, TeleopOperator

pytest.importorskip("websockets")

from fdtorchrl.console.app import Console  # noqa: E402
from fdtorchrl.console.config import ConsoleConfig  # noqa: E402
from fdtorchrl.console.server import ConsoleServer  # noqa: E402

GOOD = [0.5, 0.0, 0.0, 1.0]
MAX_SEQ = 2**53 - 1  # the largest seq a page (a JavaScript number) sends exactly


# --- defect 1: an action no float32 holds ----------------------------------------------------
@pytest.mark.parametrize("action", [
    [10**4000, 0, 0, 0],  # OverflowError on float conversion: raised out of the session before
    [-(10**400), 0.0, 0.0, 0.0],
    [1e39, 0.0, 0.0, 0.0],  # a float64 that is inf in float32
    [True, False, True, False],
    [0.0] * 5000,
    [[[[[0.0]]]]] * 4,
    range(10**30),  # a sequence whose len() raises OverflowError
], ids=["4000-digit-int", "negative-huge-int", "float32-overflow", "bools", "5000-values", "nested", "huge-range"])
def test_an_action_that_does_not_fit_float32_is_dropped_and_counted(action, caplog):
    device = QueueDevice()
    op = TeleopOperator(device, action_dim=4)
    obs, td = torch.zeros(1, 39), TensorDict({}, [1])
    device.push(DeviceEvent(action=action, takeover=True))
    with caplog.at_level(logging.WARNING, logger="fdtorchrl.operators.teleop"):
        assert op.act(obs).tolist() == [[0.0] * 4] and not op(td).item()
    assert op.num_dropped == 1 and op.num_events == 0
    assert caplog.records and all(len(r.getMessage()) < 400 for r in caplog.records)  # the value is named, cut
    device.push(DeviceEvent(action=GOOD, takeover=True))  # the operator keeps working
    assert op.act(obs).tolist() == [GOOD] and op(td).item() and op.num_events == 1


# --- defect 2: a seq far past the page's count ------------------------------------------------
@pytest.mark.parametrize("seq", [10**18, MAX_SEQ])
def test_a_huge_seq_costs_the_training_step_a_bounded_amount_of_work(seq):
    console = Console(ConsoleConfig(port=0), bounds=ActionBounds.box(-1.0, 1.0, 4))  # not started: publishing goes nowhere
    console.page_seen.set()
    assert console._on_message({"type": "device", "action": GOOD, "takeover": True, "seq": 3}) is None
    assert console._on_message({"type": "device", "action": GOOD, "seq": seq}) is None
    assert console.operator.act(torch.zeros(1, 39)).tolist() == [GOOD]  # the events are polled, both accepted
    done = threading.Event()
    worker = threading.Thread(target=lambda: (console.before_step(TensorDict({}, [1])), done.set()), daemon=True)
    worker.start()
    worker.join(timeout=60)  # today's code loops up to seq here and never returns
    assert done.is_set(), f"before_step did not return with seq={seq}"
    sane = seq <= MAX_SEQ
    assert len(console.step_latency) == 1 + sane  # one entry per recorded event, however far apart their seqs
    assert console._state_message()["ack"] == (seq if sane else 3)  # what the page is sent stays a JavaScript integer


# --- the control rate: no full garbage collection inside an episode ------------------------------
def test_the_end_of_an_episode_collects_garbage_and_freezes_what_survives():
    """Full collections scanned the whole heap mid-episode (170-300 ms every ~100 s in the soak); now they run between episodes."""
    import gc

    console = Console(ConsoleConfig(port=0), bounds=ActionBounds.box(-1.0, 1.0, 4))
    gc.unfreeze()
    try:
        console.after_step(TensorDict({"done": torch.ones(1, 1, dtype=torch.bool)}, [1]))
        assert console.phase == "training"
        assert gc.get_freeze_count() > 0  # what was alive at the episode's end is no longer scanned by the next episode's collections
    finally:
        gc.unfreeze()


# --- defect 11: Host and Origin --------------------------------------------------------------
@pytest.fixture
def server():
    s = ConsoleServer(lambda msg: None, host="127.0.0.1", port=0).start()
    yield s
    s.stop()


def _ws(server: ConsoleServer, *, host: str | None = None, origin: str | None = None) -> bool:
    """Open the websocket with the token (naming ``host`` in the URI, over a socket to 127.0.0.1); ``True`` if it opened."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    sock = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    uri = f"ws://{host or '127.0.0.1'}:{server.port}/ws?token={server.token}"
    try:
        with connect(uri, sock=sock, origin=origin, open_timeout=10, close_timeout=5):
            return True
    except InvalidStatus as err:
        assert err.response.status_code == 403 and len(err.response.body.decode().strip().splitlines()) == 1
        return False


def _get(server: ConsoleServer, headers: dict[str, str]) -> int:
    req = urllib.request.Request(f"http://127.0.0.1:{server.port}/?token={server.token}", headers=headers)
    try:
        return urllib.request.urlopen(req, timeout=10).status
    except urllib.error.HTTPError as err:
        return err.code


def test_the_websocket_and_the_page_accept_only_this_servers_host_and_origin(server):
    port = server.port
    own = [None, f"http://127.0.0.1:{port}", f"http://localhost:{port}", f"http://[::1]:{port}"]
    for origin in own:
        assert _ws(server, origin=origin), origin
    assert _ws(server, host="localhost") and _ws(server, host="[::1]")  # an SSH tunnel to 127.0.0.1 is still 127.0.0.1
    assert server.refused == 0
    foreign = ["http://evil.example", f"http://evil.example:{port}", f"http://127.0.0.1:{port + 1}", f"https://127.0.0.1:{port}", "null",
               f"http://127.0.0.1:{port}@evil.example"]
    for origin in foreign:
        assert not _ws(server, origin=origin), origin
    assert not _ws(server, host="evil.example")  # DNS rebinding: a name of the attacker's that resolves to 127.0.0.1
    assert not _ws(server, host="127.0.0.1.evil.example")
    assert server.refused == len(foreign) + 2
    assert _get(server, {}) == 200 and _get(server, {"Origin": f"http://127.0.0.1:{port}"}) == 200
    assert _get(server, {"Host": f"evil.example:{port}"}) == 403 and _get(server, {"Origin": "http://evil.example"}) == 403
    assert _get(server, {"Host": "127.0.0.1"}) == 403  # another port (80)
    assert server.refused == len(foreign) + 5


# --- found on the way: messages that closed the connection instead of being refused ------------
def test_hostile_messages_over_the_socket_are_refused_and_the_connection_survives():
    from websockets.sync.client import connect

    console = Console(ConsoleConfig(port=0), bounds=ActionBounds.box(-1.0, 1.0, 4)).start()
    try:
        token, port = console.server.token, console.server.port
        with connect(f"ws://127.0.0.1:{port}/ws?token={token}", open_timeout=10, close_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=10))["type"] == "hello"
            for raw in ["[" * 2000 + "]" * 2000, b"\x00\x01binary", json.dumps({"type": [0] * 500, "token": token})]:
                ws.send(raw)
                reply = json.loads(ws.recv(timeout=10))
                while reply["type"] != "refused":
                    reply = json.loads(ws.recv(timeout=10))
                assert len(reply["reason"]) < 300
            ws.send(json.dumps({"type": "device", "action": GOOD, "takeover": True, "token": token}))  # the same connection still works
            deadline = threading.Event()
            for _ in range(500):
                if console.server.accepted == 1 or deadline.wait(0.02):
                    break
        assert console.server.refused == 3 and console.server.accepted == 1
        assert console.operator.act(torch.zeros(1, 39)).tolist() == [GOOD] and console.operator.in_control
    finally:
        console.close()
