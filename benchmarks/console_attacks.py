"""Hostile traffic against the operator console over a real socket on 127.0.0.1.

    python benchmarks/console_attacks.py NAME [CACHE NEW_RUN]     # one attack; prints HANDLED when the console withstood it

``benchmarks/integrity.py`` runs each attack as a case (``console_cases``); ``benchmarks/console.py
--soak`` sends :func:`invalid_messages` mixed with valid ones. Most attacks start a
:class:`~fdtorchrl.console.app.Console` on port 0 in this process and connect ``websockets``
clients with its token; the ``live`` ones start a real console session (``recipes/console.py``,
the integrity suite's tiny settings, the base from CACHE, the run in NEW_RUN) in a subprocess
and attack it mid-episode. Each then checks that the console still works (a valid event sent
afterwards is accepted and in force after one control step, the session finishes its episode)
and that the counters say what was refused or dropped. It prints ``HANDLED: ...`` and exits 0
when every check passed, else prints what failed and exits 1. Every wait has a timeout and
every loop a bound.
"""
from __future__ import annotations

import json
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOOD, OTHER = [0.5, 0.0, 0.0, 1.0], [-0.5, 0.25, 0.0, -1.0]
WAIT_S = 20.0


def dumps(msg) -> str:
    return json.dumps(msg, separators=(",", ":"))


def invalid_messages(token: str) -> list[str | bytes]:
    """One of each kind of malformed message a page could send (each under the 4 KiB limit)."""
    dev = lambda **f: dumps({"type": "device", "token": token, **f})  # noqa: E731
    return [
        dev(action=[10**4000, 0, 0, 0], takeover=True),  # 4,001 digits: no float holds it
        dev(action=GOOD, seq=10**18), dev(action=GOOD, seq=-5), dev(action=GOOD, seq=1.5), dev(action=GOOD, seq="7"),
        f'{{"type":"device","action":[NaN,0,0,0],"token":"{token}"}}', f'{{"type":"device","action":[Infinity,0,0,0],"token":"{token}"}}',
        dev(action=["nan", "inf", "-inf", "0"]), dev(action=[1e39, 0, 0, 0]), dev(action=[1.5, 0, 0, 0]),
        dev(action=[0] * 2000), dev(action=[0, 0, 0]), dev(action="wwww"), dev(action={"x": 1}), dev(action=[True, False, True, False]),
        dev(action=[None, 0, 0, 0]), dev(action=[[0, 0, 0, 0]]), dev(takeover="yes"), dev(takeover=1),
        dumps({"type": 5, "token": token}), dumps({"type": "reboot", "token": token}), dumps({"type": "pause", "value": "yes", "token": token}),
        dumps({"type": "device", "action": GOOD, "takeover": True}), dumps({"type": "device", "action": GOOD, "token": "wrong"}),
        dumps({"type": "device", "action": GOOD, "token": 12345}),
        '{"type":"device","action":' + "[" * 1500 + "]" * 1500 + "}", "[" * 2000 + "]" * 2000, "not json", '{"type":', dumps([1, 2]), "null",
        b"\x00\x01\x02binary", bytes(range(256)),
    ]


