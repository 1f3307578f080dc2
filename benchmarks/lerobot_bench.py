"""LeRobot bases: the adapters on tiny random π0, π0.5, SmolVLA and diffusion policies, and
FlowDAgger / DSRL on a LeRobot DiffusionPolicy trained here on MetaWorld with LeRobot's own model and loss.

    python benchmarks/lerobot_bench.py adapters       # ~2 min: exactness, inversion MSE, ms per chunk
    python benchmarks/lerobot_bench.py images         # ~2 min: the same on the observation dict (two cameras, a task per sample)
    python benchmarks/lerobot_bench.py e2e            # per task: train the base (6-7 min beside two other processes on the 2 cores, 34 min at load 5-11), then 3 seeds x (FlowDAgger, DSRL)
    python benchmarks/lerobot_bench.py e2e --tasks hammer-v3 --seeds 0
    python benchmarks/lerobot_bench.py pixels         # per task: a base on a 48x48 camera plus proprioception (~15 min), then 3 seeds x FlowDAgger
    python benchmarks/lerobot_bench.py smolvla_pixels --seeds 0   # hammer-v3: a tiny random SmolVLA trained on the same pixel demos, then FlowDAgger

Runs in the ``[lerobot]`` environment (Python 3.12). Every cell is resumable: a trained base is a
LeRobot checkpoint directory under ``--runs`` (reloaded with ``from_pretrained``), a session's
``metrics.json`` is read back, a killed session continues from its checkpoint (the pixel part's
bases and sessions under ``--runs``/pixels). Writes
benchmarks/results/lerobot.{md,json} from every finished cell (coverage stated in the .md);
``report`` only rewrites them. (Not named lerobot.py: a script of that name would shadow the
lerobot package on sys.path.)
"""
from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import harness
import torch

RESULTS = Path(__file__).parent / "results"
TASKS = ["hammer-v3", "dial-turn-v3"]
SEEDS = [0, 1, 2]
ALGOS = {"flowdagger": {}, "dsrl": {}}
#: the LeRobot DiffusionPolicy trained from scripted demos (state-only MetaWorld observation, DDIM)
BASE = dict(
    n_obs_steps=1, horizon=8, n_action_steps=4, drop_n_last_frames=3, down_dims=(64, 128), diffusion_step_embed_dim=32,
    noise_scheduler_type="DDIM", num_inference_steps=10, pretrained_backbone_weights=None, optimizer_lr=1e-3, scheduler_warmup_steps=100,
)
DEMOS, DEMO_NOISE, TRAIN_STEPS, BATCH = 100, 0.3, 2000, 128
#: the pixel base: the same head on one rendered camera plus proprioception (no object state); LeRobot's ResNet-18
#: (no pretrained weights, group norm) on small images, sized to train in minutes on one CPU thread
PIX_CAMERA, PIX_SIZE = "corner", 48
PIX_BASE = dict(BASE, crop_shape=(44, 44), use_group_norm=True, spatial_softmax_num_keypoints=16)
PIX_STEPS, PIX_BATCH, PIX_DEMO_BATCH = 1500, 32, 20  # demos are collected PIX_DEMO_BATCH envs (renderers) at a time
#: per-task training steps where the default left the base's own SR out of room (0.15-0.85 on the 25 evaluation episodes)
PIX_TASK_STEPS: dict[str, int] = {"hammer-v3": 2500}  # 1500 steps: SR 0.12
LANG_TOKENS = 48  # the VLAs' tokenizer_max_length: a prefix of realistic length (48 tokens + 4 image patches vs 8 suffix tokens)


# --- adapters on tiny random instances ---------------------------------------------------------------
def adapters_part(out: dict, runs: Path) -> None:
    from fdtorchrl.inversion.per_step import euler_reverse, fixed_point
    from fdtorchrl.policies import lerobot_tiny as tiny
    from fdtorchrl.policies.base import GenerativePolicy
    from fdtorchrl.policies.lerobot import LeRobotDiffusionPolicy, LeRobotFlowPolicy

    class Uncached(GenerativePolicy):
        """The same base with the prefix recomputed at every velocity call (cond = the observations)."""

        def __init__(self, base):
            super().__init__()
            self.base, self.noise_shape, self.num_steps = base, base.noise_shape, base.num_steps

        def encode(self, obs):
            return obs

        def velocity(self, x, t, obs):
            return self.base.velocity(x, t, self.base.encode(obs))

        def step_coefficients(self, dtype=torch.float64):
            return self.base.step_coefficients(dtype)

    def timed(fn, reps=3):
        fn()
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        return best

    n = 8
    for name in ["pi0", "pi05", "smolvla", "diffusion"]:
        cell = runs / "adapters" / f"{name}.json"
        if cell.is_file():
            out["adapters"][name] = json.loads(cell.read_text())
            continue
        policy = getattr(tiny, f"tiny_{name}")()
        if name == "diffusion":
            base = LeRobotDiffusionPolicy(policy)
        else:
            base = LeRobotFlowPolicy(policy, language_tokens=torch.arange(3, 3 + LANG_TOKENS))
        base.freeze()
        gen = torch.Generator().manual_seed(0)
        obs = torch.rand(n, base.obs_dim, generator=gen)
        noise = torch.randn(n, *base.noise_shape, generator=gen)
        with torch.no_grad():
            diff = (base.sample(obs, noise) - base.reference_sample(obs, noise)).abs().max().item()
            cond = base.encode(obs)
            final = base.sample_from_cond(cond, noise)
            fp = fixed_point(base, cond, final, num_iters=5)
            lag = euler_reverse(base, cond, final)
            slow = Uncached(base)
            row = {
                "max_abs_diff": diff,
                "fp_mse": (fp.noise - noise).pow(2).mean().item(),
                "reverse_mse": (lag.noise - noise).pow(2).mean().item(),
                "ms_sample": 1e3 * timed(lambda: base.sample(obs, noise)) / n,
                "ms_invert_cached": 1e3 * timed(lambda: fixed_point(base, base.encode(obs), final, num_iters=5)) / n,
                "ms_invert_uncached": 1e3 * timed(lambda: fixed_point(slow, obs, final, num_iters=5), reps=1) / n,
                "params_M": sum(p.numel() for p in base.parameters()) / 1e6,
                "noise_shape": list(base.noise_shape),
                "action_shape": list(base.action_shape),
            }
            if name != "diffusion":  # which noise dims steer: the executed chunk's response to resampling each part
                live = base.noise_mask()
                other = torch.randn(n, *base.noise_shape, generator=gen)
                chunk = base.sample(obs, noise)
                row["chunk_change_live_resampled"] = (base.sample(obs, torch.where(live, other, noise)) - chunk).pow(2).mean().item()
                row["chunk_change_padded_resampled"] = (base.sample(obs, torch.where(live, noise, other)) - chunk).pow(2).mean().item()
        out["adapters"][name] = row
        cell.parent.mkdir(parents=True, exist_ok=True)
        cell.write_text(json.dumps(row, indent=2))
        print(name, {k: (f"{v:.3g}" if isinstance(v, float) else v) for k, v in row.items()}, flush=True)


