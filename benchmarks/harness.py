"""The benchmarks' harness: cells, resuming, provenance and the results files.

A benchmark describes its cells and its table; this module does the rest:

* a **cell** is one unit of work with a key. :func:`cell` keeps its result as
  ``<runs>/cells/<key>.json`` and reads it back on a rerun; :func:`session` runs a main-job session
  or reads back a finished one with the same settings (its run directory is the cell).
* **provenance**: :func:`machine` (cores, CPU, torch, Python, platform, the git commit, the date).
  A cell kept from elsewhere says so in its ``origin``; :func:`sources` collects them, and a table
  whose cells come from more than one source says so in its first line.
* **results**: :func:`write` writes ``results/<name>.json`` (``machine`` plus the payload) and
  ``results/<name>.md``, rendered from that json alone by the benchmark's ``table(payload)``
  (or ``TABLES[name]``), so a committed table can be rendered again from its json:
  ``python benchmarks/harness.py check`` renders every one whose producer has a table and diffs it.
* **coverage**: :func:`coverage` is the line a partial table carries.
* ``--smoke`` (:func:`parse`): the benchmark's smallest settings, results under ``runs/smoke/``
  (the committed results stay as they are); ``--commit SHA``: the same command run from a git worktree
  of that commit (:func:`at_commit`), its cells and results in this checkout.
"""
from __future__ import annotations

import argparse
import dataclasses
import difflib
import importlib
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
OUT = Path(os.environ.get("FDTORCHRL_BENCH_RESULTS", RESULTS))  # where write() puts results: runs/smoke/results under --smoke
SMOKE = False  # --smoke: every session is shrunk by smoke_session()
NOT_RESULT_SETTINGS = ("run_dir", "progress", "logger", "persist")  # settings a finished run may differ in and still count
PRODUCERS = {"lerobot": "lerobot_bench"}  # results whose name does not start with their script's


# --- provenance ------------------------------------------------------------------------------------
def commit() -> str:
    """The checkout's commit (``+dirty`` when ``fdtorchrl/`` or a benchmark script has uncommitted changes), or ``unknown``."""
    git = ["git", "-C", str(ROOT)]
    try:
        sha = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True, timeout=30).stdout.strip()
        dirty = subprocess.run([*git, "status", "--porcelain", "--", "fdtorchrl", "benchmarks/*.py"], capture_output=True, text=True, check=True, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


def now() -> str:
    return time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())


def machine(threads: int | str | None = None) -> dict:
    """Where and from what a result ran; ``threads``: the torch threads its runs used, when not this process's."""
    return {
        "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads() if threads is None else threads,
        "python": platform.python_version(), "torch": torch.__version__, "platform": platform.platform(),
        "date": now(), "commit": commit(),
    }


def header(m: dict) -> str:
    commit_ = f", commit {m['commit']}" if "commit" in m else ""
    return f"Machine: {m['cores']} cores ({m['cpu']}), torch {m['torch']} ({m['torch_threads']} threads), Python {m['python']}, {m['date']}{commit_}."


def sources(payload) -> list[str]:
    """Where the cells anywhere in ``payload`` came from, with their counts: a cell kept from another run says so (its
    ``origin``, or the date it was ``kept_from``); beside such cells, a cell that records neither ran for this table, and
    cells that record only when they finished (``origin`` "finished DATE") count as one source."""
    found: dict[str, list[str]] = {}

    def walk(x):
        if isinstance(x, dict):
            for k, v in x.items():
                if k != "machine":
                    walk(v)
        elif isinstance(x, list):
            cells = [c for c in x if isinstance(c, dict)]
            if any("origin" in c or "kept_from" in c for c in cells):
                for c in cells:
                    o = c.get("origin") or (f"kept from {c['kept_from']}" if "kept_from" in c else "run for this table")
                    found.setdefault("finished" if o.startswith("finished ") else o, []).append(o.removeprefix("finished "))
            for v in x:
                walk(v)

    walk(payload)
    return [f"{len(v)} cells finished {min(v)} to {max(v)}" if k == "finished" else f"{len(v)} cells {k}" for k, v in found.items()]


def coverage(done: int, total: int, what: str = "cells") -> str:
    return f"**Coverage: {done} of {total} {what}**" if done < total else f"Coverage: {done} of {total} {what}"


