"""Worker processes never hang a session: an unguarded script, a worker that dies at start-up."""
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 240  # each script runs in seconds; a hang is what this bounds

SETTINGS = """
from fdtorchrl import ExperimentConfig, Session
from fdtorchrl.pretrain import PretrainConfig

def config(root, hidden=32, **overrides):
    return ExperimentConfig(
        task="assembly-v3", episodes=2, eval_every=2, eval_episodes=2, max_episode_steps=40, gate="random", random_takeover=(2, 10), takeover_steps=12,
        base=PretrainConfig(num_demos=2, train_steps=30, hidden=hidden, depth=2, batch_size=32),
        algo={"updates_per_episode": 2, "batch_size": 16, "successful_only": False, "hidden": 32, "max_recon_error": 1.0, "max_noise_sq_norm": None},
        run_dir=f"{root}/run", cache_dir=f"{root}/cache", progress=False, logger="", **overrides)
"""


def run_script(tmp_path: Path, body: str) -> subprocess.CompletedProcess:
    script = tmp_path / "user_recipe.py"
    script.write_text(SETTINGS + textwrap.dedent(body))
    env = {"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin", "MUJOCO_GL": "egl"}
    try:
        return subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the script hung for {TIMEOUT_S} s")


@pytest.mark.slow
def test_an_unguarded_script_runs_its_session_with_in_process_evaluation(tmp_path):
    """A recipe without `if __name__ == "__main__":`: a spawned evaluation worker would re-run it (and hit the run lock)."""
    proc = run_script(tmp_path, f"""
        metrics = Session.create(config({str(tmp_path)!r})).run()
        print("SR", metrics["adapted_sr"])
    """)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "SR " in proc.stdout
    assert "evaluating in this process" in proc.stderr and 'if __name__ == "__main__":' in proc.stderr
    assert "Traceback" not in proc.stderr
    assert [p.name for p in tmp_path.iterdir() if p.is_dir() and (p / "config.json").exists()] == ["run"]  # no second session was started
    assert [e["episode"] for e in json.loads((tmp_path / "run" / "metrics.json").read_text())["evaluations"]] == [0, 2]


def test_an_unguarded_script_is_refused_the_process_backend_in_one_line(tmp_path):
    proc = run_script(tmp_path, f"""
        Session.create(config({str(tmp_path)!r}, backend="process", workers=2)).run()
    """)
    assert proc.returncode != 0
    assert "backend='process' spawns workers that re-run" in proc.stderr and 'if __name__ == "__main__":' in proc.stderr
    assert not (tmp_path / "run").exists()  # refused before anything was written


@pytest.mark.slow
def test_an_evaluation_worker_dying_at_start_up_is_one_error_line_and_loses_nothing(tmp_path):
    """The worker dies while it imports the script (before reading what the parent sends it); with a base larger
    than a pipe's buffer the parent used to block forever writing it. Now: one line, a checkpoint, and resume goes on."""
    proc = run_script(tmp_path, f"""
        import os
        if __name__ == "__mp_main__":  # the spawned evaluation worker dies as it starts
            os._exit(3)

        def main():
            from fdtorchrl.cli import exit_on
            from fdtorchrl.workers import WorkerDied
            session = Session.create(config({str(tmp_path)!r}, hidden=128))  # a base of ~200 kB pickled
            with exit_on(WorkerDied):
                session.run()

        if __name__ == "__main__":
            main()
    """)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert len(errors) == 1 and "evaluation worker process died" in errors[0] and "resume" in errors[0]
    run = tmp_path / "run"
    assert (run / "session.pt").is_file()
    resumed = subprocess.run([sys.executable, str(ROOT / "recipes" / "session.py"), "resume", str(run)], cwd=tmp_path, capture_output=True, text=True,
                             timeout=TIMEOUT_S, env={"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    evals = json.loads((run / "metrics.json").read_text())["evaluations"]
    assert [e["episode"] for e in evals] == [0, 2]  # the evaluation the dead worker never returned ran again on resume


def test_a_script_edited_while_it_runs_is_read_as_it_started(tmp_path):
    """The stack's line numbers are those of the running code: lines added above the guard later do not move it."""
    script = tmp_path / "user_recipe.py"
    script.write_text(textwrap.dedent("""
        from pathlib import Path
        from fdtorchrl.workers import unguarded_main

        def main():
            print("first", unguarded_main())
            Path(__file__).write_text("\\n" * 40 + Path(__file__).read_text())  # the user edits the script
            print("edited", unguarded_main())

        if __name__ == "__main__":
            main()
    """))
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split("\n")[:2] == ["first None", "edited None"]
