"""Integrity: tamper with a run directory and an export, then run the user's commands on them.

    python benchmarks/integrity.py            # every case (~5 min on 2 cores)
    python benchmarks/integrity.py --only export   # the cases whose name contains "export"

Makes one small real session (tiny MetaWorld settings, 2 episodes, its own cache dir) and
one export of it, once. Each case copies both into a fresh scratch directory, damages them
(a file deleted, truncated, extended, overwritten with garbage, swapped with another
buffer's or another run's, a pickle or a stray file planted), runs the command a user would
run as a subprocess (``recipes/session.py resume|export``, ``recipes/flowdagger_metaworld.py
--operator replay``, a ``python -c`` call of a public entry point), and classifies it:

- ``refused``: exit code 2 and a one-line ``error: ...`` on stderr (a Python-API case prints
  the intended error it caught: ``RunDirError``, ``ValueError``, ``TypeError``, ``OSError``);
- ``handled``: a benign or recoverable input treated correctly (the case's own check, e.g. a bad
  teleop event dropped and counted, float64 corrections stored as float32);
- ``silent``: exit code 0 with the damage accepted (no check of the case passed);
- ``traceback``: a Python traceback on stderr, or any other exit;
- ``hang``: the command did not return within ``TIMEOUT_S`` (it is killed).

Every file of the scratch run directory and export is hashed before and after the command
(``bytes_changed``; ``session.lock`` is left out only when it existed and was empty before and
after, the state a finished session leaves it in). A planted pickle's ``__reduce__`` creates a
marker file: ``payload_ran`` is whether the marker exists afterwards.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import harness  # noqa: E402

from fdtorchrl.testing import PayloadMarker, plant_pickle  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
SESSION = str(ROOT / "recipes" / "session.py")
RECIPE = str(ROOT / "recipes" / "flowdagger_metaworld.py")
TIMEOUT_S = 120  # a case that has not returned by then counts as a hang
CORR, INTV = Path("buffers") / "corrections", Path("buffers") / "interventions"


# --- the recorded session -------------------------------------------------------------------
def tiny_settings(root: Path, **overrides):
    """A real MetaWorld session at toy scale (as ``tests/tiny.py``): 2-demo base, 40-step episodes."""
    from fdtorchrl.experiment import ExperimentConfig
    from fdtorchrl.pretrain import PretrainConfig

    settings = dict(
        task="assembly-v3", episodes=2, eval_every=3, eval_episodes=2, max_episode_steps=40, gate="random", random_takeover=(2, 10), takeover_steps=12,
        base=PretrainConfig(num_demos=2, train_steps=30, hidden=32, depth=1, batch_size=32),
        algo={"updates_per_episode": 4, "batch_size": 16, "successful_only": False, "hidden": 32, "max_recon_error": 1.0, "max_noise_sq_norm": None, "capacity": 256},
        run_dir=str(root / "run"), cache_dir=str(root / "cache"), progress=False, logger="",
    )
    return ExperimentConfig(**{**settings, **overrides})


def cli_settings(cache: Path, run_dir: Path) -> list[str]:
    """The same tiny settings on ``recipes/flowdagger_metaworld.py``'s command line (the base comes from ``cache``)."""
    return [
        "--episodes", "1", "--eval_every", "3", "--eval_episodes", "1", "--max_episode_steps", "40", "--takeover_steps", "12",
        "--base.num_demos", "2", "--base.train_steps", "30", "--base.hidden", "32", "--base.depth", "1", "--base.batch_size", "32",
        "--algo.updates_per_episode", "2", "--algo.batch_size", "16", "--algo.hidden", "32", "--algo.max_recon_error", "1.0",
        "--run_dir", str(run_dir), "--cache_dir", str(cache), "--progress", "False", "--logger", "",
    ]


def record(work: Path) -> dict[str, Path]:
    """The pristine session, a second session (other seed, 1 episode) and an export of the first."""
    from fdtorchrl.data import export_corrections
    from fdtorchrl.session import Session

    Session.create(tiny_settings(work)).run()
    Session.create(tiny_settings(work, seed=1, episodes=1, run_dir=str(work / "other"))).run()
    export_corrections(work / "run", work / "export")
    return {"run": work / "run", "other": work / "other", "export": work / "export", "cache": work / "cache"}


# --- tampering helpers ----------------------------------------------------------------------
def garbage(path: Path, n: int | None = None) -> None:
    path.write_bytes(random.Random(str(path)).randbytes(path.stat().st_size if n is None else n))


def truncate(path: Path, n: int = 64) -> None:
    os.truncate(path, n)


def extend(path: Path, n: int = 4096) -> None:
    with open(path, "ab") as f:
        f.write(b"\x00" * n)


def swap(a: Path, b: Path) -> None:
    tmp = a.with_name(a.name + ".swap")
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)


def edit_json(path: Path, change) -> None:
    d = json.loads(path.read_text())
    change(d)
    path.write_text(json.dumps(d))


def snapshot(*dirs: Path) -> dict[str, str]:
    out = {}
    for d in dirs:
        for p in sorted(d.rglob("*")) if d.exists() else []:
            if p.is_file() and not p.is_symlink():
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


EMPTY = hashlib.sha256(b"").hexdigest()


def changed(before: dict[str, str], after: dict[str, str]) -> list[str]:
    keys = set(before) | set(after)
    lock_ok = {k for k in keys if k.endswith("session.lock") and before.get(k) == EMPTY and after.get(k) == EMPTY}
    return sorted(Path(k).name for k in keys - lock_ok if before.get(k) != after.get(k))


# --- the commands ---------------------------------------------------------------------------
def resume(s) -> list[str]:
    return [PY, SESSION, "resume", str(s.run)]


def export(s) -> list[str]:
    return [PY, SESSION, "export", str(s.run), str(s.out)]


def replay(s, source: Path) -> list[str]:
    return [PY, RECIPE, "--operator", "replay", "--replay_from", str(source), *cli_settings(s.cache, s.new_run)]


API_PRELUDE = """
import sys, torch
torch.set_num_threads(1)
from fdtorchrl.logs import quiet_logs
quiet_logs()
try:
{body}
except (ValueError, TypeError, OSError) as err:  # the errors the library means a user to see
    print(f"error: {{type(err).__name__}}: {{err}}", file=sys.stderr)
    sys.exit(2)
"""


def api(body: str, *args) -> list[str]:
    """``python -c`` of ``body`` (indented into the prelude's try); ``sys.argv[1:]`` are ``args``."""
    code = API_PRELUDE.format(body="\n".join("    " + line for line in body.strip().splitlines()))
    return [PY, "-c", code, *map(str, args)]


LOAD = "from fdtorchrl.data import load_corrections\ntd, info = load_corrections(sys.argv[1])\nprint('loaded', td.batch_size[0], 'rows')"
FLOWDAGGER = """
from pathlib import Path
from tensordict import TensorDict
from fdtorchrl import keys
from fdtorchrl.algorithms import build, make_config
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
torch.manual_seed(0)
base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=39, action_dim=4, horizon=4, hidden=16, cond_dim=8, depth=1)).freeze()
adapter = build("flowdagger", base, obs_dim=39, config=make_config("flowdagger", max_recon_error=None, max_noise_sq_norm=None), storage_dir=Path(sys.argv[1]))
def batch(n=4, dtype=torch.float32, **fields):
    g = torch.Generator().manual_seed(0)
    td = {keys.OBS: torch.randn(n, 39, generator=g).to(dtype), keys.EXPERT_CHUNK: (torch.rand(n, 4, 4, generator=g) * 2 - 1).to(dtype),
          keys.PROPOSED_ACTION: torch.zeros(n, 4, 4), keys.EPISODE: torch.zeros(n, dtype=torch.long), keys.STEP: torch.arange(n),
          keys.TIMESTAMP: torch.full((n,), 1.7e9, dtype=torch.float64)}
    return TensorDict({**td, **fields}, [n])
adapter.observe_corrections(batch())
"""
TELEOP = """
from tensordict import TensorDict
from fdtorchrl.operators.teleop import DeviceEvent, QueueDevice, TeleopOperator
device = QueueDevice()
op = TeleopOperator(device, action_dim=4)
device.push({event})
out = op.act(torch.zeros(1, 39))
took = op(TensorDict({{}}, [1])).item()
print("HANDLED" if out.tolist() == [[0.0] * 4] and not took and op.num_dropped == 1 else f"ACCEPTED {{out.tolist()}} {{took}}", "dropped", op.num_dropped)
"""


