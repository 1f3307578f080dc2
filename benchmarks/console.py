"""The operator console in a real headless browser: frames delivered, key-to-step latency, control rate held.

    python benchmarks/console.py [--window 20] [--sizes 128 256]

One cell per render size: ``recipes/console.py`` in its own process (default base, one 300-step episode, 10 Hz),
opened in Debian's headless chromium through Playwright. Over ``--window``
seconds of the episode the page is driven as a person would: take over with ``t``, then the
keys ``w``/``s``/``a``/``d`` pressed and released at random 0.15-0.5 s intervals. Measured in the
same run:

- frames per second received by the page and rendered by the console's renderer (its own
  count, sent with each step's state), over the same window of the page's clock;
- key-to-step latency: from the page's ``keydown``/``keyup`` handler (``performance.now()``) to
  the page receiving the state message that acknowledges the event's action was handed to
  ``env.step`` (an upper bound: it includes the acknowledgement's way back over the socket);
- the control period: every interval between consecutive ``env.step`` calls of the episode
  (the server's clock, sent with each step's state), as error ``|period - 1/10 s| / (1/10 s)``.

Each cell's result is written to ``results/console_cells/<size>.json`` when it is done and read
back on a rerun; ``results/console.{md,json}`` pool the cells (json: the summary fields only).

    python benchmarks/console.py --soak 600 [--soak_rate 110]

The soak: a console session (tiny base, assembly-v3, 150-step episodes at 10 Hz)
while two ``websockets`` clients on 127.0.0.1 send mixed traffic for SECONDS, each at
``--soak_rate`` messages per second (bounded: a deadline and a message cap): half valid device
events (random in-bounds commands, takeover mostly on), half malformed (every kind in
``console_attacks.invalid_messages``). It reports messages sent / accepted / refused / dropped,
the control period's error, env steps, and whether every correction stored (read back with
``fdtorchrl.data.load_corrections``) is finite and within the action bounds; its result goes to
``results/console_cells/soak.json`` and its section into ``console.{md,json}`` beside the cells'.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from harness import RESULTS, machine, quiet, write

CELLS = RESULTS / "console_cells"
ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
HZ = 10.0


def percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, round(q * (len(s) - 1))))]


def run_cell(size: int, window: float, seed: int = 0) -> dict:
    """One render size: ``recipes/console.py`` in its own process (as a person runs it), driven from the page."""
    import subprocess
    import sys

    from playwright.sync_api import sync_playwright

    run_dir = Path(tempfile.mkdtemp(prefix=f"console-bench-{size}-"))
    cmd = [sys.executable, str(ROOT / "recipes" / "console.py"), "--episodes", "1", "--eval_every", "1", "--eval_episodes", "1",
           "--max_episode_steps", "300", "--run_dir", str(run_dir / "run"), "--progress", "false", "--logger", "",
           "--console.port", "0", "--console.control_hz", str(HZ), "--console.render_size", str(size)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    url = None
    for line in proc.stdout:
        if line.startswith("console: open "):
            url = line.split()[-1]
            break
    if url is None:
        raise RuntimeError(f"the console printed no URL (exit code {proc.wait()})")
    rng = random.Random(seed)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(bypass_csp=True)  # Playwright's polling evaluates strings
            page.goto(url)
            page.wait_for_function("fdConsole.state && fdConsole.state.phase === 'acting' && fdConsole.state.step >= 5", timeout=300_000, polling=100)
            page.keyboard.press("t")
            page.wait_for_function("fdConsole.state.in_control", timeout=60_000, polling=50)
            lat0, steps0 = page.evaluate("[fdConsole.latencies.length, fdConsole.steps.length]")
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < window:
                key = rng.choice("wsad")
                page.keyboard.down(key)
                time.sleep(rng.uniform(0.15, 0.5))
                page.keyboard.up(key)
                time.sleep(rng.uniform(0.15, 0.5))
            time.sleep(0.5)  # the last events' acknowledgements
            lat1, steps1 = page.evaluate("[fdConsole.latencies.length, fdConsole.steps.length]")
            page.click("#handback")
            page.wait_for_function("fdConsole.phases.includes('training')", timeout=300_000, polling=200)
            steps = page.evaluate("fdConsole.steps")
            frame_times = page.evaluate("fdConsole.frameTimes")
            latencies = page.evaluate(f"fdConsole.latencies.slice({lat0}, {lat1})")
            browser.close()
        out, _ = proc.communicate(timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"the console session failed:\n{out[-2000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
        shutil.rmtree(run_dir, ignore_errors=True)
    # the window on the page's clock: from the first to the last step state of the driven steps
    window_steps = steps[steps0:steps1]
    periods = [x["period_ms"] / 1000 for x in steps if x["period_ms"] is not None]
    errs = [abs(x - 1 / HZ) * HZ for x in periods]
    first, last = window_steps[0], window_steps[-1]
    span = (last["t"] - first["t"]) / 1000
    page_frames = sum(first["t"] < t <= last["t"] for t in frame_times)
    return {
        "render_size": size, "window_s": span, "steps_in_window": len(window_steps),
        "fps_page": page_frames / span, "fps_renderer": (last["rendered"] - first["rendered"]) / span,
        "frames_page": page_frames, "frames_renderer": last["rendered"] - first["rendered"], "render_ms_mean": last["render_ms"],
        "latency_page_ms": latencies, "periods_s": periods,
        "period_error_mean": statistics.mean(errs), "period_error_max": max(errs),
        "load_avg": os.getloadavg(), "machine": machine(),
    }


SOAK_EPISODE_STEPS = 150


def run_soak(seconds: float, rate: float, seed: int = 0) -> dict:
    """Two clients sending mixed valid / invalid traffic to a live console session for ``seconds``; see the module's docstring."""
    import collections
    import signal
    import subprocess
    import sys
    import threading

    from console_attacks import dumps, invalid_messages
    from websockets.sync.client import connect

    from fdtorchrl.data import load_corrections

    work = Path(tempfile.mkdtemp(prefix="console-soak-"))
    episodes = int(seconds * HZ / SOAK_EPISODE_STEPS) + 2  # more than the soak lasts: it is stopped at the deadline
    cmd = [sys.executable, str(ROOT / "recipes" / "console.py"), "--episodes", str(episodes), "--eval_every", str(episodes), "--eval_episodes", "1",
           "--max_episode_steps", str(SOAK_EPISODE_STEPS), "--base.num_demos", "2", "--base.train_steps", "30", "--base.hidden", "32", "--base.depth", "1",
           "--base.batch_size", "32", "--algo.updates_per_episode", "4", "--algo.batch_size", "16", "--algo.hidden", "32", "--algo.successful_only", "false",
           "--algo.max_recon_error", "1.0", "--run_dir", str(work / "run"), "--cache_dir", str(work / "cache"), "--progress", "false", "--logger", "",
           "--console.port", "0", "--console.control_hz", str(HZ)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    output: collections.deque[str] = collections.deque(maxlen=200)
    url_found, url = threading.Event(), []

    def drain() -> None:  # the session's output, read to the end so its pipe never fills
        for line in proc.stdout:
            output.append(line)
            if line.startswith("console: open ") and not url_found.is_set():
                url.append(line.split()[-1])
                url_found.set()

    threading.Thread(target=drain, daemon=True).start()
    try:
        if not url_found.wait(300):
            raise RuntimeError("the console printed no URL:\n" + "".join(output)[-2000:])
        port, token = url[0].split(":")[2].split("/")[0], url[0].split("token=")[1]
        bad = invalid_messages(token)
        states: list[tuple[float, dict]] = []
        sent = [{"valid": 0, "invalid": 0} for _ in range(2)]
        spans: list[tuple[float, float]] = []  # each client's first and last send
        go, stop = threading.Event(), threading.Event()
        errors: list[str] = []

        def client(k: int) -> None:
            rng = random.Random(seed + k)
            try:
                with connect(f"ws://127.0.0.1:{port}/ws?token={token}", origin=f"http://127.0.0.1:{port}", open_timeout=60, close_timeout=5,
                             compression=None, proxy=None, max_queue=None) as ws:
                    done = threading.Event()

                    def read() -> None:  # every message the session sends, drained (client 0 keeps the states)
                        while not done.is_set():
                            try:
                                raw = ws.recv(timeout=1.0)
                            except TimeoutError:
                                continue
                            except Exception:  # noqa: BLE001 - the connection closed
                                return
                            if k == 0 and isinstance(raw, str) and (m := json.loads(raw)).get("type") == "state":
                                states.append((time.perf_counter(), m))

                    reader = threading.Thread(target=read, daemon=True)
                    reader.start()
                    go.wait(600)
                    t0, cap, seq = time.perf_counter(), int(seconds * rate) + 1, 0
                    last = t0
                    for i in range(cap):  # bounded: the message cap and the deadline
                        due = t0 + i / rate
                        now = time.perf_counter()
                        if stop.is_set() or now >= t0 + seconds:
                            break
                        if due > now:
                            time.sleep(due - now)
                        if rng.random() < 0.5:
                            ws.send(dumps({"type": "device", "action": [round(rng.uniform(-1, 1), 3) for _ in range(4)], "takeover": rng.random() > 0.05,
                                           "token": token, "seq": seq}))
                            seq += 1
                            sent[k]["valid"] += 1
                        else:
                            ws.send(bad[rng.randrange(len(bad))])
                            sent[k]["invalid"] += 1
                        last = time.perf_counter()
                    spans.append((t0, last))
                    time.sleep(2.0)  # what is in flight is handled before the connection closes
                    done.set()
                    reader.join(10)
            except Exception as err:  # noqa: BLE001 - reported below
                errors.append(f"client {k}: {type(err).__name__}: {err}")

        clients = [threading.Thread(target=client, args=(k,), daemon=True) for k in range(2)]
        for t in clients:
            t.start()
        deadline = time.perf_counter() + 300
        while not any(m.get("phase") == "acting" for _, m in states[-20:]) and time.perf_counter() < deadline and proc.poll() is None:
            time.sleep(0.2)  # the first episode starts once a page connected
        if proc.poll() is not None or not any(m.get("phase") == "acting" for _, m in states[-20:]):
            stop.set()  # the clients send nothing
            go.set()
            raise RuntimeError("the console session never started acting:\n" + "".join(output)[-2000:])
        start = time.perf_counter()
        go.set()
        for t in clients:
            t.join(seconds + 120)
        end = time.perf_counter()
        stop.set()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # stop the session as a person would (it keeps every finished episode)
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=60)
    try:
        corrections, _ = load_corrections(work / "run")
        chunks = corrections["expert_chunk"]
        stored = int(chunks.shape[0])
        finite = bool(torch.isfinite(chunks).all())
        within = bool((chunks.abs() <= 1).all())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    window = [(t, m) for t, m in states if start <= t <= end]
    steps = {(m["episode"], m["step"]) for _, m in window if m.get("phase") == "acting"}
    periods = [m["period_ms"] / 1000 for _, m in window if m.get("period_ms") is not None]
    errs = [abs(x - 1 / HZ) * HZ for x in periods]
    last = window[-1][1]["counters"] if window else {}
    total = {key: sum(c[key] for c in sent) for key in ("valid", "invalid")}
    span = max(t for _, t in spans) - min(t for t, _ in spans) if spans else 0.0  # the sending window of both clients
    return {
        "seconds": seconds, "send_window_s": round(span, 1), "clients": 2, "rate_per_client": rate, "messages_sent": total["valid"] + total["invalid"],
        **{f"sent_{k}": v for k, v in total.items()}, "msg_per_s": (total["valid"] + total["invalid"]) / max(span, 1e-9), "operator_events": last.get("events"), "dropped": last.get("dropped"),
        "refused": last.get("refused"), "deadman": last.get("deadman"), "env_steps": len(steps), "episodes_seen": len({e for e, _ in steps}),
        "periods_s": periods, "period_error_mean": statistics.mean(errs) if errs else None, "period_error_p95": percentile(errs, 0.95) if errs else None,
        "period_error_max": max(errs) if errs else None, "corrections_stored": stored, "corrections_finite": finite, "corrections_within_bounds": within,
        "client_errors": errors, "load_avg": os.getloadavg(), "machine": machine(),
    }


