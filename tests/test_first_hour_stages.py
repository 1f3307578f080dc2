"""Every stage says what it does: the pretraining line, pretraining and session times apart, each algorithm's own rows."""
import logging

import pytest

from fdtorchrl.checkpoints import check_session
from fdtorchrl.experiment import format_summary
from fdtorchrl.io import CHECKPOINT, safe_torch_load
from fdtorchrl.pretrain import cache_path, load_or_pretrain
from fdtorchrl.session import FORMAT, Session
from tiny import tiny_config


def test_pretraining_and_a_cache_hit_name_the_base_its_steps_and_the_cache_path(tmp_path, caplog, capsys):
    cfg = tiny_config(tmp_path).base
    path = cache_path(cfg, tmp_path)
    with caplog.at_level(logging.INFO, logger="fdtorchrl.pretrain"):
        load_or_pretrain(cfg, cache_dir=tmp_path, progress=False)
    said = "\n".join(r.getMessage() for r in caplog.records if r.name == "fdtorchrl.pretrain")
    for words in ("flow_matching base (hidden 32, depth 1", "assembly-v3 (2 scripted demos)", "30 training steps", str(path), "pretrained in"):
        assert words in said, (words, said)
    assert capsys.readouterr().err == ""  # without progress nothing reaches the console
    load_or_pretrain(cfg, cache_dir=tmp_path, progress=True)  # a cache hit, said on the console beside the progress bars
    err = capsys.readouterr().err
    assert "cached" in err and "30 training steps" in err and str(path) in err, err


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A FlowDAgger session that pretrains its base, then an SFT session on the same cache (a cache hit)."""
    tmp = tmp_path_factory.mktemp("stages")
    flow = Session.create(tiny_config(tmp / "flow", cache_dir=str(tmp / "cache"))).run()
    sft_cfg = tiny_config(tmp / "sft", cache_dir=str(tmp / "cache"), algorithm="sft", algo={"updates_per_episode": 4, "batch_size": 16})
    sft = Session.create(sft_cfg).run()
    return flow, sft


@pytest.mark.slow
def test_the_summary_reports_pretraining_and_session_times_apart(runs):
    flow, sft = runs
    assert flow["base_origin"] == "pretrained" and flow["pretrain_s"] > 0
    assert sft["base_origin"] == "cached" and sft["pretrain_s"] == 0
    lines = dict(line.split("  ", 1) for line in format_summary(flow).splitlines())
    assert lines["pretraining"].strip() == f"{flow['pretrain_s']:.0f} s"
    assert lines["session time"].strip() == f"{flow['wall_time_s']:.0f} s"
    assert "none (cached base)" in format_summary(sft)
    path = flow["run_dir"] + "/" + CHECKPOINT  # what a resumed session reports comes from its checkpoint
    state = check_session(path, safe_torch_load(path), FORMAT)
    assert state["pretrain"] == {"origin": "pretrained", "s": flow["pretrain_s"]}


@pytest.mark.slow
def test_each_algorithm_summary_shows_only_its_own_rows(runs):
    flow, sft = runs
    assert "inverted chunks kept / dropped" in format_summary(flow)
    assert "inverted chunks kept / dropped" not in format_summary(sft)
    assert "interventions" not in format_summary(sft)  # SFT learns from demonstrations: no takeovers
    assert "chunks stored for regression" in format_summary(sft) and "chunks stored for regression" not in format_summary(flow)
    # a metrics.json from before "reported" keeps the rows it always had
    legacy = {k: v for k, v in flow.items() if k not in ("reported", "pretrain_s", "base_origin")}
    assert "inverted chunks kept / dropped" in format_summary(legacy) and "not recorded" in format_summary(legacy)