def stdout_says(word: str):
    return lambda proc, s: word in proc.stdout


def finished(proc, s) -> bool:
    """A resume/replay that exited 0 on an undamaged input: accepted on purpose."""
    return True


@dataclasses.dataclass
class Case:
    name: str
    tamper: object  # (scratch) -> None
    command: object  # (scratch) -> argv
    accept: object = None  # (proc, scratch) -> bool: exit 0 is "handled" when it passes, else "silent"
    after: object = None  # (scratch) -> extra damage found after the command (e.g. a stray run dir), or ""
    on_error: bool = False  # exit 2 with one error line is the intended handling, when ``accept`` passes too (a dead worker)


def none(s) -> None:
    pass


def _cases() -> list[Case]:
    c: list[Case] = []

    def add(name, tamper, command, accept=None, after=None, on_error=False):
        c.append(Case(name, tamper, command, accept, after, on_error))

    obs, chunk = "observation.memmap", "expert_chunk.memmap"
    # controls: an undamaged run directory and export are accepted (the suite does not refuse everything)
    add("control: resume an undamaged finished session", none, resume, finished)
    add("control: export an undamaged session", none, export, lambda p, s: (s.out / "info.json").is_file())
    add("control: load_corrections on an undamaged export", none, lambda s: api(LOAD, s.export), stdout_says("loaded"))
    # buffers: .memmap files
    add("buffer memmap deleted: resume", lambda s: (s.run / CORR / chunk).unlink(), resume)
    add("buffer memmap deleted: export", lambda s: (s.run / CORR / chunk).unlink(), export)
    add("buffer memmap truncated: resume", lambda s: truncate(s.run / CORR / chunk), resume)
    add("buffer memmap truncated: export (not grown back)", lambda s: truncate(s.run / CORR / chunk), export)
    add("buffer memmap extended by 4 KiB: resume", lambda s: extend(s.run / CORR / obs), resume)
    add("buffer memmap overwritten with garbage (same size): resume", lambda s: garbage(s.run / CORR / obs), resume)
    add("buffer memmap overwritten with garbage: load_corrections on the run dir", lambda s: garbage(s.run / CORR / chunk), lambda s: api(LOAD, s.run))
    add("interventions buffer memmap garbage: resume", lambda s: garbage(s.run / INTV / "noise_target.memmap"), resume)
    # corrections and interventions hold the same raw rows (every correction was kept): swap with the autonomous buffer's
    add("buffer memmaps swapped between corrections and autonomous: resume", lambda s: swap(s.run / CORR / obs, s.run / "buffers" / "autonomous" / obs), resume)
    add("autonomous buffer memmap garbage: resume", lambda s: garbage(s.run / "buffers" / "autonomous" / obs), resume)
    add("buffers/ deleted whole: resume", lambda s: shutil.rmtree(s.run / "buffers"), resume)
    # buffers: meta.json
    add("buffer meta.json deleted: resume", lambda s: (s.run / CORR / "meta.json").unlink(), resume)
    add("buffer meta.json garbage: resume", lambda s: garbage(s.run / CORR / "meta.json"), resume)
    add("buffer meta.json truncated: export", lambda s: truncate(s.run / CORR / "meta.json", 40), export)
    add("buffer meta.json shape changed: resume", lambda s: edit_json(s.run / CORR / "meta.json", lambda d: d[keys_obs()].update(shape=[256, 38])), resume)
    add("buffer meta.json swapped between corrections and interventions: resume", lambda s: swap(s.run / CORR / "meta.json", s.run / INTV / "meta.json"), resume)
    # buffers: planted pickles and files
    add("pickle planted as a non-tensor entry in buffers/: resume", lambda s: plant_pickle(s.run / CORR, s.marker, listed=True), resume)
    add("pickle planted as a non-tensor entry in buffers/: export", lambda s: plant_pickle(s.run / CORR, s.marker, listed=True), export)
    add("pickle planted as a stray file in buffers/: load_corrections", lambda s: plant_pickle(s.run / CORR, s.marker, listed=False), lambda s: api(LOAD, s.run))
    add("pickle planted in buffers/: replayed by flowdagger_metaworld --operator replay", lambda s: plant_pickle(s.run / CORR, s.marker, listed=True), lambda s: replay(s, s.run),
        after=stray_run_dir)
    add("stray extra .memmap planted in buffers/: resume", lambda s: (s.run / CORR / "extra.memmap").write_bytes(b"\x00" * 1024), resume)
    # session.pt
    add("session.pt deleted (episodes and buffers left): resume", lambda s: (s.run / "session.pt").unlink(), resume)
    add("session.pt truncated: resume", lambda s: truncate(s.run / "session.pt", 1000), resume)
    add("session.pt garbage: resume", lambda s: garbage(s.run / "session.pt"), resume)
    add("session.pt swapped from another run: resume", lambda s: shutil.copy(s.other / "session.pt", s.run / "session.pt"), resume)
    add("session.pt swapped from another run: export", lambda s: shutil.copy(s.other / "session.pt", s.run / "session.pt"), export)
    add("session.pt replaced by a pickle with a payload: resume", lambda s: torch.save({"format": PayloadMarker(s.marker)}, s.run / "session.pt"), resume)
    # config.json
    add("config.json garbage bytes: resume", lambda s: (s.run / "config.json").write_bytes(b"\xff\xfe\x00\x01garbage"), resume)
    add("config.json truncated JSON: resume", lambda s: truncate(s.run / "config.json", 60), resume)
    add("config.json missing key: resume", lambda s: edit_json(s.run / "config.json", lambda d: d.pop("seed")), resume)
    add("config.json extra key: resume", lambda s: edit_json(s.run / "config.json", lambda d: d.update(sede=3)), resume)
    add("config.json wrong type: resume", lambda s: edit_json(s.run / "config.json", lambda d: d.update(episodes="50")), resume)
    add("config.json unknown algorithm: resume", lambda s: edit_json(s.run / "config.json", lambda d: d.update(algorithm="nope")), resume)
    add("config.json deleted: resume", lambda s: (s.run / "config.json").unlink(), resume)
    add("config.json garbage: export", lambda s: (s.run / "config.json").write_bytes(b"\x00\x9c"), export)
    # episodes.jsonl
    add("episodes.jsonl garbage line appended: resume", lambda s: open(s.run / "episodes.jsonl", "ab").write(b"\x00\xffnot json\n"), resume, episodes_log_recovered)
    add("episodes.jsonl deleted: resume", lambda s: (s.run / "episodes.jsonl").unlink(), resume, lambda p, s: "episodes.jsonl is missing" in p.stderr)
    # the export
    add("export meta.json garbage: load_corrections", lambda s: garbage(s.export / "data" / "meta.json"), lambda s: api(LOAD, s.export))
    add("export memmap truncated: load_corrections", lambda s: truncate(s.export / "data" / chunk), lambda s: api(LOAD, s.export))
    add("export memmap extended: load_corrections", lambda s: extend(s.export / "data" / chunk), lambda s: api(LOAD, s.export))
    add("export memmap one byte flipped: load_corrections", lambda s: flip(s.export / "data" / chunk), lambda s: api(LOAD, s.export))
    add("export memmap deleted: load_corrections", lambda s: (s.export / "data" / obs).unlink(), lambda s: api(LOAD, s.export))
    add("export memmaps swapped (observation <-> expert_chunk): load_corrections", lambda s: swap(s.export / "data" / obs, s.export / "data" / chunk), lambda s: api(LOAD, s.export))
    add("export info.json deleted: load_corrections", lambda s: (s.export / "info.json").unlink(), lambda s: api(LOAD, s.export))
    add("export info.json garbage: load_corrections", lambda s: garbage(s.export / "info.json"), lambda s: api(LOAD, s.export))
    add("export info.json rows changed: load_corrections", lambda s: edit_json(s.export / "info.json", lambda d: d.update(rows=d["rows"] + 1)), lambda s: api(LOAD, s.export))
    add("export info.json sha256 removed: load_corrections", lambda s: edit_json(s.export / "info.json", lambda d: d.pop("sha256")), lambda s: api(LOAD, s.export))
    add("pickle planted in an export: load_corrections", lambda s: plant_pickle(s.export / "data", s.marker, listed=True), lambda s: api(LOAD, s.export))
    add("pickle planted in an export: replayed by flowdagger_metaworld --operator replay", lambda s: plant_pickle(s.export / "data", s.marker, listed=True),
        lambda s: replay(s, s.export), after=stray_run_dir)
    add("stray pickle file in an export: ReplayOperator.from_path", lambda s: plant_pickle(s.export / "data", s.marker, listed=False),
        lambda s: api("from fdtorchrl.operators.replay import ReplayOperator\nReplayOperator.from_path(sys.argv[1])\nprint('loaded')", s.export))
    add("export into an existing directory", lambda s: s.out.mkdir(), export)
    # concurrent processes
    c.append(Case("resume while another process holds the run lock", none, "locked"))
    c.append(Case("two resumes of one session at once", none, "two"))
    # wrong-type inputs at the public entries
    add("observe_corrections: float64 batch", none, lambda s: api(FLOWDAGGER + "out = adapter.observe_corrections(batch(dtype=torch.float64))\n"
        "print('HANDLED' if adapter.corrections[:][keys.OBS].dtype == torch.float32 and out['kept'] == 4 else out)", s.scratch / "buffers"), stdout_says("HANDLED"))
    add("observe_corrections: proposed_action of the wrong shape", none, lambda s: api(FLOWDAGGER + "adapter.observe_corrections(batch(**{keys.PROPOSED_ACTION: torch.zeros(4, 5, 4)}))\nprint('ACCEPTED')", s.scratch / "buffers"))
    add("observe_corrections: episode of the wrong shape", none, lambda s: api(FLOWDAGGER + "adapter.observe_corrections(batch(**{keys.EPISODE: torch.zeros(4, 2, dtype=torch.long)}))\nprint('ACCEPTED')", s.scratch / "buffers"))
    add("observe_corrections: step as float", none, lambda s: api(FLOWDAGGER + "adapter.observe_corrections(batch(**{keys.STEP: torch.zeros(4)}))\nprint('ACCEPTED')", s.scratch / "buffers"))
    add("observe_corrections: tensors that require grad", none, lambda s: api(FLOWDAGGER + "b = batch(); b[keys.OBS].requires_grad_(True)\nadapter.observe_corrections(b)\n"
        "print('HANDLED' if not adapter.corrections[:][keys.OBS].requires_grad else 'ACCEPTED')", s.scratch / "buffers"), stdout_says("HANDLED"))
    add("observe_corrections: a dict, not a TensorDict", none, lambda s: api(FLOWDAGGER + "adapter.observe_corrections({'observation': [1.0]})\nprint('ACCEPTED')", s.scratch / "buffers"))
    add("observe_corrections: expert_chunk missing", none, lambda s: api(FLOWDAGGER + "b = batch(); del b[keys.EXPERT_CHUNK]\nadapter.observe_corrections(b)\nprint('ACCEPTED')", s.scratch / "buffers"))
    for label, event in [("an action given as a string", 'DeviceEvent(action="0.1,0,0,0", takeover=True)'), ("takeover given as a string", 'DeviceEvent(action=[0.1, 0.0, 0.0, 0.0], takeover="yes")'),
                         ("a None inside the action", "DeviceEvent(action=[0.1, None, 0.0, 0.0], takeover=True)"), ("not an event", '"w"')]:
        add(f"teleop event with {label}", none, lambda s, e=event: api(TELEOP.format(event=e)), stdout_says("HANDLED"))
    add("load_corrections(42)", none, lambda s: api("from fdtorchrl.data import load_corrections\nload_corrections(42)\nprint('ACCEPTED')"))
    add("load_corrections of a missing directory", none, lambda s: api(LOAD, s.scratch / "nowhere"))
    add("Session.open(None)", none, lambda s: api("from fdtorchrl import Session\nSession.open(None)\nprint('ACCEPTED')"))
    add("export_corrections with an int OUT", none, lambda s: api("from fdtorchrl.data import export_corrections\nexport_corrections(sys.argv[1], 7)\nprint('ACCEPTED')", s.run))
    # the command lines
    add("flowdagger_metaworld --algorithm nope (no stray run dir)", none, lambda s: [PY, RECIPE, *cli_settings(s.cache, s.new_run), "--algorithm", "nope"], after=stray_run_dir)
    add("flowdagger_metaworld --task nope-v3 (no stray run dir)", none, lambda s: [PY, RECIPE, *cli_settings(s.cache, s.new_run), "--task", "nope-v3"], after=stray_run_dir)
    add("flowdagger_metaworld --gate sometimes (no stray run dir)", none, lambda s: [PY, RECIPE, *cli_settings(s.cache, s.new_run), "--gate", "sometimes"], after=stray_run_dir)
    add("flowdagger_metaworld --episodes abc", none, lambda s: [PY, RECIPE, *cli_settings(s.cache, s.new_run), "--episodes", "abc"], after=stray_run_dir)
    add("flowdagger_metaworld --no_such_setting 1", none, lambda s: [PY, RECIPE, *cli_settings(s.cache, s.new_run), "--no_such_setting", "1"], after=stray_run_dir)
    add("flowdagger_metaworld --operator replay without --replay_from", none, lambda s: [PY, RECIPE, *cli_settings(s.cache, s.new_run), "--operator", "replay"], after=stray_run_dir)
    add("flowdagger_metaworld --help", none, lambda s: [PY, RECIPE, "--help"], stdout_says("--episodes"))
    add("session.py --help", none, lambda s: [PY, SESSION, "--help"], stdout_says("resume"))
    add("session.py resume --help", none, lambda s: [PY, SESSION, "resume", "--help"], stdout_says("RUN_DIR"))
    add("session.py with no subcommand", none, lambda s: [PY, SESSION])
    add("session.py resume of a missing directory", none, lambda s: [PY, SESSION, "resume", str(s.scratch / "nowhere")])
    add("session.py export without OUT_DIR", none, lambda s: [PY, SESSION, "export", str(s.run)])
    add("session.py reinvert --inverter nope", none, lambda s: [PY, SESSION, "reinvert", str(s.run), "--inverter", "nope"])
    # the families of the second round, each in its own function below
    for family in (console_cases, symlink_cases, config_cases, checkpoint_cases, capacity_cases, worker_cases):
        family(add)
    return c