def cell_threads(runs: Iterable[dict]) -> int | None:
    """The torch threads every one of ``runs`` (metrics, or cells that record ``torch_threads``) ran with, ``None`` if they differ."""
    threads = {m["torch_threads"] if "torch_threads" in m else m["settings"].get("torch_threads") for m in runs}
    return threads.pop() if len(threads) == 1 else None


# --- results ---------------------------------------------------------------------------------------
def table_of(name: str) -> Callable[[dict], str]:
    """The function that renders ``results/<name>.md`` from its json: its script's ``TABLES[name]`` or ``table``."""
    stems = [p.stem for p in HERE.glob("*.py") if name.startswith(p.stem)]
    module = PRODUCERS.get(name) or max(stems, key=len, default=None)
    if module is None:
        raise SystemExit(f"no benchmark in {HERE} writes results/{name}.*")
    mod = importlib.import_module(module)
    fn = getattr(mod, "TABLES", {}).get(name) or getattr(mod, "table", None)
    if fn is None:
        raise LookupError(f"benchmarks/{module}.py has no table() for {name}")
    return fn


def render(name: str, payload: dict) -> str:
    """``results/<name>.md`` of ``payload`` (a results json): the machine line, then the benchmark's table."""
    body = table_of(name)(payload)
    origins = sources(payload)
    m = payload["machine"] if isinstance(payload["machine"], dict) else payload["machine_details"]  # an older json: a summary string and the details
    first = header(m) + (f" Cells from {len(origins)} sources ({'; '.join(origins)})." if len(origins) > 1 else "")
    return f"{first}\n\n{body}\n"


def write(name: str, payload: dict, markdown: str | None = None, *, threads: int | str | None = None) -> dict:
    """``results/<name>.{json,md}`` (under ``runs/smoke/`` with ``--smoke``); the md is rendered from the json written
    (``markdown``: a table its script builds from more than the json, under the same machine line)."""
    m = machine(threads)
    out = json.loads(json.dumps({"machine": m, **payload}, default=str))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{name}.json").write_text(json.dumps(out, indent=2))
    md = render(name, out) if markdown is None else f"{header(m)}\n\n{markdown}\n"
    (OUT / f"{name}.md").write_text(md)
    print(md)
    return out


def check(names: list[str]) -> int:
    """Render each committed result's md from its json and diff it with the committed md; 1 if any differs."""
    sys.path.insert(0, str(HERE))
    bad = 0
    for name in names:
        path = RESULTS / f"{name}.json"
        try:
            got = render(name, json.loads(path.read_text()))
        except LookupError as err:
            print(f"{name}: its script builds the md from more than the json ({err})")
            continue
        except Exception as err:  # reported per result, the others still checked
            print(f"{name}: not rendered ({type(err).__name__}: {err})")
            bad = 1
            continue
        want = (RESULTS / f"{name}.md").read_text()
        if got != want:
            bad = 1
            sys.stdout.writelines(difflib.unified_diff(want.splitlines(True), got.splitlines(True), f"committed {name}.md", "rendered"))
        else:
            print(f"{name}: identical")
    return bad


# --- cells -----------------------------------------------------------------------------------------
def cell(path: Path, compute: Callable[[], dict]) -> dict:
    """The result of the cell kept at ``path`` if it is there, else ``compute()``'s, kept there."""
    if path.is_file():
        return json.loads(path.read_text())
    result = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, default=str))
    tmp.replace(path)
    return result


def finished_run(cfg) -> dict | None:
    """The metrics in ``cfg.run_dir`` if that run finished with the same settings (``NOT_RESULT_SETTINGS`` aside)."""
    done = Path(cfg.run_dir) / "metrics.json"
    if not done.is_file():
        return None
    from fdtorchrl.algorithms import make_config
    from fdtorchrl.experiment import ExperimentConfig

    plain = lambda x: json.loads(json.dumps(dataclasses.asdict(x), default=str))  # noqa: E731
    saved, current, defaults = json.loads(done.read_text()), plain(cfg), plain(ExperimentConfig())
    settings = dict(saved["settings"])  # a setting the run predates counts as its default
    if settings.get("base_path") == "base.pt" and current.get("base_path") is None:
        settings["base_path"] = None  # a session records its own copy of the base it pretrained or loaded
    # a run that recorded its resolved algorithm config is compared by it (a changed default counts; overrides that resolve alike match)
    skip = NOT_RESULT_SETTINGS + (("algo", "updates_per_episode", "batch_size") if "algo_config" in saved else ())
    same = all(settings.get(k, defaults[k]) == v for k, v in current.items() if k not in skip)
    if same and "algo_config" in saved:
        fresh = plain(make_config(cfg.algorithm))
        same = all(saved["algo_config"].get(k, fresh[k]) == v for k, v in plain(cfg.algo_config()).items())
    return saved if same else None


