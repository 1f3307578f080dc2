"""The benchmarks' harness (benchmarks/harness.py): every committed table renders from its json, cells resume,
coverage and provenance are stated. Nothing here runs a benchmark's compute."""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
import harness  # noqa: E402

# results whose md their script builds from more than the json (live measurements, attack-suite logs): not rendered
NOT_FROM_JSON = {"console"}
RENDERED = sorted(p.stem for p in (BENCH / "results").glob("*.json") if p.stem not in NOT_FROM_JSON)


@pytest.mark.parametrize("name", RENDERED)
def test_committed_md_is_rendered_from_its_json(name):
    payload = json.loads((BENCH / "results" / f"{name}.json").read_text())
    assert harness.render(name, payload) == (BENCH / "results" / f"{name}.md").read_text()


def test_every_result_has_a_producer():
    for path in (BENCH / "results").glob("*.json"):
        module = harness.PRODUCERS.get(path.stem) or max((p.stem for p in BENCH.glob("*.py") if path.stem.startswith(p.stem)), key=len, default=None)
        assert module is not None and (BENCH / f"{module}.py").is_file(), path.name


def test_a_finished_cell_is_read_back_not_run_again(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return {"value": len(calls)}

    path = tmp_path / "cells" / "a-s0.json"
    assert harness.cell(path, compute) == {"value": 1}
    assert harness.cell(path, compute) == {"value": 1} and len(calls) == 1
    assert not list(path.parent.glob("*.tmp"))  # written whole, then moved into place


def test_coverage_line_counts_the_missing_cells():
    assert harness.coverage(25, 27) == "**Coverage: 25 of 27 cells**"
    assert harness.coverage(3, 3, "base seeds") == "Coverage: 3 of 3 base seeds"


def test_provenance_names_machine_commit_and_date():
    m = harness.machine()
    assert {"cpu", "cores", "torch_threads", "python", "torch", "platform", "date", "commit"} <= set(m)
    assert m["commit"] == "unknown" or len(m["commit"].removesuffix("+dirty")) >= 7
    assert harness.header(m).endswith(f"commit {m['commit']}.")


def test_a_table_of_cells_from_several_sources_says_so_in_its_first_line():
    one = {"cells": [{"origin": "finished 2026-01-01 10:00 UTC"}, {"origin": "finished 2026-01-01 11:00 UTC"}]}
    assert harness.sources(one) == ["2 cells finished 2026-01-01 10:00 UTC to 2026-01-01 11:00 UTC"]
    two = {"cells": [*one["cells"], {"origin": "committed table of 2025-12-31 09:00 UTC"}]}
    assert harness.sources(two) == ["2 cells finished 2026-01-01 10:00 UTC to 2026-01-01 11:00 UTC", "1 cells committed table of 2025-12-31 09:00 UTC"]
    assert harness.sources({"cells": [{"kept_from": "2025-12-30"}, {"seed": 1}]}) == ["1 cells kept from 2025-12-30", "1 cells run for this table"]
    assert harness.sources({"cells": [{"seed": 0}, {"seed": 1}]}) == []
    payload = json.loads((BENCH / "results" / "method_comparison.json").read_text())
    assert harness.render("method_comparison", payload).splitlines()[0].endswith("library commit 2207abb).")


def test_smoke_writes_under_runs_smoke_and_leaves_the_committed_results(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(harness, "OUT", harness.OUT)
    monkeypatch.setattr(harness, "SMOKE", harness.SMOKE)
    p = harness.parser("A benchmark.", "x")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = harness.parse(p, smoke={"seeds": [0]}, argv=["--smoke"])
    assert args.seeds == [0] and args.runs == "runs/smoke/benchmark-x" and Path("runs/smoke/results") == harness.OUT and harness.SMOKE


def test_a_session_cell_with_no_finished_run_is_missing_when_only_finished_ones_are_read(tmp_path):
    from fdtorchrl.experiment import ExperimentConfig

    cfg = ExperimentConfig(run_dir=str(tmp_path / "run"), progress=False)
    assert harness.session(cfg, finished_only=True) is None
    (tmp_path / "run").mkdir()
    settings = json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    (tmp_path / "run" / "metrics.json").write_text(json.dumps({"settings": settings, "gain": 0.5}))
    assert harness.finished_run(cfg)["gain"] == 0.5  # finished with these settings: read back, not run
    (tmp_path / "run" / "metrics.json").write_text(json.dumps({"settings": {**settings, "episodes": 7}, "gain": 0.5}))
    assert harness.finished_run(cfg) is None  # finished with other settings: not this cell


def test_a_benchmark_at_a_commit_reruns_its_command_from_that_commits_worktree():
    import subprocess

    head = subprocess.run(["git", "-C", str(BENCH.parent), "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    tree, cmd, env = harness.at_commit("HEAD", ["--seeds", "0", "--commit", "HEAD", "--runs", "cells", "--smoke"], "cells", script="noise_targets.py")
    assert tree == harness.ROOT / "runs" / "worktrees" / head[:12]
    assert cmd[1:] == [str(tree / "benchmarks" / "noise_targets.py"), "--seeds", "0", "--smoke", "--runs", str(Path("cells").resolve())]
    assert env["PYTHONPATH"] == str(tree) and Path(env["FDTORCHRL_BENCH_RESULTS"]) == harness.OUT.resolve()
    with pytest.raises(SystemExit, match="is not a commit"):
        harness.at_commit("no-such-commit-x", [], "cells")


def test_operator_burden_counts_a_takeover_where_an_episodes_intervened_flag_turns_on():
    import torch
    from operator_robustness import takeover_starts

    on = torch.tensor([0, 1, 1, 0, 1, 1, 1, 0, 1], dtype=torch.bool)
    episode = torch.tensor([1, 1, 1, 1, 1, 2, 2, 2, 2])  # a takeover running on into the next episode counts again there
    assert takeover_starts(on, episode) == 4
    assert takeover_starts(torch.zeros(5, dtype=torch.bool), torch.ones(5)) == 0


def test_operator_robustness_takes_a_session_the_committed_table_holds_instead_of_running_it(tmp_path, monkeypatch):
    import operator_robustness as orb

    results, runs = tmp_path / "results", tmp_path / "runs"
    results.mkdir()
    monkeypatch.setattr(harness, "RESULTS", results)
    monkeypatch.setattr(harness, "OUT", results)
    name = Path(orb.config("assembly-v3", "flowdagger", "perfect", 0, episodes=50, runs=str(runs)).run_dir).name
    row = {"session": name, "base_sr": 0.4, "adapted_sr": 0.9, "gain": 0.5, "operator_steps": 10, "curve": [[0, 0, 0.4], [50, 10, 0.9]],
           "steps_to_0.8": 10, "takeovers_per_episode": 1.0, "origin": "finished 2026-12-24 09:00 UTC"}
    cell = {"method": "flowdagger", "task": "assembly-v3", "operator": "perfect", "seed": 0, **row}
    (results / "operator_robustness.json").write_text(json.dumps({"machine": {"commit": "abc1234"}, "cells": [cell]}))
    (runs / "expert").mkdir(parents=True)
    (runs / "expert" / "perfect-assembly-v3-e20.json").write_text('{"sr": 1.0}')  # the expert's SR cell, so nothing runs
    asked = []

    def session(cfg, *, finished_only=False, **kw):
        asked.append((Path(cfg.run_dir).name, finished_only))
        return None  # nothing finished in this checkout

    monkeypatch.setattr(harness, "session", session)
    grid = ["--tasks", "assembly-v3", "--operators", "perfect", "--seeds", "0", "--runs", str(runs)]
    orb.main([*grid, "--methods", "flowdagger", "frozen"])
    assert sorted(asked) == sorted([(name, True), (name.replace("flowdagger", "frozen"), False)])  # the kept one is only read back, the other runs
    out = json.loads((results / "operator_robustness.json").read_text())
    assert [{k: c[k] for k in cell if k != "origin"} for c in out["cells"]] == [{k: v for k, v in cell.items() if k != "origin"}]
    assert out["cells"][0]["origin"] == "kept from the table of commit abc1234" and out["operators"]["perfect"]["expert_sr"] == 1.0
    assert "1 of 2 cells" in (results / "operator_robustness.md").read_text()


def test_hil_keeps_the_cells_of_an_earlier_base_apart_from_its_table(tmp_path, monkeypatch):
    import argparse

    import hil

    monkeypatch.setattr(hil, "RESULTS", tmp_path)
    monkeypatch.setattr(harness, "OUT", tmp_path)
    old = {"algorithm": "flowdagger", "seed": 0, "base_sr": 0.56, "adapted_sr": 0.44, "gain": -0.12, "operator_steps": 697, "session_s": 81.0, "kept": 546, "off_support": 546}
    old_kept = {**old, "origin": "kept from 2026-12-24 00:16 UTC"}  # where it came from to that table: not a source of this one
    earlier_base = {**dataclasses.asdict(harness.task_base(harness.HIL_TASK)), "num_demos": 10}
    (tmp_path / "hil.json").write_text(json.dumps({"machine": {"date": "2026-12-24 03:05 UTC", "commit": "b36cf4b"}, "base": earlier_base, "cells": [old], "cells_detail": [old_kept]}))
    new = {**old, "base_sr": 0.44, "adapted_sr": 1.0, "gain": 0.56, "kept": 441, "off_support": 0}
    args = argparse.Namespace(algorithms=["flowdagger"], seeds=[0], episodes=50, eval_episodes=25, operator="env_scripted", disagreement_threshold=1.0, variants=[],
                              runs=str(tmp_path / "runs"), finished_only=False, bases=[])
    hil.report([new], [{"torch_threads": 1}], args, total=1)
    out = json.loads((tmp_path / "hil.json").read_text())
    assert out["cells"] == [{k: new[k] for k in hil.CELL_FIELDS}] and out["earlier_bases"][0]["cells"] == [old] and out["earlier_bases"][0]["commit"] == "b36cf4b"
    md = (tmp_path / "hil.md").read_text()
    assert "Cells from" not in md.splitlines()[0] and "Coverage: 1 of 1 cells" in md and "An earlier base (10 demos" in md and "546 of the 546 corrections" in md
    hil.report([new], [{"torch_threads": 1}], args, total=1)  # a rerun on the same base keeps the earlier one once
    assert len(json.loads((tmp_path / "hil.json").read_text())["earlier_bases"]) == 1


def test_hil_finished_only_takes_the_candidate_bases_from_the_committed_table_and_pretrains_nothing(tmp_path, monkeypatch):
    import argparse

    import hil

    monkeypatch.setattr(hil, "RESULTS", tmp_path)
    rows = [{"settings": b, "held_out_sr": 0.5} for b in hil.BASE_CANDIDATES]
    (tmp_path / "hil.json").write_text(json.dumps({"bases": rows}))
    monkeypatch.setattr(hil.hil_bases, "measure", lambda b: pytest.fail(f"measured {b}"))
    assert hil.candidate_bases(argparse.Namespace(finished_only=True, runs=str(tmp_path / "runs"))) == rows
    monkeypatch.setattr(hil.hil_bases, "measure", lambda b: {"settings": b, "held_out_sr": 0.9})  # a run measures (and keeps) each
    assert [r["held_out_sr"] for r in hil.candidate_bases(argparse.Namespace(finished_only=False, runs=str(tmp_path / "runs")))] == [0.9] * len(rows)


def test_operator_robustness_takes_the_experts_committed_sr_where_this_checkout_has_no_cell(tmp_path, monkeypatch):
    import operator_robustness as orb

    known = {"params": orb.MODELS["lag"][0], "episodes": 20, "per_task": {"assembly-v3": 0.15}}
    monkeypatch.setattr(orb, "measure", lambda *a: pytest.fail(f"measured {a}"))
    assert orb.expert_sr("lag", ["assembly-v3"], episodes=20, runs=str(tmp_path), known=known)["per_task"] == {"assembly-v3": 0.15}
    monkeypatch.setattr(orb, "measure", lambda *a: 0.5)  # another episode count is another measurement
    assert orb.expert_sr("lag", ["assembly-v3"], episodes=10, runs=str(tmp_path), known=known)["expert_sr"] == 0.5