# --- console: hostile messages over a real socket on 127.0.0.1 --------------------------------
def console_cases(add) -> None:
    """Cases whose names contain ``console`` (and ``overflow`` for the huge integer and seq).

    Each runs one attack of ``benchmarks/console_attacks.py`` (see its docstring): a console on
    127.0.0.1 port 0 with ``websockets`` clients holding its token, or a live console session of
    the tiny settings (base from CACHE, run in NEW_RUN); ``handled`` when it prints HANDLED (the
    console refused or dropped what it had to, counted it, and a valid event afterwards was in force).
    """
    attacks = str(ROOT / "benchmarks" / "console_attacks.py")
    for name, label in [
        ("live-huge-int", "console overflow: a 4,000-digit integer action in a live console session"),
        ("live-huge-seq", "console overflow: seq 10**18 and 2**53-1 in a live console session"),
        ("huge-int", "console overflow: a 4,001-digit integer action over the socket"),
        ("huge-seq", "console overflow: seq 10**18, 2**53-1 and a 3,000-digit seq over the socket"),
        ("nan-inf", "console: NaN, Infinity, 1e39 and number strings as actions"),
        ("nested", "console: JSON nested 2,000 deep, and a nested action"),
        ("long-action", "console: an 800-value action, and a 5,000-value one over 4 KiB"),
        ("wrong-types", "console: wrongly typed actions, takeovers, types and pause values"),
        ("oversized", "console: a 1 MB message (over the 4 KiB limit)"),
        ("binary", "console: binary frames"),
        ("missing-token", "console: a missing or wrong token, on the handshake and in messages"),
        ("origin", "console: a websocket handshake from a foreign Origin"),
        ("host", "console: a wrong Host header (DNS rebinding), on the handshake and the page"),
        ("flood", "console: a flood of 2,000 mixed messages from two clients"),
    ]:
        live = name.startswith("live-")
        add(label, none, lambda s, n=name, live=live: [PY, attacks, n, *([str(s.cache), str(s.new_run)] if live else [])], stdout_says("HANDLED"))