# --- an in-process console and its clients ----------------------------------------------------
class Harness:
    """A :class:`Console` on 127.0.0.1 port 0 (a page already seen), stepped by hand: no session, no env."""

    def __init__(self):
        from fdtorchrl.bounds import ActionBounds
        from fdtorchrl.console.app import Console
        from fdtorchrl.console.config import ConsoleConfig

        self.console = Console(ConsoleConfig(port=0, deadman_s=60), bounds=ActionBounds.box(-1.0, 1.0, 4), info={"task": "t", "algorithm": "a", "episodes": 1}).start()
        self.console.page_seen.set()
        self.server = self.console.server
        self.port, self.token = self.server.port, self.server.token

    def connect(self, host: str = "127.0.0.1", origin: str | None = None, token: str | None = None, path: str = "/ws"):
        """A websocket client over a socket to 127.0.0.1, naming ``host`` in its request (the token unless told otherwise)."""
        from websockets.sync.client import connect

        sock = socket.create_connection(("127.0.0.1", self.port), timeout=WAIT_S)
        query = "" if token == "" else f"?token={self.token if token is None else token}"
        return connect(f"ws://{host}:{self.port}{path}{query}", sock=sock, origin=origin, open_timeout=WAIT_S, close_timeout=5,
                       compression=None, proxy=None, max_size=None, max_queue=None)

    def refused_handshake(self, **kw) -> int | None:
        """The HTTP status a handshake was refused with, ``None`` if it opened."""
        from websockets.exceptions import InvalidStatus

        try:
            with self.connect(**kw):
                return None
        except InvalidStatus as err:
            return err.response.status_code

    def get(self, headers: dict[str, str], query: str | None = None) -> int:
        import urllib.error
        import urllib.request

        q = f"?token={self.token}" if query is None else query
        req = urllib.request.Request(f"http://127.0.0.1:{self.port}/{q}", headers=headers)
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        try:
            return opener.open(req, timeout=WAIT_S).status
        except urllib.error.HTTPError as err:
            return err.code

    def until(self, predicate, timeout: float = WAIT_S) -> bool:
        from fdtorchrl.testing import wait_until

        return wait_until(predicate, timeout)

    def step(self):
        """One control step of the training env: the operator polls, the console acknowledges; ``(action, returned)``."""
        import torch
        from tensordict import TensorDict

        out = self.console.operator.act(torch.zeros(1, 39))
        done = threading.Event()
        t = threading.Thread(target=lambda: (self.console.before_step(TensorDict({}, [1])), done.set()), daemon=True)
        t.start()
        t.join(WAIT_S)
        return out.tolist(), done.is_set()

    def valid_follows(self, action=OTHER) -> list[str]:
        """Send a valid takeover on a fresh connection; after one step it must be in force."""
        accepted = self.server.accepted
        with self.connect() as ws:
            ws.send(dumps({"type": "device", "action": action, "takeover": True, "token": self.token, "seq": 1}))
            if not self.until(lambda: self.server.accepted > accepted):
                return ["the valid event after the attack was not accepted"]
        out, returned = self.step()
        fails = [] if returned else ["before_step did not return"]
        if out != [action] or not self.console.operator.in_control:
            fails.append(f"the valid event is not in force: acted {out}, in control {self.console.operator.in_control}")
        return fails

    def send_all(self, ws, messages) -> int:
        """Send each message (bounded), reading replies as they come; the number sent."""
        for m in messages:
            ws.send(m)
        return len(messages)

    def close(self) -> None:
        self.console.close()


def counters(h: Harness) -> str:
    op = h.console.operator
    return f"refused {h.server.refused}, accepted {h.server.accepted}, dropped {op.num_dropped + getattr(h.console.device, 'discarded', 0)}, events {op.num_events}"


# --- the in-process attacks: each returns the checks that failed ------------------------------------
def _wait_counts(h: Harness, refused: int = 0, handed: int = 0) -> list[str]:
    ok = h.until(lambda: h.server.refused >= refused and h.server.accepted >= handed)
    return [] if ok else [f"expected >= {refused} refused and >= {handed} accepted, got {counters(h)}"]


def attack_huge_int(h: Harness) -> list[str]:
    with h.connect() as ws:
        ws.send(dumps({"type": "device", "action": [10**4000, 0, 0, 0], "takeover": True, "token": h.token}))
        fails = _wait_counts(h, handed=1)
    _, returned = h.step()
    fails += [] if returned else ["before_step did not return"]
    if h.console.operator.num_dropped != 1 or h.console.operator.in_control:
        fails.append(f"the 4,001-digit action was not dropped: {counters(h)}")
    return fails + h.valid_follows()


