"""Pretrain (or load from cache) the frozen flow-matching base for a MetaWorld task.

    python recipes/pretrain_base.py                         # assembly-v3, main-job defaults
    python recipes/pretrain_base.py --task hammer-v3 --num_demos 30 --seed 1

Collects scripted-expert demonstrations with execution noise, trains the base
by flow matching, and caches it under $FDTORCHRL_CACHE (default
~/.cache/fdtorchrl); the main job then loads it instead of retraining.
"""
import logging
import sys

from fdtorchrl import PretrainConfig, from_cli, load_or_pretrain
from fdtorchrl.logs import quiet_logs
from fdtorchrl.pretrain import default_cache_dir


def main(argv: list[str]) -> None:
    cfg = from_cli(PretrainConfig(), argv, description=__doc__.split("\n\n")[0])  # --help lists every setting
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    quiet_logs()
    policy = load_or_pretrain(cfg)
    print(f"base for {cfg.task}: noise shape {policy.noise_shape}, K={policy.num_steps}, cache {default_cache_dir()}")


if __name__ == "__main__":
    main(sys.argv[1:])