# --- symlinks at every level of a run directory ------------------------------------------------
def symlink_cases(add) -> None:
    """Cases whose names contain ``symlink``: a file or folder of RUN or EXPORT moved to ``SCRATCH/target``, a link left in its place.

    The target's bytes are hashed after the tamper and again after the command (``target_changed``): a
    command that writes through the link, or grows a file there, counts as bytes changed. Resumes run
    with ``episodes`` raised from 2 to 3, so a resume that is not refused writes the buffers.
    """
    more = lambda s: edit_json(s.run / "config.json", lambda d: d.update(episodes=3))  # noqa: E731
    for level in ["buffers", "buffers/corrections", "buffers/corrections/observation.memmap", "session.pt", "config.json", "base.pt", "episodes.jsonl", "session.lock"]:
        add(f"symlink at RUN/{level}: resume", lambda s, lv=level: (more(s), link_out(s, s.run, lv)), resume, after=target_changed)
    add("symlink at RUN/buffers: export", lambda s: link_out(s, s.run, "buffers"), export, after=target_changed)
    add("symlink at RUN/buffers/corrections: load_corrections", lambda s: link_out(s, s.run, "buffers/corrections"), lambda s: api(LOAD, s.run), after=target_changed)
    add("symlink at RUN/noise_policy.pt: load_run", lambda s: link_out(s, s.run, "noise_policy.pt"),
        lambda s: api("from fdtorchrl import load_run\nload_run(sys.argv[1])\nprint('ACCEPTED')", s.run), after=target_changed)
    add("symlink (dangling) at RUN/logs: resume", lambda s: (more(s), (s.run / "logs").symlink_to(s.scratch / "target" / "logs")), resume,
        after=lambda s: "written through the dangling link" if (s.scratch / "target").exists() else "")
    add("hard link (not a symlink) at RUN/buffers/corrections/observation.memmap: resume", lambda s: (more(s), link_out(s, s.run, CORR / "observation.memmap", hard=True)),
        resume, after=target_changed)
    for level in ["data", "data/expert_chunk.memmap", "data/meta.json", "info.json"]:
        add(f"symlink at EXPORT/{level}: load_corrections", lambda s, lv=level: link_out(s, s.export, lv), lambda s: api(LOAD, s.export), after=target_changed)
    add("symlink at RUN itself (the path the user names; its contents are real): resume", link_run, resume, finished)


def link_out(s, root: Path, rel, *, hard: bool = False) -> None:
    """Move ``root/rel`` to ``SCRATCH/target/rel`` and leave a symbolic (or hard) link to it; hash the target."""
    src, dst = root / rel, s.scratch / "target" / rel
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(src, dst)
    os.link(dst, src) if hard else src.symlink_to(dst)
    s.target_hashes = snapshot(s.scratch / "target") if dst.is_dir() else {str(dst): hashlib.sha256(dst.read_bytes()).hexdigest()}


def target_changed(s) -> str:
    """"bytes changed in the link's target" when a file under ``SCRATCH/target`` changed (or appeared) since :func:`link_out`."""
    files = changed(s.target_hashes, snapshot(s.scratch / "target"))
    return f"bytes changed in the link's target ({', '.join(files)})" if files else ""


def link_run(s) -> None:
    real = s.scratch / "real-run"
    s.run.rename(real)
    s.run.symlink_to(real)


# --- config.json values: paths, ranges, extremes of each type ----------------------------------
def config_cases(add) -> None:
    """Cases on untrusted ``config.json`` values and command-line settings (names contain ``config`` or ``command line``).

    config.json is edited and the session resumed: its paths must not make resume read or write outside
    RUN (a pretrained base in its ``cache_dir``, a ``base_path`` elsewhere), and every numeric field at its
    type's extremes (0, -1, 10**18, NaN, Infinity: Python's ``json`` writes and reads them) must be refused in
    one line before anything is written. The same values on ``flowdagger_metaworld``'s command line.
    """
    def cfg_edit(**changes):
        return lambda s: edit_json(s.run / "config.json", lambda d: d.update(changes))

    def algo_edit(**changes):
        return lambda s: edit_json(s.run / "config.json", lambda d: d["algo"].update(changes))

    no_cache = lambda s: "a base was written into config.json's cache_dir" if (s.scratch / "cache-x").exists() else ""  # noqa: E731
    add("config.json base_path null, cache_dir relative (../..): resume pretrains nowhere", lambda s: edit_json(
        s.run / "config.json", lambda d: d.update(base_path=None, cache_dir=os.path.relpath(s.scratch / "cache-x"))), resume, after=no_cache)
    add("config.json base_path ../../etc/passwd: resume", cfg_edit(base_path="../../etc/passwd"), resume)
    add("config.json base_path: another run's base.pt (absolute): resume", lambda s: edit_json(s.run / "config.json", lambda d: d.update(base_path=str(s.other / "base.pt"))), resume)
    add("config.json base_path: a copy of the run's own base.pt outside RUN: resume", lambda s: (
        shutil.copy(s.run / "base.pt", s.scratch / "base-copy.pt"), edit_json(s.run / "config.json", lambda d: d.update(base_path=str(s.scratch / "base-copy.pt")))), resume)
    add("config.json run_dir names another directory: resume stays in RUN", lambda s: edit_json(
        s.run / "config.json", lambda d: d.update(run_dir=str(s.scratch / "elsewhere"))), resume,
        lambda p, s: not (s.scratch / "elsewhere").exists(), after=lambda s: "wrote into config.json's run_dir" if (s.scratch / "elsewhere").exists() else "")
    for field, value in [("episodes", 10**18), ("episodes", -1), ("eval_episodes", 10**9), ("torch_threads", -3), ("seed", 10**18),
                         ("disagreement_threshold", float("nan")), ("max_episode_steps", float("inf")), ("random_takeover", [120, 20]), ("task", "x" * 10**7)]:
        shown = value if not isinstance(value, str) else f"a {len(value) // 10**6} MB string"
        add(f"config.json {field} = {shown}: resume", cfg_edit(**{field: value}), resume)
    for field, value in [("batch_size", 10**12), ("lr", float("nan")), ("capacity", 10**18), ("hidden", 10**6), ("updates_per_episode", 10**9)]:
        add(f"config.json algo.{field} = {value}: resume", algo_edit(**{field: value}), resume)
    add("config.json base.hidden = 200000: resume", lambda s: edit_json(s.run / "config.json", lambda d: d["base"].update(hidden=200_000)), resume)
    add("config.json nested 200000 deep: resume", lambda s: (s.run / "config.json").write_text("[" * 200_000 + "]" * 200_000), resume)
    add("config.json of 20 MB: resume", lambda s: (s.run / "config.json").write_text(" " * (20 * 2**20) + "{}"), resume)
    add("config.json seed with 5000 digits: resume", lambda s: (s.run / "config.json").write_text(
        (s.run / "config.json").read_text().replace('"seed": 0', '"seed": ' + "9" * 5000, 1)), resume)
    for flag, value in [("--episodes", "1000000000"), ("--eval_episodes", "1000000000"), ("--algo.batch_size", "1000000000000"),
                        ("--base.hidden", "200000"), ("--task", "x" * 100_000)]:
        shown = value if len(value) < 20 else f"[{len(value)} characters]"
        add(f"config on the command line: {flag} {shown} (no stray run dir)", none, lambda s, f=flag, v=value: [PY, RECIPE, *cli_settings(s.cache, s.new_run), f, v], after=stray_run_dir)