def images_part(out: dict, runs: Path) -> None:
    """Exactness and inversion on the observation dict: two uint8 cameras, a different instruction per sample, LeRobot's own processors."""
    from fdtorchrl.inversion.per_step import euler_reverse, fixed_point
    from fdtorchrl.policies import lerobot_tiny as tiny

    for name in ["pi0", "pi05", "smolvla", "diffusion"]:
        cell = runs / "adapters_images" / f"{name}.json"
        if cell.is_file():
            out["adapters_images"][name] = json.loads(cell.read_text())
            continue
        base = tiny.tiny_image_base(name)
        obs = tiny.tiny_observation(base, 3, seed=0)
        noise = torch.randn(3, *base.noise_shape, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            diff = (base.sample(obs, noise) - base.reference_sample(obs, noise)).abs().max().item()
            cond = base.encode(obs)
            final = base.sample_from_cond(cond, noise)
            fp, lag = fixed_point(base, cond, final), euler_reverse(base, cond, final)
        row = {
            "max_abs_diff": diff, "fp_mse": (fp.noise - noise).pow(2).mean().item(), "reverse_mse": (lag.noise - noise).pow(2).mean().item(),
            "cameras": [".".join(k[1:]) for k in base.observation_spec.keys(True, True) if isinstance(k, tuple) and k[0] == "images"],
            "image_shape": list(tiny.CAMERA_IMAGE), "per_sample_task": base.reads_language and len(set(obs["task"].tolist())) == 3,
            "fp_iters": fp.nfe.double().mean().item() / base.num_steps, "fp_iters_max_chunk": fp.nfe.max().item() / base.num_steps,
            "fp_converged": bool(fp.converged.all()), "num_steps": base.num_steps, "feature_dim": base.feature_dim,
            "preprocessor": [type(step).__name__ for step in base.preprocessor.steps],
        }
        out["adapters_images"][name] = row
        cell.parent.mkdir(parents=True, exist_ok=True)
        cell.write_text(json.dumps(row, indent=2))
        print(name, {k: (f"{v:.3g}" if isinstance(v, float) else v) for k, v in row.items()}, flush=True)


# --- end to end: a LeRobot DiffusionPolicy trained on MetaWorld demos ---------------------------------
def _stats(obs: torch.Tensor, min_range: float = 0.05) -> dict:
    lo, hi = obs.amin(0), obs.amax(0)
    pad = (min_range - (hi - lo)).clamp_min(0) / 2  # near-constant dims get a minimum range
    return {"min": lo - pad, "max": hi + pad}


def train_base(task: str, path: Path, *, seed: int = 0) -> dict:
    """Scripted noisy demos of ``task`` -> a LeRobot DiffusionPolicy trained with its own loss; saved with ``save_pretrained``."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

    from fdtorchrl import keys
    from fdtorchrl.envs import make_env
    from fdtorchrl.operators.scripted import scripted_expert
    from fdtorchrl.pretrain import collect_demos, demo_chunks

    info_file = path / "fdtorchrl_train.json"
    if info_file.is_file():
        return json.loads(info_file.read_text())
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    env = make_env(task, num_envs=DEMOS, max_episode_steps=300)
    rollout = collect_demos(scripted_expert(task), env, max_steps=300, noise_std=DEMO_NOISE, seed=seed)
    env.close()
    data = demo_chunks(rollout, BASE["horizon"], labels="executed")
    obs, chunks = data.get(keys.OBS), data.get(keys.EXPERT_CHUNK)
    state, env_state = obs[:, :4], obs[:, 4:]
    cfg = DiffusionConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (4,)), "observation.environment_state": PolicyFeature(FeatureType.ENV, (obs.shape[1] - 4,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (chunks.shape[-1],))}, device="cpu", **BASE,
    )
    stats = {"observation.state": _stats(state), "observation.environment_state": _stats(env_state),
             "action": {"min": -torch.ones(chunks.shape[-1]), "max": torch.ones(chunks.shape[-1])}}
    policy = DiffusionPolicy(cfg)
    pre, post = make_diffusion_pre_post_processors(cfg, dataset_stats=stats)
    norm = pre({"observation.state": state, "observation.environment_state": env_state, "action": chunks})
    s_n, e_n, a_n = norm["observation.state"][:, None], norm["observation.environment_state"][:, None], norm["action"]
    losses = _fit(policy, cfg, {"observation.state": s_n, "observation.environment_state": e_n, "action": a_n}, steps=TRAIN_STEPS, batch=BATCH, seed=seed)
    return _save_base(policy, (pre, post), path, {"task": task, "demo_chunks": int(obs.shape[0]), "train_steps": TRAIN_STEPS, "final_loss": statistics.mean(losses[-100:]),
                                                  "train_s": time.perf_counter() - t0, "clip_sample": cfg.clip_sample})


def _fit(policy, cfg, data: dict, *, steps: int, batch: int, seed: int, clip_grad: bool = False) -> list[float]:
    """LeRobot's own loss, optimiser and LR schedule on normalised ``data`` (observations ``[N, n_obs_steps, ...]`` or ``[N, ...]``,
    ``action`` ``[N, horizon, A]``); ``clip_grad``: clip the gradient norm at the preset's ``grad_clip_norm``, as LeRobot's training loop does."""
    preset = cfg.get_optimizer_preset()
    opt = preset.build(policy.get_optim_params())
    sched = cfg.get_scheduler_preset().build(opt, num_training_steps=steps)
    gen = torch.Generator().manual_seed(seed)
    n = data["action"].shape[0]
    policy.train()
    losses = []
    for _ in range(steps):
        idx = torch.randint(0, n, (batch,), generator=gen)
        loss, _ = policy.forward({**{k: v[idx] for k, v in data.items()}, "action_is_pad": torch.zeros(batch, data["action"].shape[1], dtype=torch.bool)})
        opt.zero_grad()
        loss.backward()
        if clip_grad:
            torch.nn.utils.clip_grad_norm_(policy.parameters(), preset.grad_clip_norm)
        opt.step()
        sched.step()
        losses.append(loss.item())
    policy.eval()
    return losses


def _save_base(policy, processors, path: Path, info: dict) -> dict:
    """``save_pretrained`` of the policy and its processors, then its training record (written last: it marks the base finished)."""
    path.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(path)
    for proc in processors:
        proc.save_pretrained(path)
    info = {**info, "params_M": sum(p.numel() for p in policy.parameters()) / 1e6}
    (path / "fdtorchrl_train.json").write_text(json.dumps(info, indent=2))
    return info


def clip_effect(task: str, path: Path) -> dict:
    """SR of the base over the 25 evaluation episodes with LeRobot's own (clipping) sampler and with the adapter's (no clipping)."""
    from fdtorchrl.envs import TaskEnv
    from fdtorchrl.evaluation import Evaluation
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.base import GenerativePolicy
    from fdtorchrl.policies.lerobot import from_pretrained
    from fdtorchrl.policies.steered import SteeredPolicy

    done = path / "fdtorchrl_clip.json"
    if done.is_file():
        return json.loads(done.read_text())
    base = from_pretrained(path, clip_sample="off").freeze()

    class LeRobotSampler(GenerativePolicy):
        noise_shape, num_steps = base.noise_shape, base.num_steps
        action_shape = base.action_shape

        def encode(self, obs):
            return obs

        def velocity(self, x, t, cond):
            raise NotImplementedError

        def sample(self, obs, noise):
            return base.reference_sample(obs, noise)

    res = {}
    for name, policy in (("adapter_no_clip", base), ("lerobot_clip", LeRobotSampler())):
        ev = Evaluation(TaskEnv(task), policy, episodes=25, seed=10_000, execute_steps=4, max_steps=300)
        res[name] = ev.run(SteeredPolicy(policy, StandardNormalNoise(policy.noise_shape, generator=torch.Generator().manual_seed(10_000)))).success_rate
        ev.close()
    done.write_text(json.dumps(res, indent=2))
    return res


def load_diffusion(path: Path):
    """The adapter of a diffusion base trained here (sampled without clipping)."""
    from fdtorchrl.policies.lerobot import from_pretrained

    return from_pretrained(path, clip_sample="off")


def session_cell(task: str, algo: str, seed: int, base_path: Path, runs: Path, *, episodes: int, env_base: dict | None = None, load=load_diffusion) -> dict:
    """One session on the LeRobot base at ``base_path``, loaded by ``load`` (``env_base``: the ``ExperimentConfig.base`` settings that give the env its cameras)."""
    from fdtorchrl.experiment import ExperimentConfig
    from fdtorchrl.session import CHECKPOINT, Session

    run_dir = runs / f"{task}-{algo}-e{episodes}-s{seed}"
    if (run_dir / "metrics.json").is_file():
        return json.loads((run_dir / "metrics.json").read_text())
    base = load(base_path)
    if (run_dir / CHECKPOINT).exists():
        session = Session.open(run_dir, base=base)
    else:
        import shutil

        shutil.rmtree(run_dir, ignore_errors=True)
        cfg = ExperimentConfig(task=task, algorithm=algo, algo=ALGOS[algo], seed=seed, episodes=episodes, eval_every=episodes, eval_episodes=25,
                               execute_steps=4, progress=False, run_dir=str(run_dir),
                               **({"base": env_base, "eval_in_background": False} if env_base else {}))  # pixels: one busy process
        session = Session.create(cfg, base=base)
    m = session.run()
    print(f"{task} {algo} seed {seed}: base {m['base_sr']:.2f} -> {m['adapted_sr']:.2f} ({m['gain']:+.2f}) in {m['wall_time_s']:.0f} s", flush=True)
    return m


def e2e_part(out: dict, tasks: list[str], seeds: list[int], runs: Path, episodes: int) -> None:
    for task in tasks:
        base_path = runs / f"base-{task}"
        info = train_base(task, base_path)
        print(f"{task}: base trained ({info['demo_chunks']} chunks, loss {info['final_loss']:.3f}, {info['train_s']:.0f} s)", flush=True)
        out["bases"][task] = {**info, "sr": clip_effect(task, base_path)}
        print(f"{task}: SR with LeRobot's clipping sampler / the adapter's: {out['bases'][task]['sr']}", flush=True)
        for seed in seeds:
            for algo in ALGOS:
                m = session_cell(task, algo, seed, base_path, runs, episodes=episodes)
                out["cells"][f"{task}|{algo}|{seed}"] = {"task": task, "seed": seed, "algorithm": algo, "base_sr": m["base_sr"], "adapted_sr": m["adapted_sr"],
                                                        "gain": m["gain"], "wall_time_s": m["wall_time_s"], "updates": m["totals"].get("updates")}
                save(load_cells(runs), episodes)


# --- end to end on pixels: the DiffusionPolicy on a rendered camera plus proprioception ----------------
def pixel_env_base() -> dict:
    """``ExperimentConfig.base`` settings that make the session's env render the pixel base's camera (the base itself is given)."""
    return {"cameras": PIX_CAMERA, "image_size": PIX_SIZE}


def pixel_demos(task: str, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The pixel bases' demos: state ``[N, 4]``, uint8 camera ``[N, 3, H, W]`` at decision points, executed chunks ``[N, horizon, 4]``."""
    from fdtorchrl import keys
    from fdtorchrl.pretrain import PretrainConfig, task_demo_chunks

    parts = []
    for k in range(DEMOS // PIX_DEMO_BATCH):  # a batch of envs (and their renderers) at a time, each batch its own seed
        demo_cfg = PretrainConfig(task=task, num_demos=PIX_DEMO_BATCH, action_noise=DEMO_NOISE, horizon=PIX_BASE["horizon"], cameras=PIX_CAMERA,
                                  image_size=PIX_SIZE, demo_stride=PIX_BASE["n_action_steps"], seed=1000 * seed + k)
        parts.append(task_demo_chunks(demo_cfg, task, PIX_DEMO_BATCH))
    data = torch.cat(parts)
    return data.get((keys.OBS, keys.STATE)), data.get((keys.OBS, keys.IMAGES, PIX_CAMERA)), data.get(keys.EXPERT_CHUNK)


def train_pixel_base(task: str, path: Path, *, seed: int = 0) -> dict:
    """Scripted noisy demos of ``task`` on the camera env, rendered at decision points (every ``n_action_steps``), the
    teacher reading the privileged state -> a LeRobot DiffusionPolicy on ``observation.images.<camera>`` and
    ``observation.state`` (no object state), trained with its own loss; saved with ``save_pretrained``."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

    info_file = path / "fdtorchrl_train.json"
    if info_file.is_file():
        return json.loads(info_file.read_text())
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    state, images, chunks = pixel_demos(task, seed)
    demo_s = time.perf_counter() - t0
    image_key = f"observation.images.{PIX_CAMERA}"
    cfg = DiffusionConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (state.shape[-1],)), image_key: PolicyFeature(FeatureType.VISUAL, tuple(images.shape[1:]))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (chunks.shape[-1],))}, device="cpu", **PIX_BASE,
    )
    pixels = images.float() / 255  # LeRobot's image convention: float [0, 1], CHW
    stats = {"observation.state": _stats(state), image_key: {"mean": pixels.mean((0, 2, 3))[:, None, None], "std": pixels.std((0, 2, 3))[:, None, None]},
             "action": {"min": -torch.ones(chunks.shape[-1]), "max": torch.ones(chunks.shape[-1])}}
    policy = DiffusionPolicy(cfg)
    pre, post = make_diffusion_pre_post_processors(cfg, dataset_stats=stats)
    norm = pre({"observation.state": state, image_key: pixels, "action": chunks})
    del pixels
    train = {"observation.state": norm["observation.state"][:, None], image_key: norm[image_key][:, None], "action": norm["action"]}
    t1 = time.perf_counter()
    steps = PIX_TASK_STEPS.get(task, PIX_STEPS)
    losses = _fit(policy, cfg, train, steps=steps, batch=PIX_BATCH, seed=seed)
    return _save_base(policy, (pre, post), path, {"task": task, "demo_chunks": int(chunks.shape[0]), "train_steps": steps, "batch": PIX_BATCH,
                                                  "final_loss": statistics.mean(losses[-100:]), "demo_s": demo_s, "fit_s": time.perf_counter() - t1,
                                                  "train_s": time.perf_counter() - t0, "clip_sample": cfg.clip_sample})


def pixel_base_sr(task: str, path: Path, load=load_diffusion) -> dict:
    """The pixel base's SR over the 25 fixed evaluation episodes (the sessions' seed), through the adapter (no clipping)."""
    from fdtorchrl.envs import TaskEnv
    from fdtorchrl.evaluation import Evaluation
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.steered import SteeredPolicy

    done = path / "fdtorchrl_sr.json"
    if done.is_file():
        return json.loads(done.read_text())
    base = load(path).freeze()
    t0 = time.perf_counter()
    ev = Evaluation(TaskEnv(task, cameras=(PIX_CAMERA,), image_size=PIX_SIZE), base, episodes=25, seed=10_000, execute_steps=4, max_steps=300)
    sr = ev.run(SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(10_000)))).success_rate
    ev.close()
    res = {"adapter_no_clip": sr, "eval_s": time.perf_counter() - t0}
    done.write_text(json.dumps(res, indent=2))
    return res


def pixels_part(tasks: list[str], seeds: list[int], runs: Path, episodes: int) -> None:
    """Both bases first (trained once, cached), then FlowDAgger seed by seed across the tasks, so a partial table spans both."""
    root = runs / "pixels"
    for task in tasks:
        info = train_pixel_base(task, root / f"base-{task}")
        print(f"{task}: pixel base trained ({info['demo_chunks']} chunks, loss {info['final_loss']:.3f}, {info['train_s']:.0f} s)", flush=True)
        print(f"{task}: pixel base SR {pixel_base_sr(task, root / f'base-{task}')}", flush=True)
        save(load_cells(runs), episodes)
    for seed in seeds:
        for task in tasks:
            session_cell(task, "flowdagger", seed, root / f"base-{task}", root, episodes=episodes, env_base=pixel_env_base())
            save(load_cells(runs), episodes)


# --- end to end on pixels: a tiny SmolVLA trained from scratch on the same demos ------------------------
VLA_TASK, VLA_SEEDS = "hammer-v3", [0, 1, 2]
VLA_INSTRUCTION = "pick up the hammer and drive the nail into the wall"  # fixed, as token ids of lerobot_tiny's character tokenizer
#: a random tiny SmolVLA (lerobot_tiny: a 4-layer text model of width 64, a 1-layer vision tower) reading the camera at its
#: full 48x48 in 8x8 patches (36 image tokens); every part trains (from scratch there is no pretrained VLM to keep frozen)
VLA = dict(resolution=PIX_SIZE, patch=8, chunk_size=PIX_BASE["horizon"], freeze_vision_encoder=False, train_expert_only=False, optimizer_lr=1e-3)
VLA_STEPS, VLA_BATCH = 2000, 64


def vla_tokens() -> torch.Tensor:
    from fdtorchrl.policies.lerobot_tiny import tiny_tokenizer

    return torch.tensor(tiny_tokenizer()(VLA_INSTRUCTION)["input_ids"])


def load_smolvla(path: Path):
    """The adapter of a tiny SmolVLA trained here: rebuilt offline on the VLM config it trained with, the fixed instruction's tokens."""
    from fdtorchrl.policies import lerobot_tiny as tiny
    from fdtorchrl.policies.lerobot import from_pretrained

    vlm = json.loads((path / "fdtorchrl_train.json").read_text())["vlm"]
    with tiny.offline_smolvla(tiny.tiny_vlm_config(**vlm)):
        return from_pretrained(path, language_tokens=vla_tokens())