def session(cfg, *, log_line: str = "", finished_only: bool = False, run: Callable | None = None) -> dict | None:
    """Run the session ``cfg`` or read back its finished run; a killed one continues from its checkpoint.

    ``finished_only``: read back only, ``None`` where the cell has not finished. ``run``: what runs the cell
    instead of a ``Session`` (``run(cfg, log_line=...)``, e.g. :func:`sb3_dsrl.run_sb3_cell`).
    """
    import shutil

    from fdtorchrl.session import CHECKPOINT, CONFIG, Session, config_from_dict

    if SMOKE:
        cfg = smoke_session(cfg)
    saved = finished_run(cfg)
    if saved is not None or finished_only:
        return saved if saved is None else {**saved, "run_dir": str(cfg.run_dir)}  # where it is now
    if run is not None:
        return {**run(cfg, log_line=log_line), "run_dir": str(cfg.run_dir)}
    run_dir = Path(cfg.run_dir)
    started = run_dir / CONFIG
    if (run_dir / CHECKPOINT).exists() and started.is_file() and config_from_dict(json.loads(started.read_text())) == dataclasses.replace(cfg, run_dir=str(run_dir)):
        m = Session.open(run_dir).run()
    else:
        shutil.rmtree(run_dir, ignore_errors=True)
        m = Session.create(cfg).run()
    print(f"{log_line}base {m['base_sr']:.2f} -> adapted {m['adapted_sr']:.2f} ({m['gain']:+.2f}) in {m['wall_time_s']:.0f} s", flush=True)
    return {**m, "run_dir": str(run_dir)}


def finished_at(m: dict) -> str:
    """When the session of ``m`` (its metrics, with ``run_dir``) finished: its ``metrics.json``'s time."""
    return time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime((Path(m["run_dir"]) / "metrics.json").stat().st_mtime))


RUN_FIELDS = ("seed", "base_sr", "adapted_sr", "gain", "evaluations", "totals", "wall_time_s")  # what a results json keeps of a session


def kept(m: dict, fields=RUN_FIELDS) -> dict:
    return {k: m[k] for k in fields if k in m}


def sessions(grid: Iterable[tuple], *, finished_only: bool = False) -> tuple[dict[tuple, list[dict]], list[tuple]]:
    """Run (or read back) each ``(key, cfg)`` or ``(key, cfg, run)`` of ``grid`` (``run``: as :func:`session` takes it):
    ``({key[:-1]: [metrics per seed]}, keys not finished)``. A key's last entry is the seed; the cells of one
    ``key[:-1]`` are pooled over seeds.
    """
    grid = list(grid)
    out: dict[tuple, list[dict]] = {}
    missing = []
    for n, (key, cfg, *run) in enumerate(grid, 1):
        m = session(cfg, log_line=f"[{n}/{len(grid)}] {' '.join(map(str, key))}: ", finished_only=finished_only, run=run[0] if run else None)
        if m is None:
            missing.append(key)
        else:
            out.setdefault(key[:-1], []).append(m)
    return out, missing


def eval_episodes(run: dict) -> int:
    """The evaluation episodes of a session's metrics (or a results json's run)."""
    return len(run["evaluations"][0]["successes"])