# --- checkpoints with hostile shapes -------------------------------------------------------------
def checkpoint_cases(add) -> None:
    """Cases on crafted ``base.pt``, ``noise_policy.pt`` and ``session.pt``: sizes in a config that would allocate what the
    file does not hold, other top-level types, missing and extra keys, tensors of other shapes and dtypes, NaN weights,
    negative sizes and counters, another run's file. ``resume`` reads base.pt and session.pt; ``load_run`` all three."""
    load_run = lambda s: api("from fdtorchrl.runs import load_run\nload_run(sys.argv[1])\nprint('ACCEPTED')", s.run)  # noqa: E731
    load_policy = lambda s: api("from fdtorchrl.policies import load_policy\nload_policy(sys.argv[1])\nprint('ACCEPTED')", s.run / "base.pt")  # noqa: E731

    def crafted(name, change):  # load RUN/name, change it in place, save it back
        def tamper(s):
            ckpt = torch.load(s.run / name, weights_only=True)
            change(ckpt)
            torch.save(ckpt, s.run / name)
        return tamper

    def replaced(name, value):
        return lambda s: torch.save(value, s.run / name)

    def first_weight(sd):
        return next(k for k in sd if k.endswith("weight"))

    def reshape_first(sd):
        sd[first_weight(sd)] = torch.zeros(3, 3)

    def nan_first(sd):
        sd[first_weight(sd)].view(-1)[0] = float("nan")

    other = lambda *names: lambda s: [shutil.copy(s.other / n, s.run / n) for n in names]  # noqa: E731
    add("checkpoint control: load_run of an undamaged run (base.pt, noise_policy.pt, session.pt)", none, load_run, stdout_says("ACCEPTED"))
    # base.pt
    add("base.pt config hidden=200000 (160 GB if built): resume", crafted("base.pt", lambda c: c["config"].update(hidden=200_000)), resume)
    add("base.pt config hidden=200000 (160 GB if built): load_policy", crafted("base.pt", lambda c: c["config"].update(hidden=200_000)), load_policy)
    add("base.pt config hidden=10**30: load_run", crafted("base.pt", lambda c: c["config"].update(hidden=10**30)), load_run)
    add("base.pt config depth=10**7: load_policy", crafted("base.pt", lambda c: c["config"].update(depth=10**7)), load_policy)
    add("base.pt config num_steps=10**9 (another base by fingerprint): resume", crafted("base.pt", lambda c: c["config"].update(num_steps=10**9)), resume)
    add("base.pt config negative horizon: load_policy", crafted("base.pt", lambda c: c["config"].update(horizon=-4)), load_policy)
    add("base.pt replaced by a list: resume", replaced("base.pt", [1, 2]), resume)
    add("base.pt replaced by an int: load_policy", replaced("base.pt", 7), load_policy)
    add("base.pt replaced by a str: load_run", replaced("base.pt", "base"), load_run)
    add("base.pt missing its state_dict key: load_policy", crafted("base.pt", lambda c: c.pop("state_dict")), load_policy)
    add("base.pt with an extra key: load_policy", crafted("base.pt", lambda c: c.update(extra=1)), load_policy)
    add("base.pt weight of another shape: resume", crafted("base.pt", lambda c: reshape_first(c["state_dict"])), resume)
    add("base.pt weights as float64: load_policy", crafted("base.pt", lambda c: c["state_dict"].update({k: v.double() for k, v in c["state_dict"].items()})), load_policy)
    add("base.pt NaN weight: resume", crafted("base.pt", lambda c: nan_first(c["state_dict"])), resume)
    add("base.pt from another run (OTHER_RUN): load_run", other("base.pt"), load_run)
    # noise_policy.pt (load_run reads it; resume does not)
    add("noise_policy.pt hidden=200000 (160 GB if built): load_run", crafted("noise_policy.pt", lambda c: c.update(hidden=200_000)), load_run)
    add("noise_policy.pt depth=10**7: load_run", crafted("noise_policy.pt", lambda c: c.update(depth=10**7)), load_run)
    add("noise_policy.pt replaced by a list: load_run", replaced("noise_policy.pt", [{}]), load_run)
    add("noise_policy.pt replaced by None: load_run", replaced("noise_policy.pt", None), load_run)
    add("noise_policy.pt of only {'state_dict': {}}: load_run", replaced("noise_policy.pt", {"state_dict": {}}), load_run)
    add("noise_policy.pt with an extra key: load_run", crafted("noise_policy.pt", lambda c: c.update(extra=1)), load_run)
    add("noise_policy.pt negative obs_dim: load_run", crafted("noise_policy.pt", lambda c: c.update(obs_dim=-39)), load_run)
    add("noise_policy.pt hidden as a str: load_run", crafted("noise_policy.pt", lambda c: c.update(hidden="32")), load_run)
    add("noise_policy.pt weight of another shape: load_run", crafted("noise_policy.pt", lambda c: reshape_first(c["state_dict"])), load_run)
    add("noise_policy.pt NaN weight: load_run", crafted("noise_policy.pt", lambda c: nan_first(c["state_dict"])), load_run)
    add("noise_policy.pt from another run (OTHER_RUN): load_run", other("noise_policy.pt"), load_run)
    add("noise_policy.pt of another run on the same base (its run id): load_run", crafted("noise_policy.pt", lambda c: c.update(run_id="0123456789abcdef")), load_run)
    add("noise_policy.pt and base.pt both from another run: load_run", other("noise_policy.pt", "base.pt"), load_run)
    add("noise_policy.pt from before run ids were recorded: load_run (loads, with a warning)", crafted("noise_policy.pt", lambda c: c.pop("run_id")), load_run,
        lambda p, s: "ACCEPTED" in p.stdout and "origin cannot be checked" in p.stderr)
    # session.pt
    add("session.pt of only {'format': 1}: resume", replaced("session.pt", {"format": 1}), resume)
    add("session.pt of only {'format': 1}: load_run", replaced("session.pt", {"format": 1}), load_run)
    add("session.pt replaced by a list: resume", replaced("session.pt", [1]), resume)
    add("session.pt negative adapter counter: resume", crafted("session.pt", lambda c: c["adapter"]["counters"].update(num_updates=-1)), resume)
    add("session.pt negative totals: resume", crafted("session.pt", lambda c: c["totals"].update(kept=-18)), resume)
    add("session.pt episode past the config's episodes: resume", crafted("session.pt", lambda c: c.update(episode=5)), resume)
    add("session.pt with an extra key: resume", crafted("session.pt", lambda c: c.update(extra=1)), resume)
    add("session.pt noise-policy weight of another shape: resume", crafted("session.pt", lambda c: reshape_first(c["adapter"]["objects"]["noise_policy"])), resume)
    add("session.pt noise-policy state missing a key: resume", crafted("session.pt", lambda c: c["adapter"]["objects"]["noise_policy"].popitem()), resume)
    add("session.pt noise-policy NaN weight: resume (training goes on from it)", crafted("session.pt", lambda c: nan_first(c["adapter"]["objects"]["noise_policy"])), resume)
    add("session.pt optimiser state of another shape: resume", crafted("session.pt", lambda c: c["adapter"]["objects"]["optimizer"]["state"][0].update(exp_avg=torch.zeros(2))), resume)
    add("session.pt torch generator state as float: resume", crafted("session.pt", lambda c: c["rng"].update(torch=c["rng"]["torch"].float())), resume)


# --- full buffers and exports ----------------------------------------------------------------------
GROWN = """
from pathlib import Path
from tensordict import TensorDict
from fdtorchrl import keys
from fdtorchrl.algorithms import build, make_config
from fdtorchrl.data.storage import check_buffers, prune_buffers
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
torch.manual_seed(0)
base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=39, action_dim=4, horizon=4, hidden=16, cond_dim=8, depth=1)).freeze()
where = Path(sys.argv[1])
def adapter(**settings):
    config = make_config("flowdagger", max_recon_error=None, max_noise_sq_norm=None, **settings)
    return build("flowdagger", base, obs_dim=39, config=config, storage_dir=where)
def batch(n, start=0, **fields):
    g = torch.Generator().manual_seed(start)
    td = {keys.OBS: torch.randn(n, 39, generator=g), keys.EXPERT_CHUNK: torch.rand(n, 4, 4, generator=g) * 2 - 1,
          keys.PROPOSED_ACTION: torch.zeros(n, 4, 4), keys.EPISODE: torch.zeros(n, dtype=torch.long), keys.STEP: torch.arange(start, start + n),
          keys.TIMESTAMP: torch.full((n,), 1.7e9, dtype=torch.float64)}
    return TensorDict({**td, **fields}, [n])
"""
KILLED_EXPORT = """
import os, signal
import fdtorchrl.data.corrections as c
class Killing:
    def dumps(self, *a, **k):
        os.kill(os.getpid(), signal.SIGKILL)  # killed mid-export: its data written, info.json not
c.json = Killing()
c.export_corrections(sys.argv[1], sys.argv[2])
"""
TWO_EXPORTS = """
import subprocess
argv = [sys.executable, sys.argv[1], "export", sys.argv[2], sys.argv[3]]
procs = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
done = [(p.wait(timeout=150), p.stderr.read()) for p in procs]
won = [rc for rc, _ in done].count(0)
lost = [err.strip() for rc, err in done if rc == 2 and err.strip().startswith("error:") and "\\n" not in err.strip() and ("exists" in err or "another export" in err)]
print("HANDLED" if won == 1 and len(lost) == 1 else f"ACCEPTED {done}", lost)
"""