def train_smolvla(task: str, path: Path, *, seed: int = 0) -> dict:
    """The pixel demos of :func:`train_pixel_base` -> a tiny random SmolVLA on ``observation.images.<camera>``,
    ``observation.state`` and the fixed instruction, trained with LeRobot's own loss, optimiser and LR schedule;
    saved with ``save_pretrained`` beside LeRobot's default processors (MEAN_STD state and action, as SmolVLA's own)."""
    from lerobot.processor.factory import make_default_pre_post_processors

    from fdtorchrl.policies.lerobot_tiny import tiny_smolvla

    info_file = path / "fdtorchrl_train.json"
    if info_file.is_file():
        return json.loads(info_file.read_text())
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    state, images, chunks = pixel_demos(task, seed)
    demo_s = time.perf_counter() - t0
    policy = tiny_smolvla(cameras=(PIX_CAMERA,), image=tuple(images.shape[1:]), state=state.shape[-1], action=chunks.shape[-1], seed=seed, **VLA)
    cfg, image_key = policy.config, f"observation.images.{PIX_CAMERA}"
    flat = chunks.reshape(-1, chunks.shape[-1])
    stats = {"observation.state": {"mean": state.mean(0), "std": state.std(0).clamp_min(0.01)}, "action": {"mean": flat.mean(0), "std": flat.std(0).clamp_min(0.01)}}
    pre, post = make_default_pre_post_processors(cfg, stats)
    pixels = images.float() / 255  # LeRobot's image convention (SmolVLA maps it to [-1, 1] itself)
    norm = pre({"observation.state": state, image_key: pixels, "action": chunks})
    tokens = vla_tokens()
    n = chunks.shape[0]
    train = {"observation.state": norm["observation.state"], image_key: norm[image_key], "action": norm["action"],
             "observation.language.tokens": tokens.expand(n, -1), "observation.language.attention_mask": torch.ones(n, tokens.shape[0], dtype=torch.bool)}
    t1 = time.perf_counter()
    losses = _fit(policy, cfg, train, steps=VLA_STEPS, batch=VLA_BATCH, seed=seed, clip_grad=True)
    info = {"task": task, "demo_chunks": int(n), "train_steps": VLA_STEPS, "batch": VLA_BATCH, "final_loss": statistics.mean(losses[-100:]),
            "first_loss": statistics.mean(losses[:20]), "demo_s": demo_s, "fit_s": time.perf_counter() - t1, "train_s": time.perf_counter() - t0,
            "vlm": {"resolution": VLA["resolution"], "patch": VLA["patch"]}, "language_tokens": int(tokens.shape[0]), "optimizer_lr": cfg.optimizer_lr,
            "params": sum(p.numel() for p in policy.parameters()), "trainable": sum(p.numel() for p in policy.parameters() if p.requires_grad)}
    return _save_base(policy, (pre, post), path, info)