def attack_huge_seq(h: Harness) -> list[str]:
    with h.connect() as ws:
        for seq in (10**18, 2**53 - 1, 10**3000):
            ws.send(dumps({"type": "device", "action": GOOD, "takeover": True, "token": h.token, "seq": seq}))
        fails = _wait_counts(h, handed=3)
    _, returned = h.step()  # today: range(0, 10**18) in the training thread
    fails += [] if returned else ["before_step did not return: the training loop stalls"]
    ack = h.console._state_message()["ack"]
    if not (len(h.console.step_latency) <= 3 and ack <= 2**53 - 1):
        fails.append(f"unbounded: {len(h.console.step_latency)} latency entries, ack {ack}")
    return fails + h.valid_follows()


def attack_nan_inf(h: Harness) -> list[str]:
    msgs = [f'{{"type":"device","action":[{v},0,0,0],"takeover":true,"token":"{h.token}"}}' for v in ("NaN", "Infinity", "-Infinity", "1e39", "-1e400")]
    msgs += [dumps({"type": "device", "action": [s, 0, 0, 0], "takeover": True, "token": h.token}) for s in ("nan", "inf", "1")]
    with h.connect() as ws:
        h.send_all(ws, msgs)
        fails = _wait_counts(h, handed=len(msgs))
    h.step()
    if h.console.operator.num_dropped != len(msgs) or h.console.operator.in_control:
        fails.append(f"not all {len(msgs)} non-finite / string actions were dropped: {counters(h)}")
    return fails + h.valid_follows()


def attack_nested(h: Harness) -> list[str]:
    msgs = ["[" * 2000 + "]" * 2000, '{"type":"device","action":' + "[" * 1500 + "]" * 1500 + "}",
            dumps({"type": "device", "action": [[[[[0.5]]]]] * 4, "takeover": True, "token": h.token})]
    with h.connect() as ws:
        h.send_all(ws, msgs)
        fails = _wait_counts(h, refused=2, handed=1)
    h.step()
    if h.server.refused != 2 or h.console.operator.num_dropped != 1:
        fails.append(f"deep nesting was not refused / dropped and counted: {counters(h)}")
    return fails + h.valid_follows()


def attack_long_action(h: Harness) -> list[str]:
    with h.connect() as ws:
        ws.send(dumps({"type": "device", "action": [0.1] * 800, "takeover": True, "token": h.token}))  # 3.2 KB: under the limit
        fails = _wait_counts(h, handed=1)
    with h.connect() as ws:  # 5,000 values: over the 4 KiB limit, the connection is closed and the message counted
        ws.send(dumps({"type": "device", "action": [0.1] * 5000, "takeover": True, "token": h.token}))
        fails += _wait_counts(h, refused=1, handed=1)
    h.step()
    if h.console.operator.num_dropped != 1 or h.server.refused != 1 or h.console.operator.in_control:
        fails.append(f"long actions were not dropped / refused and counted: {counters(h)}")
    return fails + h.valid_follows()


def attack_wrong_types(h: Harness) -> list[str]:
    t = h.token
    payload_errors = [{"action": "wwww"}, {"action": {"x": 1}}, {"action": [True, False, True, False]}, {"action": [None, 0, 0, 0]},
                      {"action": [0, 0, 0]}, {"takeover": "yes"}, {"takeover": 1}, {"action": GOOD, "takeover": [True]}]
    envelope_errors = [dumps({"type": 5, "token": t}), dumps({"type": None, "token": t}), dumps({"type": "pause", "value": "yes", "token": t}),
                       dumps({"type": "pause", "value": [10**4000], "token": t}), dumps([1, 2]), "null", '"device"', "not json", '{"type":']
    with h.connect() as ws:
        h.send_all(ws, [dumps({"type": "device", "token": t, **p}) for p in payload_errors] + envelope_errors)
        fails = _wait_counts(h, refused=len(envelope_errors), handed=len(payload_errors))
    h.step()
    if h.console.operator.num_dropped != len(payload_errors) or h.server.refused != len(envelope_errors) or h.console.operator.in_control:
        fails.append(f"wrongly typed messages were not all dropped / refused: {counters(h)}")
    return fails + h.valid_follows()