# --- command line ----------------------------------------------------------------------------------
def parser(doc: str, runs: str) -> argparse.ArgumentParser:
    """A benchmark's argument parser: its docstring's first paragraph, ``--runs`` (where its cells live), ``--smoke`` and ``--commit``."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", default=f"runs/benchmark-{runs}", help="where the cells (run directories, cell files) live")
    p.add_argument("--smoke", action="store_true", help="the smallest settings end to end; results under runs/smoke/, the committed ones untouched")
    p.add_argument("--commit", default=None, help="run this benchmark's code and the library of this commit (a git worktree under runs/worktrees/), "
                   "its cells under --runs and its results here: every cell of the table from one commit")
    return p


def parse(p: argparse.ArgumentParser, smoke: dict | None = None, argv=None) -> argparse.Namespace:
    """Parse, quiet the logs, one torch thread; with ``--smoke`` apply ``smoke`` and write under ``runs/smoke/``;
    with ``--commit`` run the same command in a worktree of that commit instead (and exit with its status)."""
    global OUT, SMOKE
    args = p.parse_args(argv)
    if args.commit:
        tree, cmd, env = at_commit(args.commit, sys.argv[1:] if argv is None else list(argv), args.runs)
        if not tree.exists():
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), args.commit], check=True, timeout=300)
        raise SystemExit(subprocess.run(cmd, env=env).returncode)
    SMOKE = args.smoke
    if args.smoke:
        for k, v in (smoke or {}).items():
            setattr(args, k, v)
        args.runs = str(Path("runs/smoke") / Path(args.runs).name)
        OUT = Path("runs/smoke/results")
    quiet()
    torch.set_num_threads(1)
    return args


def at_commit(sha: str, argv: list[str], runs: str, script: str | None = None) -> tuple[Path, list[str], dict]:
    """``(worktree, command, env)`` that rerun this benchmark's ``argv`` (``--commit`` dropped) from a worktree of ``sha``,
    with this checkout's ``--runs`` and results directory, so its cells resume and its results land here."""
    full = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{sha}^{{commit}}"], capture_output=True, text=True, timeout=30)
    if full.returncode:
        raise SystemExit(f"--commit: {sha!r} is not a commit of {ROOT}")
    sha = full.stdout.strip()
    rest, skip = [], False
    for a in argv:  # every argument but --commit's, and --runs given as an absolute path below
        if skip or a.startswith(("--commit=", "--runs=")):
            skip = False
            continue
        if a in ("--commit", "--runs"):
            skip = True
            continue
        rest.append(a)
    tree = ROOT / "runs" / "worktrees" / sha[:12]
    cmd = [sys.executable, str(tree / "benchmarks" / (script or Path(sys.argv[0]).name)), *rest, "--runs", str(Path(runs).resolve())]
    env = {**os.environ, "PYTHONPATH": str(tree), "FDTORCHRL_BENCH_RESULTS": str(OUT.resolve())}
    return tree, cmd, env


def quiet() -> None:
    import warnings

    from fdtorchrl.logs import quiet_logs

    quiet_logs()
    warnings.filterwarnings("ignore")  # benchmark tables only


def smoke_base(cfg):
    """``cfg`` (a ``PretrainConfig``) with the fewest demos and steps: a smoke run's base."""
    return dataclasses.replace(cfg, num_demos=2, train_steps=20)


def smoke_session(cfg):
    """A session of the least work: a 2-demo base of 20 steps (a task set keeps its demos), 1 episode of 40 steps, 2 evaluation episodes."""
    return dataclasses.replace(cfg, base=smoke_base(cfg.base_config()), episodes=1, max_episode_steps=40, eval_episodes=2, eval_every=1, updates_per_episode=2,
                               cache_dir="runs/smoke/cache")


# --- shared by several benchmarks ------------------------------------------------------------------
# Demos of the shared base per task, chosen so the frozen base leaves room to adapt (SR roughly 30-70%).
# Seed-0 base SR over the 25 evaluation episodes (20 demos / 5 demos): assembly 0.20 / -, hammer 0.96 / 0.64,
# dial-turn 0.88 / 0.68, lever-pull 0.92 / 0.56, box-close 0.68 / 0.28, stick-push 0.76 / 0.24.
TASK_DEMOS = {"hammer-v3": 5, "dial-turn-v3": 5, "lever-pull-v3": 5, "stick-push-v3": 5}
# The pixel base of each task (camera "corner" at 64x64, plus proprioception), chosen (pixels.py --held-out) on 25 held-out
# initial states (seed 20000, not the evaluation episodes' 10000), 20 demos each: hammer 0.40 (3000 steps); dial-turn 0.28,
# lever-pull 0.36 (2000 steps); no room: assembly 0.00, button-press-topdown 1.00 (and 0.96 from 4 demos), all at 3000 steps.
PIXEL_BASES: dict[str, dict] = {
    "hammer-v3": {"batch_size": 128},
    "dial-turn-v3": {"batch_size": 128, "train_steps": 2000},
    "lever-pull-v3": {"batch_size": 128, "train_steps": 2000},
}