def smolvla_part(seeds: list[int], runs: Path, episodes: int) -> None:
    """The tiny SmolVLA base (trained once, cached), its SR, then FlowDAgger seed by seed through the normal ``Session``."""
    root, task = runs / "smolvla_pixels", VLA_TASK
    info = train_smolvla(task, root / f"base-{task}")
    print(f"{task}: SmolVLA trained ({info['params']} params, {info['train_steps']} steps, loss {info['first_loss']:.3f} -> {info['final_loss']:.3f}, {info['train_s']:.0f} s)", flush=True)
    print(f"{task}: SmolVLA SR {pixel_base_sr(task, root / f'base-{task}', load=load_smolvla)}", flush=True)
    save(load_cells(runs), episodes)
    for seed in seeds:
        session_cell(task, "flowdagger", seed, root / f"base-{task}", root, episodes=episodes, env_base=pixel_env_base(), load=load_smolvla)
        save(load_cells(runs), episodes)


def save(out: dict, episodes: int) -> None:
    """Merge with the committed json (cells of the other parts, and fields other scripts write, are kept) and rewrite both files."""
    committed = json.loads((RESULTS / "lerobot.json").read_text()) if (RESULTS / "lerobot.json").is_file() else {}
    for part in ("adapters", "adapters_images", "bases"):
        out[part] = out[part] or committed.get(part, {})
    if not out["cells"]:
        out["cells"] = {f"{c['task']}|{c['algorithm']}|{c['seed']}": c for c in committed.get("end_to_end", [])}
    if not out["pixel_cells"]:
        out["pixel_cells"] = {f"{c['task']}|{c['algorithm']}|{c['seed']}": c for c in committed.get("end_to_end_pixels", [])}
    out["pixel_bases"] = out["pixel_bases"] or committed.get("pixel_bases", {})
    out["pixel_base_tries"] = out["pixel_base_tries"] or committed.get("pixel_base_tries", [])
    out["smolvla_bases"] = out["smolvla_bases"] or committed.get("smolvla_bases", {})
    if not out["smolvla_cells"]:
        out["smolvla_cells"] = {f"{c['task']}|{c['algorithm']}|{c['seed']}": c for c in committed.get("end_to_end_smolvla", [])}
    payload = {k: v for k, v in committed.items() if k != "machine"}  # fields written elsewhere are kept
    payload.update({"adapters": out["adapters"], "adapters_images": out["adapters_images"], "end_to_end": list(out["cells"].values()), "bases": out["bases"], "episodes": episodes,
                    "end_to_end_pixels": list(out["pixel_cells"].values()), "pixel_bases": out["pixel_bases"],
                    "pixel_base_tries": out["pixel_base_tries"], "smolvla_bases": out["smolvla_bases"], "end_to_end_smolvla": list(out["smolvla_cells"].values())})
    harness.write("lerobot", payload)