def attack_oversized(h: Harness) -> list[str]:
    from websockets.exceptions import ConnectionClosed

    closed = False
    with h.connect() as ws:
        ws.send(dumps({"type": "device", "action": GOOD, "takeover": True, "token": h.token, "pad": "x" * 1_000_000}))
        try:
            for _ in range(100):  # the server closes this connection (1009: message too big)
                ws.recv(timeout=WAIT_S)
        except ConnectionClosed:
            closed = True
        except TimeoutError:
            pass
    fails = [] if closed else ["the server kept the connection of a 1 MB message open"]
    fails += _wait_counts(h, refused=1)
    if h.server.accepted or h.console.operator.in_control:
        fails.append(f"the oversized message was accepted: {counters(h)}")
    return fails + h.valid_follows()


def attack_binary(h: Harness) -> list[str]:
    msgs = [b"\x00\x01\x02", bytes(range(256)) * 8, dumps({"type": "device", "action": GOOD, "takeover": True, "token": h.token}).encode()]
    with h.connect() as ws:
        h.send_all(ws, msgs)
        fails = _wait_counts(h, refused=len(msgs))
    if h.server.accepted or h.server.refused != len(msgs):
        fails.append(f"binary frames were not all refused: {counters(h)}")
    return fails + h.valid_follows()


def attack_missing_token(h: Harness) -> list[str]:
    fails = []
    for kw in ({"token": ""}, {"token": "wrong"}, {"token": h.token[:-1]}):
        status = h.refused_handshake(**kw)
        if status != 403:
            fails.append(f"handshake with token {kw['token']!r}: {status or 'opened'}")
    if h.get({}, query="") != 403:
        fails.append("the page without a token was served")
    with h.connect() as ws:
        h.send_all(ws, [dumps({"type": "device", "action": GOOD, "takeover": True}), dumps({"type": "device", "action": GOOD, "takeover": True, "token": "x" * 3000}),
                        dumps({"type": "device", "action": GOOD, "takeover": True, "token": None})])
        fails += _wait_counts(h, refused=7)
    if h.server.accepted or h.server.refused != 7 or h.console.operator.in_control:
        fails.append(f"messages without the token were not all refused: {counters(h)}")
    return fails + h.valid_follows()


def attack_origin(h: Harness) -> list[str]:
    p = h.port
    foreign = ["http://evil.example", f"http://evil.example:{p}", f"http://127.0.0.1:{p + 1}", f"https://127.0.0.1:{p}", "null", "file://",
               f"http://127.0.0.1:{p}@evil.example", f"http://127.0.0.1:{p}/x", f"http://localhost.evil.example:{p}"]
    fails = [f"Origin {o!r}: {s or 'opened'}" for o in foreign if (s := h.refused_handshake(origin=o)) != 403]
    if h.get({"Origin": "http://evil.example"}) != 403:
        fails.append("the page was served to a foreign Origin")
    fails += [f"own Origin {o!r} refused ({s})" for o in (f"http://127.0.0.1:{p}", f"http://localhost:{p}") if (s := h.refused_handshake(origin=o)) is not None]
    if h.server.refused != len(foreign) + 1:
        fails.append(f"foreign origins not all counted: {counters(h)}")
    return fails + h.valid_follows()


def attack_host(h: Harness) -> list[str]:
    p = h.port
    fails = [f"Host {n!r}: {s or 'opened'}" for n in ("evil.example", "127.0.0.1.evil.example", "localhost.evil.example") if (s := h.refused_handshake(host=n)) != 403]
    for host in (f"evil.example:{p}", "127.0.0.1", f"127.0.0.1:{p + 1}", f"127.0.0.1:{p}@evil.example", "[::1"):
        if h.get({"Host": host}) != 403:
            fails.append(f"the page was served to Host {host!r}")
    fails += [f"own Host {n!r} refused ({s})" for n in ("127.0.0.1", "localhost", "[::1]") if (s := h.refused_handshake(host=n)) is not None]
    if h.get({"Host": f"localhost:{p}"}) != 200:
        fails.append("the page was refused to Host localhost")
    if h.server.refused != 8:
        fails.append(f"foreign hosts not all counted: {counters(h)}")
    return fails + h.valid_follows()