def _checkpoint_dir(s, name: str) -> None:
    """The checkpoint names ``name`` for the corrections buffer, and the directory is renamed to match."""
    state = torch.load(s.run / "session.pt", weights_only=True)
    state["adapter"]["objects"]["corrections"]["fdtorchrl"]["dir"] = name
    (s.run / CORR).rename(s.run / "buffers" / name)
    torch.save(state, s.run / "session.pt")


def _killed_export(s) -> None:
    subprocess.run(api(KILLED_EXPORT, s.run, s.out), env=env(), capture_output=True, timeout=TIMEOUT_S)
    assert any(p.name.startswith(f".{s.out.name}.export-") for p in s.scratch.iterdir()), "the kill left no temporary copy"


def _stored_rows_match_totals(run: Path, more_than: int) -> bool:
    from fdtorchrl.data import load_corrections

    totals = json.loads((run / "metrics.json").read_text())["totals"]
    rows = load_corrections(run)[0].batch_size[0]
    return rows == totals["corrections"] - totals["rejected"] and rows > more_than


def capacity_cases(add) -> None:
    """Cases whose names contain ``capacity`` (a full buffer), and the export's loose ends."""
    add("capacity: 3,000 corrections into capacity 1,000, checkpointed and loaded back: all kept, checksummed", none, lambda s: api(
        GROWN + "a = adapter(capacity=1000)\nfor i in range(6):\n    a.observe_corrections(batch(500, 500 * i))\nstate = a.state_dict()\nprune_buffers(where, state)\n"
        "check_buffers(where, state)\nb = adapter(capacity=1000)\nb.load_state_dict(state)\nsteps = b.corrections[:][keys.STEP].tolist()\n"
        "ok = steps == list(range(3000)) and len(b.buffers.interventions) == 3000 and state['objects']['corrections']['fdtorchrl']['sha256'] is not None\n"
        "print('HANDLED' if ok else f'LOST {len(steps)} rows')", s.scratch / "buffers"), stdout_says("HANDLED"))
    add("capacity: a batch past max_capacity is refused before anything is written", none, lambda s: api(
        GROWN + "a = adapter(capacity=8, max_capacity=16)\na.observe_corrections(batch(12))\ntry:\n    a.observe_corrections(batch(8, 100))\n"
        "finally:\n    assert a.corrections[:][keys.STEP].tolist() == list(range(12)) and len(a.buffers.interventions) == 12, 'rows changed'\nprint('ACCEPTED')", s.scratch / "buffers"))
    add("capacity: a session whose corrections pass its configured capacity (--algo.capacity 4): every one stored", none,
        lambda s: [PY, RECIPE, *cli_settings(s.cache, s.new_run), "--algo.capacity", "4"], lambda p, s: _stored_rows_match_totals(s.new_run, 4))
    add("capacity: resume after config.json's capacity was lowered below the stored rows (2 more episodes)",
        lambda s: edit_json(s.run / "config.json", lambda d: (d["algo"].update(capacity=2), d.update(episodes=4))), resume, lambda p, s: _stored_rows_match_totals(s.run, 2))
    add("capacity: the checkpoint names a grown corrections directory of another capacity (corrections_x999): resume",
        lambda s: _checkpoint_dir(s, "corrections_x999"), resume)
    add("capacity: the checkpoint names the autonomous buffer's directory for the corrections: export",
        lambda s: (shutil.rmtree(s.run / "buffers" / "autonomous"), _checkpoint_dir(s, "autonomous")), export)
    add("capacity: observe_corrections with proposed_action = inf", none, lambda s: api(
        GROWN + "a = adapter()\nb = batch(4)\nb[keys.PROPOSED_ACTION][1] = float('inf')\na.observe_corrections(b)\nprint('ACCEPTED', len(a.corrections))", s.scratch / "buffers"))
    add("capacity: observe_corrections with timestamp = NaN", none, lambda s: api(
        GROWN + "a = adapter()\nb = batch(4)\nb[keys.TIMESTAMP][3] = float('nan')\na.observe_corrections(b)\nprint('ACCEPTED', len(a.corrections))", s.scratch / "buffers"))
    add("export loose end: killed mid-write, then exported again: its temporary copy is cleaned", _killed_export, export,
        lambda p, s: (s.out / "info.json").is_file() and not [q for q in s.scratch.iterdir() if q.name.startswith(f".{s.out.name}.")])
    add("export loose end: two exports into one OUT at once (one writes, the other is refused in one line)", none,
        lambda s: api(TWO_EXPORTS, SESSION, s.run, s.out), stdout_says("HANDLED"))
    add("export loose end: into RUN/buffers/x (the next resume would fail)", none, lambda s: [PY, SESSION, "export", str(s.run), str(s.run / "buffers" / "x")])
    add("export loose end: into RUN through a symlink and '..'", lambda s: (s.scratch / "link").symlink_to(s.run / "buffers"),
        lambda s: [PY, SESSION, "export", str(s.run), str(s.scratch / "link" / ".." / "x")])


# --- worker deaths -------------------------------------------------------------------------------
def worker_cases(add) -> None:
    """Cases where an evaluation worker dies or could not start; each ends in one error line (or runs in-process), never a hang.

    Each runs a user's script in SCRATCH on the pristine base cache; a dead worker's case is ``handled``
    when the script ends in one ``error:`` line, the run is checkpointed, and ``recipes/session.py
    resume`` then finishes it with every evaluation (the one the worker never returned included).
    """
    def script(body: str):
        return lambda s: (s.scratch / "user_recipe.py").write_text(WORKER_SETTINGS.format(root=s.scratch, cache=s.cache) + textwrap.dedent(body))

    def run_script(s):
        return [PY, str(s.scratch / "user_recipe.py")]

    guarded_run = textwrap.dedent("""
        def main():
            with exit_on_error():
                session = Session.create(config({hidden}))
            with exit_on(WorkerDied):
                session.run()

        if __name__ == "__main__":
            main()
    """)
    add("worker: an unguarded user script (a spawned evaluation worker would run it again) evaluates in-process",
        script("print('SR', Session.create(config()).run()['adapted_sr'])\n"), run_script,
        lambda p, s: "SR " in p.stdout and "evaluating in this process" in p.stderr and sorted(d.name for d in s.scratch.iterdir() if d.is_dir()) == ["export", "run", "user_run"])
    add("worker: an unguarded user script with backend='process' (its workers would run it again)",
        script("with exit_on_error():\n    Session.create(config(backend='process', workers=2))\n"), run_script, after=lambda s: "a run directory was written" if (s.scratch / "user_run").exists() else "")
    add("worker: the evaluation worker dies at start-up, the base larger than a pipe's buffer (was: the parent blocked writing it)",
        script("import os\nif __name__ == '__mp_main__':\n    os._exit(3)\n" + guarded_run.format(hidden="hidden=128")), run_script, worker_died_then_resumed, on_error=True)
    add("worker: the evaluation worker is killed (SIGKILL) after the first episode",
        script("import multiprocessing, os, signal\nfrom fdtorchrl.algorithms.flowdagger import FlowDAgger\n_update = FlowDAgger.update\n"
               "def update(self):\n    for child in multiprocessing.active_children():\n        os.kill(child.pid, signal.SIGKILL)\n    return _update(self)\n"
               "FlowDAgger.update = update\n" + guarded_run.format(hidden="")), run_script, worker_died_then_resumed, on_error=True)
    add("worker: the evaluation env factory raises in the worker only",
        script("import os\nfrom fdtorchrl.envs import TaskEnv\nPARENT = os.getpid() if __name__ == '__main__' else None\n"
               "class Env(TaskEnv):\n    def batched(self, num_envs):\n        if __name__ != '__main__':\n            raise OSError('no simulator licence in this process')\n        return super().batched(num_envs)\n"
               + guarded_run.format(hidden="").replace("Session.create(config())", "Session.create(config(), env_fn=Env('assembly-v3', max_episode_steps=40))")),
        run_script, worker_died_then_resumed, on_error=True)

    # a session killed in its first episode (before this checkpointed at episode 0, resume needed --restart)
    add("worker: a session killed (SIGKILL) during its first episode: resume", none, lambda s: api(KILL_IN_FIRST_EPISODE, RECIPE, SESSION, s.scratch, s.cache),
        stdout_says("HANDLED"))
    # the refusal of a planted pickle gives no advice to load it unsafely
    add("base.pt replaced by a pickle with a payload: load_policy refuses it as untrusted, without torch's weights_only=False advice",
        lambda s: torch.save({"family": PayloadMarker(s.marker)}, s.run / "base.pt"),
        lambda s: api("from fdtorchrl.policies import load_policy\ntry:\n    load_policy(sys.argv[1])\nexcept ValueError as err:\n"
                      "    print('HANDLED' if 'not trusted' in str(err) and 'weights_only' not in str(err) else f'ADVICE {err}')\n", s.run / "base.pt"),
        stdout_says("HANDLED"))