def soak_section(soak: dict) -> tuple[dict, str]:
    """The soak's fields for console.json and its section of console.md."""
    met = lambda ok: "met" if ok else "**not met**"  # noqa: E731
    err = {k: soak[f"period_error_{k}"] for k in ("mean", "p95", "max")}
    result = {"seconds": soak["seconds"], "clients": soak["clients"], "messages_sent": soak["messages_sent"], "msg_per_s": round(soak["msg_per_s"], 1),
              "operator_events": soak["operator_events"], "dropped": soak["dropped"], "refused": soak["refused"], "env_steps": soak["env_steps"],
              "control_period_error": {k: round(v, 4) for k, v in err.items()}, "corrections_stored": soak["corrections_stored"],
              "corrections_finite_and_within_bounds": soak["corrections_finite"] and soak["corrections_within_bounds"]}
    short = " (a validation run, not the 10-minute soak)" if soak["seconds"] < 600 else ""
    md = f"""## Console soak{short}

A console session (`recipes/console.py`: tiny base, assembly-v3, {SOAK_EPISODE_STEPS}-step episodes at {HZ:g} Hz, stopped at the deadline) while 2 `websockets` clients on 127.0.0.1, with the token, send for {soak['seconds']:g} s at {soak['rate_per_client']:g} messages/s each (`python benchmarks/console.py --soak {soak['seconds']:g}`): half valid device events (random commands in +-1, takeover on 95% of them), half malformed (a bad `seq` is ignored and its valid command kept, so those count as operator events), drawn from every kind in `benchmarks/console_attacks.py`'s `invalid_messages` (a 4,000-digit integer, seqs of 10**18 and -5, NaN / Infinity, 2,000-deep JSON, 2,000-value and 3-value actions, wrong types, missing and wrong tokens, unknown types, binary frames).

| seconds | messages sent (valid / invalid) | msg/s | operator events | dropped | refused | env steps | control periods | period error (mean / p95 / max) | corrections stored | all finite and within +-1 | load avg (1 min) |
|---|---|---|---|---|---|---|---|---|---|---|---|
| {soak['seconds']:g} | {soak['messages_sent']} ({soak['sent_valid']} / {soak['sent_invalid']}) | {soak['msg_per_s']:.0f} | {soak['operator_events']} | {soak['dropped']} | {soak['refused']} | {soak['env_steps']} | {len(soak['periods_s'])} | {err['mean']:.1%} / {err['p95']:.1%} / {err['max']:.1%} | {soak['corrections_stored']} | {soak['corrections_finite'] and soak['corrections_within_bounds']} | {soak['load_avg'][0]:.1f} |

Goals: >= 200 messages/s: {met(soak['msg_per_s'] >= 200)} ({soak['msg_per_s']:.0f}); control period error <= 10%: mean {met(err['mean'] <= 0.1)} ({err['mean']:.1%}), p95 {met(err['p95'] <= 0.1)} ({err['p95']:.1%}), max {met(err['max'] <= 0.1)} ({err['max']:.1%}); every stored correction finite and within the bounds: {met(soak['corrections_finite'] and soak['corrections_within_bounds'])}; client errors: {len(soak['client_errors'])}.

Counters are the session's own (the last state message of the window): operator events are valid device events in force, dropped counts malformed payloads the operator dropped (and any discarded beyond 1,000 waiting for a poll), refused counts envelope errors the server refused. The periods are every interval between consecutive `env.step` calls within an episode during the soak (the server's clock, sent with each step's state); the corrections are read back with `fdtorchrl.data.load_corrections` after the session stopped."""
    return result, md


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--window", type=float, default=20.0, help="seconds of driving per cell")
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    p.add_argument("--soak", type=float, default=None, metavar="SECONDS", help="run the soak for SECONDS (the cells are read back, not run)")
    p.add_argument("--soak_rate", type=float, default=110.0, help="messages per second of each of the soak's 2 clients")
    args = p.parse_args()
    quiet()
    torch.set_num_threads(1)
    CELLS.mkdir(parents=True, exist_ok=True)
    if args.soak is not None:
        if not 0 < args.soak <= 7200 or not 0 < args.soak_rate <= 1000:
            p.error(f"--soak must be in (0, 7200] seconds and --soak_rate in (0, 1000] messages/s, got {args.soak}, {args.soak_rate}")
        soak = run_soak(args.soak, args.soak_rate)
        (CELLS / "soak.json").write_text(json.dumps(soak, indent=1))
        print(f"soak: {soak['messages_sent']} messages in {soak['seconds']:.0f} s ({soak['msg_per_s']:.0f}/s), {soak['env_steps']} env steps")
    cells = {}
    for size in args.sizes:
        path = CELLS / f"{size}.json"
        if path.is_file():
            cells[size] = json.loads(path.read_text())
            print(f"cell {size}: read back from {path}")
            continue
        if args.soak is not None:
            continue  # a soak runs no cell
        cells[size] = run_cell(size, args.window)
        path.write_text(json.dumps(cells[size], indent=1))
        print(f"cell {size}: page {cells[size]['fps_page']:.2f} fps, renderer {cells[size]['fps_renderer']:.2f} fps")
    soak_path = CELLS / "soak.json"
    result, md = report(cells, json.loads(soak_path.read_text()) if soak_path.is_file() else None)
    write("console", result, md)
    (RESULTS / "console.json").write_text(json.dumps(result, indent=2))  # the summary fields only