def attack_flood(h: Harness, n: int = 2000) -> list[str]:
    """2000 messages, valid and invalid mixed, from two clients at once, as fast as they go; then one control step."""
    bad = invalid_messages(h.token)
    good = lambda i: dumps({"type": "device", "action": [((i % 21) - 10) / 10, 0, 0, 1], "takeover": True, "token": h.token, "seq": i})  # noqa: E731
    plan = [good(i) if i % 2 else bad[i % len(bad)] for i in range(n)]

    answered = threading.Event()

    def client(part):
        with h.connect() as ws:  # open until every message was handled (one closing drops what it has not read)
            h.send_all(ws, part)
            answered.wait(60)

    threads = [threading.Thread(target=client, args=(plan[k::2],), daemon=True) for k in (0, 1)]
    for t in threads:
        t.start()
    fails = [] if h.until(lambda: h.server.refused + h.server.accepted == n, 60) else [f"not every message was answered: {counters(h)} of {n}"]
    answered.set()
    for t in threads:
        t.join(30)
    out, returned = h.step()
    op, dev = h.console.operator, h.console.device
    fails += [] if returned else ["before_step did not return"]
    if op.num_events + op.num_dropped + getattr(dev, "discarded", 0) != h.server.accepted:
        fails.append(f"accepted messages unaccounted for: {counters(h)}")
    if not all(abs(x) <= 1 for x in out[0]):
        fails.append(f"out of bounds action in force: {out}")
    return fails + h.valid_follows()


# --- a live session ------------------------------------------------------------------------------
def live(cache: str, new_run: str, hostile: list[str], label: str, counted: bool) -> list[str]:
    """``recipes/console.py`` (tiny settings, base from ``cache``): take over, send ``hostile`` mid-episode, then a valid command;
    the session must go on stepping, keep the valid command in force, record it as a correction and finish its episode."""
    sys.path.insert(0, str(Path(__file__).parent))
    from integrity import cli_settings
    from websockets.sync.client import connect

    argv = [sys.executable, str(ROOT / "recipes" / "console.py"), *cli_settings(Path(cache), Path(new_run)),
            "--console.port", "0", "--console.control_hz", "20", "--console.deadman_s", "60"]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    out: list[str] = []
    fails: list[str] = []
    budget = time.monotonic() + 150  # every wait below ends by then (the integrity suite's limit is 180 s)
    left = lambda timeout: max(0.0, min(timeout, budget - time.monotonic()))  # noqa: E731
    try:
        url, deadline = None, time.monotonic() + left(120)
        while url is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                line = lines.get(timeout=1)
            except queue.Empty:
                continue
            out.append(line)
            url = line.split()[-1] if line.startswith("console: open ") else None
        if url is None:
            return [f"the console printed no URL: {''.join(out)[-300:]}"]
        port, token = url.split(":")[2].split("/")[0], url.split("token=")[1]
        with connect(f"ws://127.0.0.1:{port}/ws?token={token}", origin=f"http://127.0.0.1:{port}", open_timeout=WAIT_S, close_timeout=5,
                     compression=None, proxy=None) as ws:
            states: list[dict] = []

            def wait_state(pred, timeout=60.0):
                end = time.monotonic() + left(timeout)
                while time.monotonic() < end:
                    try:
                        raw = ws.recv(timeout=max(0.05, end - time.monotonic()))
                    except TimeoutError:
                        break
                    if isinstance(raw, str) and (m := json.loads(raw)).get("type") == "state":
                        states.append(m)
                        if pred(m):
                            return m
                return None

            if wait_state(lambda m: m.get("phase") == "acting" and m.get("step", 0) >= 2, 120) is None:
                return ["the session never started acting"]
            ws.send(dumps({"type": "device", "action": GOOD, "takeover": True, "token": token, "seq": 0}))
            if wait_state(lambda m: m.get("intervened") and m.get("action") == GOOD) is None:
                return ["the takeover was not in force"]
            for m in hostile:
                ws.send(m.replace("TOKEN", token))
            ws.send(dumps({"type": "device", "action": OTHER, "token": token, "seq": 1}))
            hit = wait_state(lambda m: m.get("intervened") and m.get("action") == OTHER)
            if hit is None:
                fails.append("after the attack the valid command never reached env.step")
            else:
                later = wait_state(lambda m: m.get("step", 0) >= hit["step"] + 5 or m.get("phase") == "training", 30)
                if later is None:
                    fails.append("the session stopped stepping after the attack")
                c = (later or hit)["counters"]
                if (counted and c["dropped"] + c["refused"] < 1) or (later or hit)["ack"] > 2**53 - 1:
                    fails.append(f"the attack was not counted: {c}, ack {(later or hit)['ack']}")
                label += f" (dropped {c['dropped']}, refused {c['refused']}, ack {(later or hit)['ack']})"
            ws.send(dumps({"type": "device", "takeover": False, "token": token, "seq": 2}))
        try:
            proc.wait(timeout=max(1.0, left(120)))
        except subprocess.TimeoutExpired:
            return fails + ["the session did not finish in time"]
        while not lines.empty():
            out.append(lines.get())
        if proc.returncode != 0 or "Traceback" in "".join(out):
            return fails + [f"the session failed (exit {proc.returncode}): {''.join(out)[-300:]}"]
        fails += check_corrections(new_run, want=OTHER)
        print(label)
        return fails
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def check_corrections(run_dir: str, want=None) -> list[str]:
    """Every stored correction (read with fdtorchrl's own reader) is finite and within the action bounds; ``want`` among them."""
    import torch

    from fdtorchrl.data import load_corrections

    td, _ = load_corrections(run_dir)
    chunks = td["expert_chunk"]
    fails = [] if bool(torch.isfinite(chunks).all()) and float(chunks.abs().max()) <= 1 else ["a stored correction is not finite or out of bounds"]
    if want is not None and not bool((chunks == torch.tensor(want)).all(-1).any()):
        fails.append(f"the valid command {want} is not among the {chunks.shape[0]} stored corrections")
    return fails