def table(d: dict) -> str:
    out, cells, episodes = d, d["end_to_end"], d["episodes"]
    lines = ["LeRobot bases. Adapters: tiny random instances built offline (`fdtorchrl.policies.lerobot_tiny`: 2-layer Gemmas, VLM width 128, "
             f"expert width 64, one 28x28 camera, {LANG_TOKENS} language tokens), batch 8, one thread; inversion = per-step FP, M = 5, on the model's own chunks; "
             "'prefix per step' recomputes `encode` inside every velocity call. Timings shared the 2 cores with other processes (best of 3).", ""]
    if out["adapters"]:
        lines += ["| adapter | params (M) | noise → chunk | max abs diff vs LeRobot | FP (M=5) MSE | Euler reverse MSE | ms/chunk sample | ms/chunk invert, cached prefix | ms/chunk invert, prefix per step | cache speed-up |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, r in out["adapters"].items():
            lines.append(f"| {name} | {r['params_M']:.1f} | {r['noise_shape']} → {r['action_shape']} | {r['max_abs_diff']:.1e} | {r['fp_mse']:.1e} | {r['reverse_mse']:.1e} | "
                         f"{r['ms_sample']:.2f} | {r['ms_invert_cached']:.2f} | {r['ms_invert_uncached']:.2f} | {r['ms_invert_uncached'] / r['ms_invert_cached']:.1f}x |")
        lines += ["", "Which noise dims steer (flow VLAs): mean squared change of the executed chunk when the live dims / only the padded dims of the noise are resampled:", "",
                  "| adapter | live resampled | padded resampled |", "|---|---|---|"]
        for name, r in out["adapters"].items():
            if "chunk_change_live_resampled" in r:
                lines.append(f"| {name} | {r['chunk_change_live_resampled']:.2e} | {r['chunk_change_padded_resampled']:.2e} |")
    if out["adapters_images"]:
        lines += ["", "On the observation dict (`python benchmarks/lerobot_bench.py images`): the same tiny policies with two uint8 cameras "
                  f"`{list(tiny_cameras())}` of {'x'.join(map(str, tiny_image()[1:]))} (the VLAs resize them to 28x28 themselves), batch 3 with a different instruction per sample "
                  "tokenised by the policy's own LeRobot preprocessor (a character-level tokenizer stands in for the hub's), through the adapter vs LeRobot's "
                  "`predict_action_chunk` with the same noise; inversion = per-step FP with its default tolerance (1e-6, at most 50 iterations per step) "
                  "vs the Euler / DDIM reverse pass, on the model's own chunks.", "",
                  "| adapter | cameras | per-sample task | max abs diff vs LeRobot | FP MSE | reverse MSE | FP iterations per step (mean, worst chunk) | steps |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, r in out["adapters_images"].items():
            lines.append(f"| {name} | {', '.join(r['cameras'])} | {'yes' if r['per_sample_task'] else 'no (no language)'} | {r['max_abs_diff']:.1e} | {r['fp_mse']:.1e} | "
                         f"{r['reverse_mse']:.1e} | {r['fp_iters']:.1f}, {r['fp_iters_max_chunk']:.1f} | {r['num_steps']} |")
    if cells or out["bases"]:
        lines += ["", f"End to end: a LeRobot `DiffusionPolicy` (state-only MetaWorld observation, DDIM, 10 steps, horizon 8, 4 executed) trained with LeRobot's own model, "
                  f"loss, optimiser and LR schedule on {DEMOS} scripted demos (σ = {DEMO_NOISE}, executed actions as labels), {TRAIN_STEPS} steps at batch {BATCH}; "
                  f"loaded back with `from_pretrained(path, clip_sample='off')`. Then {episodes} adaptation episodes of FlowDAgger (scripted operator, disagreement gate) "
                  "or DSRL through the normal `Session`, 25 fixed evaluation episodes before and after.", "",
                  "| task | demo chunks | train s | SR, LeRobot's sampler (clip_sample=True) | SR, adapter (no clipping) |", "|---|---|---|---|---|"]
        for task, b in out["bases"].items():
            lines.append(f"| {task} | {b['demo_chunks']} | {b['train_s']:.0f} | {b['sr']['lerobot_clip']:.2f} | {b['sr']['adapter_no_clip']:.2f} |")
        lines += ["", "| task | seed | algorithm | base SR | adapted SR | gain | wall s |", "|---|---|---|---|---|---|---|"]
        for c in cells:
            lines.append(f"| {c['task']} | {c['seed']} | {c['algorithm']} | {c['base_sr']:.2f} | {c['adapted_sr']:.2f} | {c['gain']:+.2f} | {c['wall_time_s']:.0f} |")
        for algo in ALGOS:
            g = [c["gain"] for c in cells if c["algorithm"] == algo]
            if g:
                lines.append(f"| **mean** | | {algo} | | | **{statistics.mean(g):+.2f}** ({len(g)} cells) | |")
        expected = len(TASKS) * len(SEEDS) * len(ALGOS)
        fd = [c["gain"] for c in cells if c["algorithm"] == "flowdagger"]
        full = len(cells) == expected
        mean_fd = statistics.mean(fd) if fd else float("nan")
        verdict = (f"**met**: FlowDAgger's mean gain {mean_fd:+.2f} over {len(fd)} cells" if full and mean_fd >= 0.20
                   else f"**not met**: FlowDAgger's mean gain {mean_fd:+.2f} over {len(fd)} cells" if full
                   else "judged only on a full table")
        walls = [c["wall_time_s"] for c in cells] or [0.0]
        trains = [b["train_s"] for b in out["bases"].values()] or [0.0]
        lines += ["", f"Coverage: {len(cells)} of {expected} cells ({len(TASKS)} tasks x {len(SEEDS)} seeds x {len(ALGOS)} algorithms). "
                  f"The bar (FlowDAgger gain >= +0.20, mean over 2 tasks x 3 seeds): {verdict}. "
                  f"A cell took {min(walls) / 60:.0f}-{max(walls) / 60:.0f} min of wall time, a base {min(trains) / 60:.0f}-{max(trains) / 60:.0f} min to train, two cells or bases at a time on the 2 cores beside other benchmarks "
                  "(not a speed claim); `python benchmarks/lerobot_bench.py e2e` continues where a run stopped."]
    lines += pixel_table(d)
    ran = bool(d.get("smolvla_bases") or d.get("end_to_end_smolvla"))
    lines += ["", f"Cost of a SmolVLA or π0 trained from scratch here ({'estimated before the SmolVLA run below' if ran else 'not run'}): one optimiser step of the tiny random SmolVLA above (0.5M parameters) at batch 128 "
              "took 0.91 s on one thread of the 2 cores at load 5-11 (2026-12-16), the same order as the diffusion policy's at that load (~1 s with demo collection), "
              "so a tiny SmolVLA would cost about what a diffusion base above costs per task, but it refuses image-free inputs (a camera would have to be rendered or faked). The tiny π0 cannot train at all: "
              "LeRobot 0.7.1's training path hard-codes 8 attention heads (`compute_layer_complete`), so a trainable π0 is at least ~8x the tiny one. Real sizes "
              "(SmolVLA 450M, π0 3.3B parameters) are three to four orders of magnitude beyond 2 CPU cores."]
    lines += smolvla_table(d)
    return "\n".join(lines)


def smolvla_table(d: dict) -> list[str]:
    """The tiny SmolVLA on pixels: its base (size, training, SR) and its FlowDAgger cells."""
    bases, cells = d.get("smolvla_bases", {}), d.get("end_to_end_smolvla", [])
    if not bases and not cells:
        return []
    v = VLA
    lines = ["", f"End to end on pixels with a tiny SmolVLA (`python benchmarks/lerobot_bench.py smolvla_pixels`): LeRobot's `SmolVLAPolicy` of random init, no pretrained weights "
             f"(`lerobot_tiny.tiny_smolvla`: a 4-layer SmolVLM text model of width 64 and a 1-layer vision tower reading camera `{PIX_CAMERA}` at {v['resolution']}x{v['resolution']} "
             f"in {v['patch']}x{v['patch']} patches, an action expert of width 48, chunk {v['chunk_size']}, 10 flow steps, noise padded to 32 action dims), plus proprioception, "
             f"the fixed instruction \"{VLA_INSTRUCTION}\" as token ids (a character tokenizer), every part trained, on the pixel demos above; "
             "LeRobot's own loss (`policy.forward`), optimiser and cosine LR schedule (warmup and decay scaled to the run by LeRobot), "
             "peak LR " + f"{v['optimizer_lr']:g}, gradient clipping at the preset's norm, one thread. Then FlowDAgger (defaults) through the normal `Session` "
             f"with the library's SmolVLA adapter (`from_pretrained`, the KV-cached prefix), {d['episodes']} adaptation episodes, 25 fixed evaluation episodes before and after.", "",
             "| task | demo chunks | params | train steps | batch | train s (demos + fit) | loss (first 20 -> last 100 steps) | SR, adapter |", "|---|---|---|---|---|---|---|---|"]
    for task, r in bases.items():
        lines.append(f"| {task} | {r['demo_chunks']} | {r['params']:,} | {r['train_steps']} | {r['batch']} | {r['train_s']:.0f} ({r['demo_s']:.0f} + {r['fit_s']:.0f}) | "
                     f"{r['first_loss']:.3f} -> {r['final_loss']:.3f} | {r['sr']['adapter_no_clip']:.2f} |")
    if cells:
        lines += ["", "| task | seed | algorithm | base SR | adapted SR | gain | session s |", "|---|---|---|---|---|---|---|"]
        for c in cells:
            lines.append(f"| {c['task']} | {c['seed']} | {c['algorithm']} | {c['base_sr']:.2f} | {c['adapted_sr']:.2f} | {c['gain']:+.2f} | {c['session_s']:.0f} |")
        if len(cells) > 1:
            lines.append(f"| **mean** | | flowdagger | | | **{statistics.mean(c['gain'] for c in cells):+.2f}** ({len(cells)} cells) | |")
    lines += ["", f"{harness.coverage(len(cells), len(VLA_SEEDS), 'FlowDAgger cells')} (1 task x {len(VLA_SEEDS)} seeds). No bar: this shows the SmolVLA path "
              "running end to end (trained here, adapted through the adapter), with the SR it reached. "
              "Timings on one thread beside two other benchmark processes on the 2 cores (not a speed claim)."]
    return lines



def pixel_table(d: dict) -> list[str]:
    """The pixel section: its bases, its cells, coverage and the bar (FlowDAgger's mean gain >= +0.20 over >= 6 cells)."""
    cells, bases = d.get("end_to_end_pixels", []), d.get("pixel_bases", {})
    if not cells and not bases:
        return []
    b = PIX_BASE
    lines = ["", f"End to end on pixels (`python benchmarks/lerobot_bench.py pixels`): the same LeRobot `DiffusionPolicy` head on camera `{PIX_CAMERA}` at {PIX_SIZE}x{PIX_SIZE} "
             f"(random crop {b['crop_shape'][0]}x{b['crop_shape'][1]} in training, centre crop at inference) plus proprioception (`observation.state`: hand position, gripper), "
             f"no object state; LeRobot's ResNet-18 without pretrained weights, group norm, {b['spatial_softmax_num_keypoints']} spatial-softmax keypoints; "
             f"trained on {DEMOS} scripted demos (σ = {DEMO_NOISE}, executed actions as labels, the teacher reading the privileged state) rendered at decision points only "
             f"(every {b['n_action_steps']} steps), the steps listed at batch {PIX_BATCH}, one thread. Then {d['episodes']} adaptation episodes of FlowDAgger "
             "(defaults; the noise policy reads the base's own features, `base_features`) through the normal `Session`, the env rendering at decision points, "
             "25 fixed evaluation episodes before and after.", "",
             "| task | demo chunks | params (M) | train steps | train s (demos + fit) | final loss | SR, adapter (no clipping) | room (0.15-0.85) |", "|---|---|---|---|---|---|---|---|"]
    for task, r in [*bases.items(), *((f"{r['task']} (tried, set aside on its SR)", r) for r in d.get("pixel_base_tries", []))]:
        lines.append(f"| {task} | {r['demo_chunks']} | {r['params_M']:.1f} | {r['train_steps']} | {r['train_s']:.0f} ({r['demo_s']:.0f} + {r['fit_s']:.0f}) | {r['final_loss']:.3f} | "
                     f"{r['sr']['adapter_no_clip']:.2f} | {'yes' if 0.15 <= r['sr']['adapter_no_clip'] <= 0.85 else 'no'} |")
    expected = len(TASKS) * len(SEEDS)
    fd = [c for c in cells if c["algorithm"] == "flowdagger"]
    if cells:
        lines += ["", "| task | seed | algorithm | base SR | adapted SR | gain | wall s |", "|---|---|---|---|---|---|---|"]
        for c in cells:
            lines.append(f"| {c['task']} | {c['seed']} | {c['algorithm']} | {c['base_sr']:.2f} | {c['adapted_sr']:.2f} | {c['gain']:+.2f} | {c['wall_time_s']:.0f} |")
    mean_fd = statistics.mean(c["gain"] for c in fd) if fd else float("nan")
    if len(fd) >= expected:
        verdict = f"**{'met' if mean_fd >= 0.20 else 'NOT met'}**: FlowDAgger's mean gain {mean_fd:+.2f} over {len(fd)} cells (bar: >= +0.20 over >= {expected})"
    else:
        verdict = f"not judged: {len(fd)} of {expected} FlowDAgger cells" + (f", their mean gain so far {mean_fd:+.2f} (bar: >= +0.20)" if fd else "")
    walls = [c["wall_time_s"] for c in cells]
    lines += ["", f"{harness.coverage(len(fd), expected, 'FlowDAgger cells')} ({len(TASKS)} tasks x {len(SEEDS)} seeds). The bar: {verdict}."
              + (f" A cell took {min(walls) / 60:.0f}-{max(walls) / 60:.0f} min of wall time on one thread beside other benchmarks on the 2 cores (not a speed claim)." if walls else "")
              + (f" {d['end_to_end_pixels_library']}" if d.get("end_to_end_pixels_library") else "")]
    return lines


def tiny_cameras():
    from fdtorchrl.policies.lerobot_tiny import CAMERAS

    return CAMERAS


def tiny_image():
    from fdtorchrl.policies.lerobot_tiny import CAMERA_IMAGE

    return CAMERA_IMAGE


def load_cells(runs: Path) -> dict:
    """Every finished cell under ``runs``: adapter rows, trained bases, sessions (the tables are rebuilt from them)."""
    out = {"adapters": {}, "adapters_images": {}, "cells": {}, "bases": {}, "pixel_cells": {}, "pixel_bases": {}, "pixel_base_tries": [], "smolvla_bases": {}, "smolvla_cells": {}}
    for f in sorted((runs / "adapters").glob("*.json")):
        out["adapters"][f.stem] = json.loads(f.read_text())
    for f in sorted((runs / "adapters_images").glob("*.json")):
        out["adapters_images"][f.stem] = json.loads(f.read_text())
    for task in TASKS:
        base = runs / f"base-{task}"
        if (base / "fdtorchrl_train.json").is_file() and (base / "fdtorchrl_clip.json").is_file():
            out["bases"][task] = {**json.loads((base / "fdtorchrl_train.json").read_text()), "sr": json.loads((base / "fdtorchrl_clip.json").read_text())}
    for part, where in (("cells", runs), ("pixel_cells", runs / "pixels")):
        for f in sorted(where.glob("*-e*-s*/metrics.json")):
            m = json.loads(f.read_text())
            s = m["settings"]
            out[part][f"{s['task']}|{s['algorithm']}|{s['seed']}"] = {
                "task": s["task"], "seed": s["seed"], "algorithm": s["algorithm"], "base_sr": m["base_sr"], "adapted_sr": m["adapted_sr"],
                "gain": m["gain"], "wall_time_s": m["wall_time_s"], **({"updates": m["totals"].get("updates")} if part == "cells" else {}),
            }
    for base in sorted((runs / "pixels").glob("*base-*")):  # base-<task>: the one the cells use; tried-base-<task>-<steps>: a setting set aside on its SR
        if (base / "fdtorchrl_train.json").is_file() and (base / "fdtorchrl_sr.json").is_file():
            row = {**json.loads((base / "fdtorchrl_train.json").read_text()), "sr": json.loads((base / "fdtorchrl_sr.json").read_text())}
            if base.name.startswith("base-"):
                out["pixel_bases"][row["task"]] = row
            else:
                out["pixel_base_tries"].append(row)
    root = runs / "smolvla_pixels"
    for base in sorted(root.glob("base-*")):
        if (base / "fdtorchrl_train.json").is_file() and (base / "fdtorchrl_sr.json").is_file():
            row = {**json.loads((base / "fdtorchrl_train.json").read_text()), "sr": json.loads((base / "fdtorchrl_sr.json").read_text())}
            out["smolvla_bases"][row["task"]] = row
    for f in sorted(root.glob("*-e*-s*/metrics.json")):
        m = json.loads(f.read_text())
        s = m["settings"]
        b = json.loads((root / f"base-{s['task']}" / "fdtorchrl_train.json").read_text())
        out["smolvla_cells"][f"{s['task']}|{s['algorithm']}|{s['seed']}"] = {
            "algorithm": s["algorithm"], "seed": s["seed"], "task": s["task"], "base_sr": m["base_sr"], "adapted_sr": m["adapted_sr"], "gain": m["gain"],
            "train_steps": b["train_steps"], "params": b["params"], "train_s": b["train_s"], "session_s": m["wall_time_s"],
        }
    return out


def main() -> None:
    p = harness.parser(__doc__, "lerobot")
    p.add_argument("part", choices=["adapters", "images", "e2e", "pixels", "smolvla_pixels", "report"])
    p.add_argument("--tasks", nargs="+", default=TASKS)
    p.add_argument("--seeds", type=int, nargs="+", default=SEEDS)
    p.add_argument("--episodes", type=int, default=50)
    args = harness.parse(p)
    runs = Path(args.runs)
    out = load_cells(runs)
    if args.part == "adapters":
        adapters_part(out, runs)
    elif args.part == "images":
        images_part(out, runs)
    elif args.part == "e2e":
        e2e_part(out, args.tasks, args.seeds, runs, args.episodes)
    elif args.part == "pixels":
        pixels_part(args.tasks, args.seeds, runs, args.episodes)
    elif args.part == "smolvla_pixels":
        smolvla_part(args.seeds, runs, args.episodes)
    save(load_cells(runs), args.episodes)


if __name__ == "__main__":
    main()