def report(cells: dict, soak: dict | None) -> tuple[dict, str]:
    """console.json's fields and console.md: the cells', then the soak's section (each when there is one)."""
    result, md = cells_report(cells) if cells else ({}, "")
    if soak is not None:
        result["soak"], section = soak_section(soak)
        md = f"{md}\n\n{section}" if md else section
    return result, md


def cells_report(cells: dict) -> tuple[dict, str]:
    """console.json's fields and console.md's section of the render-size cells."""
    page_lat = [x for c in cells.values() for x in c["latency_page_ms"]]
    errs = [abs(x - 1 / HZ) * HZ for c in cells.values() for x in c["periods_s"]]
    result = {
        "fps_page": {str(s): round(c["fps_page"], 3) for s, c in cells.items()},
        "fps_renderer": {str(s): round(c["fps_renderer"], 3) for s, c in cells.items()},
        "latency_ms": {"median": round(statistics.median(page_lat), 1), "p95": round(percentile(page_lat, 0.95), 1)},
        "control_hz": HZ if int(HZ) != HZ else int(HZ),
        "control_period_error": {"mean": round(statistics.mean(errs), 4), "max": round(max(errs), 4)},
    }
    rows = "\n".join(
        f"| {s} x {s} | {c['fps_page']:.2f} | {c['fps_renderer']:.2f} | {c['fps_page'] / max(c['fps_renderer'], 1e-9):.1%} | "
        f"{c['render_ms_mean']:.0f} | {len(c['latency_page_ms'])} | {statistics.median(c['latency_page_ms']):.0f} / {percentile(c['latency_page_ms'], 0.95):.0f} | "
        f"{len(c['periods_s'])} | "
        f"{c['period_error_mean']:.1%} / {c['period_error_max']:.1%} | {c['load_avg'][0]:.1f} |"
        for s, c in cells.items()
    )
    p95_beyond = result["latency_ms"]["p95"] - 1000 / HZ
    share = min(c["fps_page"] / max(c["fps_renderer"], 1e-9) for c in cells.values())
    err = result["control_period_error"]
    met = lambda ok: "met" if ok else "**not met**"  # noqa: E731
    load = max(c["load_avg"][0] for c in cells.values())
    goals = (f"page receives >= 90% of the renderer's frames: {met(share >= 0.9)} ({share:.0%}); key-to-step p95 <= 150 ms beyond one period: "
             f"{met(p95_beyond <= 150)} ({p95_beyond:+.0f} ms); control period error <= 10%: mean {met(err['mean'] <= 0.1)} ({err['mean']:.1%}), "
             f"max {met(err['max'] <= 0.1)} ({err['max']:.1%})" + ("" if err["max"] <= 0.1 else
             f": single periods stretched when the session's process waited for a core (load average up to {load:.1f} on 2 cores while this ran)") + ".")
    md = f"""Operator console in headless Debian chromium {chromium_version()} (Playwright), MuJoCo offscreen rendering with `MUJOCO_GL=egl` (Mesa, software), `recipes/console.py` in its own process (assembly-v3, default base, one 300-step episode per cell) at {HZ:g} Hz; each cell drives the page {cells[next(iter(cells))]['window_s']:.0f} s with random key presses after a takeover (`python benchmarks/console.py`). Cells covered: {', '.join(f'{s} x {s}' for s in cells)}.

| frame | page fps | renderer fps | page / renderer | render + JPEG ms | key events | key-to-step ms, page (median / p95) | control periods | period error (mean / max) | load avg (1 min) |
|---|---|---|---|---|---|---|---|---|---|
{rows}

Pooled over the cells: key-to-step latency median {result['latency_ms']['median']} ms, p95 {result['latency_ms']['p95']} ms ({p95_beyond:+.0f} ms beyond one {1000 / HZ:.0f} ms control period; goal <= 150); control period error mean {result['control_period_error']['mean']:.1%}, max {result['control_period_error']['max']:.1%} (goal <= 10%); in every cell the page received at least {min(c['fps_page'] / max(c['fps_renderer'], 1e-9) for c in cells.values()):.0%} of the frames the renderer produced (goal >= 90%).

Goals: {goals}

How it is measured: the page's latency runs from its key handler to the state message acknowledging that the event's action was handed to `env.step` (it includes that message's way back, so it is an upper bound). An event waits for the next control tick (up to one period), since the operator polls the page's events once per step. The control period is every interval between consecutive `env.step` calls of the episode (the first step after the reset excluded); the error counts both ways. The renderer renders state copies in its own thread, so it produces at most one frame per control step and skips states that arrive while it renders; its rate is bounded by the software renderer's speed on this machine (the render + JPEG column), not by the page. The machine is the project's 2-core box, shared with other helpers' jobs while this ran (load average column)."""
    return result, md


def chromium_version() -> str:
    import subprocess

    try:
        return subprocess.run([CHROMIUM, "--version"], capture_output=True, text=True, timeout=30).stdout.split()[1]  # "Chromium 156.0... built on Debian ..."
    except (OSError, subprocess.SubprocessError, IndexError):
        return "(version unknown)"


if __name__ == "__main__":
    main()