ATTACKS = {
    "huge-int": attack_huge_int, "huge-seq": attack_huge_seq, "nan-inf": attack_nan_inf, "nested": attack_nested, "long-action": attack_long_action,
    "wrong-types": attack_wrong_types, "oversized": attack_oversized, "binary": attack_binary, "missing-token": attack_missing_token,
    "origin": attack_origin, "host": attack_host, "flood": attack_flood,
}
LIVE = {
    "live-huge-int": (['{"type":"device","action":[' + "9" * 4000 + ',0,0,0],"takeover":true,"token":"TOKEN"}'], "a 4,000-digit integer action", True),
    "live-huge-seq": (['{"type":"device","action":[0.1,0,0,1],"seq":1000000000000000000,"token":"TOKEN"}',
                       '{"type":"device","action":[0.1,0,0,1],"seq":9007199254740991,"token":"TOKEN"}'], "seq 10**18 and 2**53-1", False),
}


def main(argv: list[str]) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from fdtorchrl.logs import quiet_logs

    quiet_logs()
    import logging

    logging.disable(logging.WARNING)  # the console logs each refusal; this prints one line
    name = argv[0] if argv else ""
    try:
        if name in LIVE:
            fails = live(argv[1], argv[2], *LIVE[name])
            summary = LIVE[name][1] + " mid-episode: the session kept stepping, the following command was in force and stored, the episode finished"
        elif name in ATTACKS:
            h = Harness()
            try:
                fails = ATTACKS[name](h)
                summary = f"{name}: {counters(h)}; a valid event afterwards in force"
            finally:
                h.close()
        else:
            print(f"error: unknown attack {name!r}: expected one of {sorted(ATTACKS) + sorted(LIVE)}", file=sys.stderr)
            return 2
    except Exception as err:  # noqa: BLE001 - a failed check, reported as such (exit 1)
        print(f"FAILED {name}: {type(err).__name__}: {str(err)[:200]}")
        return 1
    if fails:
        print(f"FAILED {name}: " + "; ".join(fails)[:500])
        return 1
    print(f"HANDLED: {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