KILL_IN_FIRST_EPISODE = """
import os, signal, subprocess, time
from pathlib import Path
recipe, session_py, scratch, cache = sys.argv[1:5]
run = Path(scratch) / "killed_run"
argv = [sys.executable, recipe, "--episodes", "2", "--eval_every", "2", "--eval_episodes", "1", "--max_episode_steps", "40", "--takeover_steps", "12",
        "--base.num_demos", "2", "--base.train_steps", "30", "--base.hidden", "32", "--base.depth", "1", "--base.batch_size", "32",
        "--algo.updates_per_episode", "2", "--algo.batch_size", "16", "--algo.hidden", "32", "--algo.max_recon_error", "1.0",
        "--run_dir", str(run), "--cache_dir", cache, "--progress", "False", "--logger", ""]
proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
deadline = time.time() + 60
while time.time() < deadline and not (run / "session.pt").exists() and proc.poll() is None:
    time.sleep(0.02)
os.kill(proc.pid, signal.SIGKILL)  # the first episode is under way (or not yet begun): no episode was checkpointed
proc.wait(timeout=30)
episodes_before = len((run / "episodes.jsonl").read_text().splitlines()) if (run / "episodes.jsonl").exists() else 0
done = subprocess.run([sys.executable, session_py, "resume", str(run)], capture_output=True, text=True, timeout=90)
ok = done.returncode == 0 and (run / "metrics.json").is_file() and episodes_before == 0
print("HANDLED" if ok else f"NOT RESUMED exit {done.returncode}: {done.stderr.strip().splitlines()[-1:] or ''} (episodes before {episodes_before})")
"""


WORKER_SETTINGS = """
import sys
from fdtorchrl import ExperimentConfig, Session
from fdtorchrl.cli import exit_on, exit_on_error
from fdtorchrl.logs import quiet_logs
from fdtorchrl.pretrain import PretrainConfig
from fdtorchrl.workers import WorkerDied
quiet_logs()

def config(hidden=32, **overrides):
    return ExperimentConfig(
        task="assembly-v3", episodes=2, eval_every=2, eval_episodes=2, max_episode_steps=40, gate="random", random_takeover=(2, 10), takeover_steps=12,
        base=PretrainConfig(num_demos=2, train_steps=30, hidden=hidden, depth=1, batch_size=32),
        algo={{"updates_per_episode": 2, "batch_size": 16, "successful_only": False, "hidden": 32, "max_recon_error": 1.0, "max_noise_sq_norm": None}},
        run_dir="{root}/user_run", cache_dir="{cache}", progress=False, logger="", **overrides)
"""


def worker_died_then_resumed(proc, s) -> str:
    """What is wrong after a dead worker's script (``""`` when nothing): its run is checkpointed and resumes whole."""
    run = s.scratch / "user_run"
    if "evaluation worker process died" not in proc.stderr:
        return "the error does not say that the evaluation worker died"
    if not (run / "session.pt").is_file():
        return "no checkpoint was left"
    proc = run_cmd([PY, SESSION, "resume", str(run)])
    if proc.returncode != 0:
        return f"resume failed: {(proc.stderr.strip().splitlines() or ['?'])[-1][:120]}"
    evals = [e["episode"] for e in json.loads((run / "metrics.json").read_text())["evaluations"]]
    return "" if evals == [0, 2] else f"resumed evaluations {evals}, expected [0, 2]"


def keys_obs() -> str:
    from fdtorchrl import keys

    return keys.OBS


def flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[0] ^= 0x01
    path.write_bytes(bytes(data))


def stray_run_dir(s) -> str:
    return "a run directory was left behind" if s.new_run.exists() else ""


def episodes_log_recovered(proc, s) -> bool:
    """A cut or garbled last line is what a kill leaves: resumed, the log must parse again line by line."""
    try:
        [json.loads(line) for line in (s.run / "episodes.jsonl").read_text().splitlines()]
        return True
    except (ValueError, UnicodeDecodeError):
        return False


# --- running a case -------------------------------------------------------------------------
@dataclasses.dataclass
class Scratch:
    scratch: Path
    run: Path
    export: Path
    other: Path
    cache: Path
    out: Path
    new_run: Path
    marker: Path


def scratch_for(pristine: dict[str, Path], i: int, work: Path) -> Scratch:
    d = work / f"case{i:02d}"
    shutil.copytree(pristine["run"], d / "run")
    shutil.copytree(pristine["export"], d / "export")
    return Scratch(d, d / "run", d / "export", pristine["other"], pristine["cache"], d / "out", d / "new_run", d / "code-ran")


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]), "OMP_NUM_THREADS": "1"}


