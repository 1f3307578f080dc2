# pyright: reportMissingImports=false
"""LeRobotDatasets out and in: a session's steps as a LeRobotDataset, a LeRobotDataset's episodes as demonstrations.

Out: :func:`export_lerobot` writes the per-step stream a session recorded (:mod:`fdtorchrl.data.steps`)
as a LeRobotDataset (format v3.0, a local directory, image mode: no video encoder, no hub), which
LeRobot's own ``LeRobotDataset(repo_id, root=...)`` and training scripts read. Each frame:

====================================  ==============================================================
LeRobot feature                       what
====================================  ==============================================================
``observation.state``                 float32: the observation vector, or a camera env's ``("observation", "state")``
``observation.environment_state``     float32, where the observation has one
``observation.images.<camera>``       image ``[H, W, 3]``: the last image the policy saw (rendered at
                                      a decision point; frames between them repeat it)
``action``                            float32: the executed action (the operator's, where it took over)
``is_intervention``                   bool ``[1]``: the operator's action was executed (fdtorchrl's ``"intervened"``)
``next.reward``, ``next.success``,    the step's result
``next.done``
``task``                              the task string (default: the session's task name)
====================================  ==============================================================

In: :func:`read_demos` reads a LeRobotDataset's episodes as a ``[E, T]`` rollout (``"observation"``,
``"action"``, ``("next", "done")`` at each episode's last frame, ``("next", "success")``: the
dataset's ``next.success``, or every episode a success where it has none: recorded demos),
which :func:`fdtorchrl.pretrain.demo_chunks` and the SFT baseline cut into chunks. Its
``meta/info.json`` is checked first (plain JSON): every feature the base reads must be there with
the shape the env gives, and its ``fps`` must be the env's; anything else is refused in one line
naming the feature, before anything is read or written. Reading loads parquet files and JSON
(``pyarrow``, ``datasets``) and decodes PNG images: no code in a dataset runs.

Both need the ``lerobot[dataset]`` extra (Python >= 3.12: ``pip install -e ".[lerobot]"``); the
rest of fdtorchrl does not.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from fdtorchrl import keys
from fdtorchrl.data.steps import FRAMES, IMAGE_ROW, IMAGES, STEPS, StepRecorder, check_steps
from fdtorchrl.envs.tasks import task_fps
from fdtorchrl.io import CHECKPOINT, CONFIG, RunDirError, read_json, refuse_links, safe_torch_load

STATE, ENV_STATE, IMAGE_PREFIX = "observation.state", "observation.environment_state", "observation.images."
ACTION, INTERVENTION, REWARD, SUCCESS, DONE = "action", "is_intervention", "next.reward", "next.success", "next.done"
INFO = Path("meta") / "info.json"
VERSION = "v3.0"
HINT = 'needs LeRobot\'s dataset extra on Python >= 3.12: pip install -e ".[lerobot]"'


def _lerobot_dataset():
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as err:
        raise ImportError(f"LeRobotDataset {HINT} ({err})") from None
    return LeRobotDataset


# --- out ---------------------------------------------------------------------------------
def features_of(frames: TensorDictBase, images: TensorDictBase | None) -> dict[str, dict[str, Any]]:
    """The LeRobot features of a recorder's rows (:mod:`fdtorchrl.data.steps`)."""
    obs = frames.get(keys.OBS)
    feats: dict[str, dict[str, Any]] = {}
    if isinstance(obs, TensorDictBase):
        feats[STATE] = _vector(obs.get(keys.STATE))
        if keys.ENV_STATE in obs.keys():
            feats[ENV_STATE] = _vector(obs.get(keys.ENV_STATE))
    else:
        feats[STATE] = _vector(obs)
    if images is not None and images.batch_size[0]:
        for cam, value in images.get(keys.IMAGES).items():
            _, h, w = value.shape[1:]
            feats[IMAGE_PREFIX + cam] = {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    feats[ACTION] = _vector(frames.get(keys.ACTION))
    for name, dtype in ((INTERVENTION, "bool"), (REWARD, "float32"), (SUCCESS, "bool"), (DONE, "bool")):
        feats[name] = {"dtype": dtype, "shape": (1,), "names": None}
    return feats


def _vector(t: torch.Tensor) -> dict[str, Any]:
    return {"dtype": "float32", "shape": (int(t.shape[-1]),), "names": None}


def write_lerobot(frames: TensorDictBase, images: TensorDictBase | None, out: str | Path, *, fps: int, task: str, repo_id: str = "local/fdtorchrl") -> Path:
    """Write a recorder's rows (``frames``, ``images``: :class:`~fdtorchrl.data.steps.StepRecorder`) as a LeRobotDataset in ``out``.

    ``out`` must not exist or be an empty directory; the dataset is written into a temporary
    directory beside it and renamed into place, so a refused or failed export leaves nothing.
    """
    out = Path(out)
    _refuse_target(out)
    LeRobotDataset = _lerobot_dataset()
    feats = features_of(frames, images)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.lerobot-{os.getpid()}-"))
    try:
        ds = LeRobotDataset.create(repo_id, fps=fps, features=feats, root=tmp / "ds", use_videos=False)
        obs = frames.get(keys.OBS)
        cams = [k[len(IMAGE_PREFIX) :] for k in feats if k.startswith(IMAGE_PREFIX)]
        episode = frames.get(keys.EPISODE)
        for i in range(frames.batch_size[0]):
            frame = {STATE: _np(obs.get(keys.STATE)[i] if isinstance(obs, TensorDictBase) else obs[i]), ACTION: _np(frames.get(keys.ACTION)[i]), "task": task}
            if ENV_STATE in feats:
                frame[ENV_STATE] = _np(obs.get(keys.ENV_STATE)[i])
            row = int(frames.get(IMAGE_ROW)[i])
            for cam in cams:
                if row < 0 or images is None:
                    raise ValueError(f"frame {i} (episode {int(episode[i])}, step {int(frames.get(keys.STEP)[i])}) has no image of camera {cam!r}")
                frame[IMAGE_PREFIX + cam] = images.get((keys.IMAGES, cam))[row].permute(1, 2, 0).contiguous().numpy()
            for name, key in ((INTERVENTION, keys.INTERVENED), (REWARD, keys.REWARD), (SUCCESS, keys.SUCCESS), (DONE, keys.DONE)):
                frame[name] = frames.get(key)[i].reshape(1).numpy()
            ds.add_frame(frame)
            if i + 1 == frames.batch_size[0] or int(episode[i + 1]) != int(episode[i]):
                ds.save_episode()
        ds.finalize()
        _refuse_target(out)  # another writer may have made it meanwhile
        if out.is_dir():
            out.rmdir()
        (tmp / "ds").rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _np(t: torch.Tensor):
    return t.detach().to(torch.float32).contiguous().numpy()


def _refuse_target(out: Path) -> None:
    if out.is_symlink() or out.is_file() or (out.is_dir() and any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not an empty directory; export into a new or empty directory")


def session_steps(run_dir: str | Path) -> tuple[TensorDict | None, TensorDict | None, dict[str, Any]]:
    """``(frames, images, config)`` the session in ``run_dir`` recorded as of its last checkpoint (checked; reads only)."""
    run_dir = Path(run_dir)
    refuse_links(run_dir)
    state = safe_torch_load(run_dir / CHECKPOINT)
    cfg = read_json(run_dir / CONFIG)
    if not (isinstance(cfg, dict) and isinstance(cfg.get("task"), str)):
        raise RunDirError(run_dir / CONFIG, "holds no task name (key 'task', a string)")
    if not isinstance(state, dict) or "steps" not in state:
        raise RunDirError(run_dir / CHECKPOINT, "records no per-step stream (a session written before it was recorded, or with persist=False)")
    rows = check_steps(run_dir / STEPS, state["steps"])
    return rows[FRAMES], rows[IMAGES], cfg


def export_lerobot(run_dir: str | Path, out: str | Path, *, fps: int | None = None, task: str | None = None, repo_id: str = "local/fdtorchrl") -> Path:
    """Export the episodes of the session in ``run_dir`` as a LeRobotDataset in ``out`` (a new or empty directory).

    Args:
        run_dir: a session's run directory; nothing under it is written, its files are checked first.
        out: the dataset's root (``LeRobotDataset(repo_id, root=out)`` reads it); not inside ``run_dir``.
        fps: the env's steps per second (default: the task's, :func:`~fdtorchrl.envs.tasks.task_fps`).
        task: the frames' task string (default: the session's task name).
        repo_id: the name recorded for it (nothing is uploaded).
    """
    run_dir, out = Path(run_dir), Path(out)
    _refuse_target(out)
    inside = run_dir.resolve()
    if out.resolve() == inside or inside in out.resolve().parents:
        raise ValueError(f"{out} is inside the run directory {run_dir}; export into a directory outside it")
    frames, images, cfg = session_steps(run_dir)
    if frames is None:
        raise ValueError(f"the session in {run_dir} has recorded no step yet; export after its first episode")
    fps = fps or task_fps(cfg["task"])
    if fps is None:
        raise ValueError(f"task {cfg['task']!r} reports no control rate; pass fps= (--fps), the env's steps per second")
    return write_lerobot(frames, images, out, fps=fps, task=task or cfg["task"], repo_id=repo_id)


def rollout_frames(rollout: TensorDictBase) -> tuple[TensorDict, TensorDict | None]:
    """``(frames, images)`` of the first episode of each env of a ``[B, T]`` rollout (pretraining's demos), as a session records them."""
    from fdtorchrl.data.chunks import episode_segments

    rec, seen = StepRecorder(None), set()
    for b, start, stop, _ in episode_segments(rollout):
        if b not in seen:
            seen.add(b)
            rec.record(rollout[b, start:stop], episode=len(seen) - 1)
    return rec.rows()


# --- in ----------------------------------------------------------------------------------
def expected_features(*, state_dim: int, action_dim: int, cameras: tuple[str, ...] = (), image_size: int | None = None) -> dict[str, tuple[str, tuple[int, ...]]]:
    """What a base reads from a LeRobotDataset: ``{feature: (what, shape)}``."""
    out: dict[str, tuple[str, tuple[int, ...]]] = {STATE: ("float32", (state_dim,)), ACTION: ("float32", (action_dim,))}
    for cam in cameras:
        out[IMAGE_PREFIX + cam] = ("image", (image_size or 0, image_size or 0, 3))
    return out


def check_dataset(root: str | Path, expected: dict[str, tuple[str, tuple[int, ...]]], *, fps: int | None, what: str = "the env") -> dict[str, Any]:
    """``meta/info.json`` of the LeRobotDataset in ``root``, once it holds every ``expected`` feature and ``fps``; reads only that file.

    Raises:
        FileNotFoundError: ``root`` holds no LeRobotDataset.
        ValueError: one line naming the missing or mismatched feature (or the fps) and what ``what`` expects.
    """
    root = Path(root)
    if not (root / INFO).is_file():
        raise FileNotFoundError(f"{root} holds no LeRobotDataset ({INFO} is missing)")
    refuse_links(root)
    info = read_json(root / INFO)
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise RunDirError(root / INFO, "holds no 'features' object")
    if info.get("codebase_version") != VERSION:
        raise ValueError(f"{root} is a LeRobotDataset of format {info.get('codebase_version')!r}; expected {VERSION!r} (convert it with LeRobot's convert_dataset_v21_to_v30)")
    feats = info["features"]
    for name, (kind, shape) in expected.items():
        got = feats.get(name)
        want = f"{kind} {list(shape)}"
        if not isinstance(got, dict):
            raise ValueError(f"{root}: feature {name!r} is missing; {what} expects {name} {want} (features: {sorted(feats)[:12]})")
        dtype, got_shape = got.get("dtype"), got.get("shape")
        ok_kind = dtype in ("image", "video") if kind == "image" else dtype == kind
        if not ok_kind or not isinstance(got_shape, list) or tuple(got_shape) != tuple(shape):
            raise ValueError(f"{root}: feature {name!r} is {dtype} {got_shape}; {what} expects {want}")
    if fps is not None and info.get("fps") != fps:
        raise ValueError(f"{root} records fps {info.get('fps')!r}; {what} steps at {fps} fps")
    return info


def dataset_digest(root: str | Path) -> str:
    """SHA-256 of every file of a LeRobotDataset (its ``meta/`` and ``data/``): names a base pretrained from it."""
    root, h = Path(root), hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file() and q.relative_to(root).parts[0] in ("meta", "data")):
        h.update(str(p.relative_to(root)).encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def read_demos(root: str | Path, expected: dict[str, tuple[str, tuple[int, ...]]], *, fps: int | None, what: str = "the env", repo_id: str = "local/fdtorchrl") -> TensorDict:
    """The episodes of the LeRobotDataset in ``root`` as a ``[E, T]`` rollout (``T``: the longest; shorter ones padded after their ``done``).

    ``expected`` (:func:`expected_features`) says what is read: ``observation.state`` alone gives a
    vector ``"observation"``; with cameras, ``("observation", "state")`` and uint8
    ``("observation", "images", camera)`` ``[3, H, W]``. Checked first (:func:`check_dataset`).
    """
    info = check_dataset(root, expected, fps=fps, what=what)
    ds = _lerobot_dataset()(repo_id, root=Path(root))
    cams = [k for k in expected if k.startswith(IMAGE_PREFIX)]
    vectors = [STATE, ACTION, "episode_index", "frame_index", *([SUCCESS] if SUCCESS in info["features"] else [])]
    table = ds.hf_dataset.select_columns(vectors)[:]
    col = {k: torch.stack([torch.as_tensor(v) for v in table[k]]) for k in vectors}
    episodes = col["episode_index"].reshape(-1)
    ids = torch.unique(episodes, sorted=True).tolist()
    lengths = [int((episodes == e).sum()) for e in ids]
    n, t_max = len(ids), max(lengths)
    state = torch.zeros(n, t_max, *expected[STATE][1])
    action = torch.zeros(n, t_max, *expected[ACTION][1])
    done = torch.zeros(n, t_max, 1, dtype=torch.bool)
    success = torch.zeros(n, t_max, 1, dtype=torch.bool)
    pics = {cam: torch.zeros(n, t_max, 3, *expected[cam][1][:2], dtype=torch.uint8) for cam in cams}
    decoded = {cam: ds.hf_dataset.select_columns([cam])[:][cam] for cam in cams}
    for j, e in enumerate(ids):
        rows = (episodes == e).nonzero().flatten()
        rows = rows[col["frame_index"].reshape(-1)[rows].argsort()]
        m = len(rows)
        state[j, :m], action[j, :m] = col[STATE][rows].float(), col[ACTION][rows].float()
        done[j, m - 1] = True
        success[j, :m] = col[SUCCESS][rows].reshape(m, 1).bool() if SUCCESS in col else torch.zeros(m, 1, dtype=torch.bool)
        if SUCCESS not in col:
            success[j, m - 1] = True  # recorded demonstrations: each a success
        for cam in cams:
            pics[cam][j, :m] = torch.stack([(decoded[cam][int(r)] * 255).round().to(torch.uint8) for r in rows])
    obs: torch.Tensor | dict[str, Any] = state if not cams else {keys.STATE: state, keys.IMAGES: {c[len(IMAGE_PREFIX) :]: pics[c] for c in cams}}
    td = TensorDict({keys.OBS: obs, keys.ACTION: action, keys.EXPERT_ACTION: action.clone(), keys.NEXT: {keys.DONE: done, keys.SUCCESS: success}}, [n, t_max])
    if not cams:  # the next observation within each episode (its last frame's: the frame itself, the dataset holds no later one)
        nxt = torch.cat([state[:, 1:], state[:, -1:]], dim=1)
        for j, m in enumerate(lengths):
            nxt[j, m - 1] = state[j, m - 1]
        td.set((keys.NEXT, keys.OBS), nxt)
    return td