# gym-hil's pick-cube task and its state base (hil.py), checked by hil_bases.py on 25 held-out initial states (seed 20000)
# to leave room (SR 0.15-0.85): 10 demos at action noise 0.3 read 0.68 (the one setting measured).
HIL_TASK = "gym_hil/PandaPickCubeBase-v0"
HIL_BASE = {"task": HIL_TASK, "max_episode_steps": 100, "num_demos": 100, "action_noise": 0.7}  # hil.py's BASE_CANDIDATES: how it was chosen


def task_base(task: str):
    """The shared base every benchmark uses on ``task``: the default 20-demo base unless it leaves no room
    (robosuite's Lift: :func:`fdtorchrl.experiment.lift_config`'s DDIM base; gym-hil's pick-cube: :data:`HIL_BASE`)."""
    from fdtorchrl.pretrain import PretrainConfig

    if task == HIL_TASK:
        return PretrainConfig(**HIL_BASE)
    if task == "Lift":
        from fdtorchrl.experiment import lift_config

        return lift_config().base
    return PretrainConfig(task=task, num_demos=TASK_DEMOS.get(task, 20))


def pixel_base(task: str, *, cameras: str = "corner", image_size: int = 64):
    """The image-conditioned base every pixel benchmark uses on ``task`` (:data:`PIXEL_BASES`' settings)."""
    from fdtorchrl.pretrain import PretrainConfig

    return PretrainConfig(task=task, family="pixel_flow_matching", cameras=cameras, image_size=image_size, **PIXEL_BASES.get(task, {}))


def expert_chunk_set(task: str, horizon: int, *, chunks: int, seed: int, demos: int = 8):
    """``(obs, chunks)``: ``chunks`` scripted-expert chunks of ``horizon`` steps from ``demos`` noiseless demos of ``task``."""
    from fdtorchrl import keys
    from fdtorchrl.envs import make_env
    from fdtorchrl.operators.scripted import scripted_expert
    from fdtorchrl.pretrain import collect_demos, demo_chunks

    steps = task_base(task).max_episode_steps
    env = make_env(task, num_envs=demos, max_episode_steps=steps)
    data = demo_chunks(collect_demos(scripted_expert(task), env, max_steps=steps, noise_std=0.0, seed=seed), horizon, labels="expert")
    env.close()
    idx = torch.randperm(data.batch_size[0], generator=torch.Generator().manual_seed(seed))[:chunks]
    return data[idx].get(keys.OBS), data[idx].get(keys.EXPERT_CHUNK)


class ZeroNoise(torch.nn.Module):
    """``w = 0`` for every observation: what a noise policy that regresses to the mean of symmetric targets deploys."""

    def __init__(self, noise_shape):
        from fdtorchrl import keys

        super().__init__()
        self.noise_shape = tuple(noise_shape)
        self.in_keys, self.out_keys = [keys.OBS], [keys.NOISE]

    def forward(self, td):
        from fdtorchrl import keys

        obs = td.get(keys.OBS)
        td.set(keys.NOISE, obs.new_zeros(*obs.shape[:-1], *self.noise_shape))
        return td


if __name__ == "__main__":
    cmd = argparse.ArgumentParser(description="check: render committed results' md from their json and diff them; render: write those md")
    cmd.add_argument("what", choices=["check", "render"])
    cmd.add_argument("names", nargs="*", help="result names (default: every results/*.json)")
    a = cmd.parse_args()
    names = a.names or sorted(p.stem for p in RESULTS.glob("*.json"))
    if a.what == "render":
        sys.path.insert(0, str(HERE))
        for n in names:
            (RESULTS / f"{n}.md").write_text(render(n, json.loads((RESULTS / f"{n}.json").read_text())))
    raise SystemExit(check(names))