def run_cmd(argv: list[str]) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(argv, env=env(), capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as err:
        return subprocess.CompletedProcess(argv, HANG, err.stdout or "", f"did not return within {TIMEOUT_S} s")


HANG = -1000  # run_cmd's return code for a command it killed at TIMEOUT_S


def classify(proc, case: Case, s: Scratch) -> tuple[str, str]:
    err_lines = [line for line in proc.stderr.splitlines() if line.strip()]
    errors = [line for line in err_lines if line.startswith("error:")]
    if proc.returncode == HANG:
        return "hang", proc.stderr
    if "Traceback (most recent call last)" in proc.stderr or proc.returncode not in (0, 2):
        return "traceback", (err_lines[-1] if err_lines else f"exit code {proc.returncode}")
    if proc.returncode == 2 and case.on_error:
        problem = case.accept(proc, s) if len(errors) == 1 else f"{len(errors)} error lines"
        return ("handled", errors[0]) if not problem else ("traceback", f"{errors[0] if errors else 'exit code 2'}; then: {problem}")
    if proc.returncode == 2:
        return ("refused", errors[0]) if errors else ("traceback", err_lines[-1] if err_lines else "exit code 2, nothing on stderr")
    ok = case.accept is not None and not case.on_error and case.accept(proc, s)  # a dead worker that exits 0 went unreported
    out_lines = [line for line in proc.stdout.splitlines() if line.strip()]
    return ("handled" if ok else "silent"), (out_lines[-1] if out_lines else "exit code 0, nothing printed")[:300]


def run_locked(s: Scratch) -> tuple[subprocess.CompletedProcess, str]:
    """Another process holds the lock (as a running session does); ``resume`` must be refused."""
    holder = "import sys, time; from fdtorchrl.io import RunLock; RunLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(120)"
    proc = subprocess.Popen([PY, "-c", holder, str(s.run)], env=env(), stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        before = snapshot(s.run, s.export)
        done = run_cmd(resume(s))
        return done, before
    finally:
        proc.kill()
        proc.wait()


def run_two(s: Scratch) -> tuple[str, str, bool]:
    """Two ``resume`` processes on a session with 58 episodes to go: one must run, the other be refused."""
    edit_json(s.run / "config.json", lambda d: d.update(episodes=60))
    first = subprocess.Popen(resume(s), env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lock = s.run / "session.lock"
    t0 = time.time()
    while time.time() - t0 < TIMEOUT_S and first.poll() is None and not (lock.exists() and lock.read_text().strip()):
        time.sleep(0.05)
    second = run_cmd(resume(s))
    try:
        out, err = first.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        first.kill()
        first.communicate()
        return "hang", f"the first resume did not return within {TIMEOUT_S} s", True
    refused = second.returncode == 2 and "in use by process" in second.stderr and "Traceback" not in second.stderr
    first_ok = first.returncode == 0 and "Traceback" not in err
    msg = [line for line in second.stderr.splitlines() if line.startswith("error:")]
    if first_ok and refused:
        return "handled", (msg[0] if msg else ""), True
    if "Traceback" in err or "Traceback" in second.stderr:
        return "traceback", (err + second.stderr).strip().splitlines()[-1], True
    return "silent", f"first exit {first.returncode}, second exit {second.returncode}: {second.stderr.strip()[:200]}", True


def run_case(i: int, case: Case, pristine: dict[str, Path], work: Path) -> dict:
    s = scratch_for(pristine, i, work)
    case.tamper(s)
    t0 = time.perf_counter()
    if case.command == "two":
        before = snapshot(s.run, s.export)
        outcome, message, bytes_changed = run_two(s)
        command = "python recipes/session.py resume RUN & python recipes/session.py resume RUN  (config episodes raised from 2 to 60)"
        row = {"outcome": outcome, "message": message, "bytes_changed": bytes_changed, "files_changed": ["the first resume's own episodes"]}
    else:
        if case.command == "locked":
            proc, before = run_locked(s)
            command = "python recipes/session.py resume RUN  (another process holds RUN/session.lock)"
        else:
            argv = case.command(s)
            before = snapshot(s.run, s.export)
            proc = run_cmd(argv)
            command = display(argv, s)
        after = snapshot(s.run, s.export)
        outcome, message = classify(proc, case, s)
        files = changed(before, after)
        extra = case.after(s) if case.after is not None else ""
        if extra:
            files.append(extra)
        row = {"outcome": outcome, "message": message, "bytes_changed": bool(files), "files_changed": files}
        if case.command != "locked" and outcome == "refused" and s.out.exists() and case.name != "export into an existing directory":
            row["files_changed"].append("OUT_DIR written")
            row["bytes_changed"] = True
    row = {"name": case.name, "command": command, **row, "message": shorten(row["message"], s), "payload_ran": s.marker.exists(), "wall_s": round(time.perf_counter() - t0, 1)}
    shutil.rmtree(s.scratch, ignore_errors=True)
    return row


def shorten(text: str, s: Scratch) -> str:
    """``text`` with this machine's paths replaced by RUN / EXPORT / OUT / SCRATCH / ... (nothing machine-specific is written)."""
    text = text.replace(str(ROOT) + os.sep, "")
    for path, name in [(s.out, "OUT"), (s.new_run, "NEW_RUN"), (s.run, "RUN"), (s.export, "EXPORT"), (s.scratch, "SCRATCH"), (s.cache, "CACHE"), (s.other, "OTHER_RUN"), (s.cache.parent, "PRISTINE")]:
        text = text.replace(str(path), name)
    return text


def display(argv: list[str], s: Scratch) -> str:
    """The command as a user would type it, scratch paths shortened to RUN / EXPORT / OUT / SCRATCH."""
    if argv[:2] == [PY, "-c"]:
        body = "\n".join(line[4:] for line in argv[2].split("try:\n", 1)[1].split("\nexcept", 1)[0].splitlines())
        body = body.replace(FLOWDAGGER.strip(), "[a tiny FlowDAgger adapter holding 4 corrections; batch(): 4 more]")
        body = body.replace(GROWN.strip(), "[adapter(**settings): a tiny FlowDAgger adapter on SCRATCH/buffers; batch(n, start): n corrections]")
        body = body.replace(TELEOP.strip().split("device.push")[0].strip(), "[a TeleopOperator on a QueueDevice]")
        body = body.split("\nout = op.act")[0] + " ; [act, then check nothing was taken over and the event was counted]" if "op.act" in body else body
        shown = " ; ".join(line.strip() for line in body.splitlines() if line.strip())
        argv = ["python", "-c", f'"{shown}"', *argv[3:]]
    text = " ".join(["python" if a == PY else a for a in argv])
    text = shorten(text, s)
    cut = text.find(" --eval_every")
    return text[:cut] + " [tiny settings]" if cut > 0 else text


def table(d: dict) -> str:
    rows, counts, total = d["cases"], d["totals"], d["wall_s"]
    goal = (f"Goal: 0 payloads run, 0 silent acceptances, 0 bytes changed by a refused command, 0 raw tracebacks, 0 hangs (a case not back within {d['timeout_s']} s). "
            f"Measured: **{d['payloads_run']} payloads run, {counts['silent']} silent, {d['refused_with_bytes_changed']} refused commands that changed bytes, {counts['traceback']} tracebacks, "
            f"{counts['hang']} hangs** over {len(rows)} cases ({total / 60:.1f} min).")
    esc = lambda t: str(t).replace("|", "\\|")  # noqa: E731
    esc_message = lambda t: esc(t).replace("][", "]\\[")  # noqa: E731  (a["k"]["j"] is no reference link, in any renderer)
    return "\n".join([
        f"## Integrity attack suite ({len(rows)} cases)",
        "",
        goal,
        "",
        "Totals: " + ", ".join(f"{k} {v}" for k, v in counts.items()) + ".",
        "",
        "Each case copies one tiny recorded session (RUN, 2 episodes of assembly-v3) and its export (EXPORT) to a fresh scratch directory, "
        "damages them, runs the command as a subprocess and hashes every file of RUN and EXPORT before and after. `session.lock` is left out "
        "of the comparison only when it existed and was empty both before and after. `OTHER_RUN` is a second session (seed 1, 1 episode).",
        "",
        "| # | case | command | outcome | message (first line) | bytes changed | payload ran |",
        "|---|---|---|---|---|---|---|",
        *[f"| {i + 1} | {esc(r['name'])} | `{esc(r['command'])}` | **{r['outcome']}** | {esc_message(r['message'][:220])} | "
          f"{r['bytes_changed']}{' (' + esc(', '.join(r['files_changed'])) + ')' if r['files_changed'] else ''} | {r['payload_ran']} |" for i, r in enumerate(rows)],
    ])


def main() -> None:
    p = harness.parser(__doc__, "integrity")
    p.add_argument("--only", default="", help="run only the cases whose name contains this")
    args = harness.parse(p, smoke={"only": "garbage line appended"})
    work = Path(tempfile.mkdtemp(prefix="fdtorchrl-integrity-"))
    t0 = time.perf_counter()
    try:
        pristine = record(work / "pristine")
        print(f"recorded the session and its export in {time.perf_counter() - t0:.0f} s", flush=True)
        rows = []
        for i, case in enumerate(c for c in _cases() if args.only in c.name):
            rows.append(run_case(i, case, pristine, work))
            r = rows[-1]
            print(f"  {r['outcome']:9s} {r['name']} ({r['wall_s']} s): {r['message'][:140]}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    counts = {k: sum(r["outcome"] == k for r in rows) for k in ("refused", "handled", "silent", "traceback", "hang")}
    payload = {"settings": {"only": args.only}, "totals": counts, "payloads_run": sum(r["payload_ran"] for r in rows),
               "refused_with_bytes_changed": sum(r["bytes_changed"] for r in rows if r["outcome"] == "refused"), "hangs": counts["hang"], "timeout_s": TIMEOUT_S,
               "wall_s": time.perf_counter() - t0, "cases": rows}
    harness.write("integrity" if not args.only else "integrity_partial", payload)


if __name__ == "__main__":
    main()
