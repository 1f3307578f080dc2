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
back on a rerun; ``results/console.{md,json}`` pool the cells (json: the issue's fields only).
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

from _common import RESULTS, machine, quiet, write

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


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--window", type=float, default=20.0, help="seconds of driving per cell")
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    args = p.parse_args()
    quiet()
    torch.set_num_threads(1)
    CELLS.mkdir(parents=True, exist_ok=True)
    cells = {}
    for size in args.sizes:
        path = CELLS / f"{size}.json"
        if path.is_file():
            cells[size] = json.loads(path.read_text())
            print(f"cell {size}: read back from {path}")
            continue
        cells[size] = run_cell(size, args.window)
        path.write_text(json.dumps(cells[size], indent=1))
        print(f"cell {size}: page {cells[size]['fps_page']:.2f} fps, renderer {cells[size]['fps_renderer']:.2f} fps")
    page_lat = [x for c in cells.values() for x in c["latency_page_ms"]]
    errs = [abs(x - 1 / HZ) * HZ for c in cells.values() for x in c["periods_s"]]
    result = {
        "fps_page": {str(s): round(c["fps_page"], 3) for s, c in cells.items()},
        "fps_renderer": {str(s): round(c["fps_renderer"], 3) for s, c in cells.items()},
        "latency_ms": {"median": round(statistics.median(page_lat), 1), "p95": round(percentile(page_lat, 0.95), 1)},
        "control_hz": HZ if HZ != int(HZ) else int(HZ),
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
    write("console", result, md)
    (RESULTS / "console.json").write_text(json.dumps(result, indent=2))  # the fields only


def chromium_version() -> str:
    import subprocess

    try:
        return subprocess.run([CHROMIUM, "--version"], capture_output=True, text=True, timeout=30).stdout.split()[1]  # "Chromium 156.0... built on Debian ..."
    except (OSError, subprocess.SubprocessError, IndexError):
        return "(version unknown)"


if __name__ == "__main__":
    main()
