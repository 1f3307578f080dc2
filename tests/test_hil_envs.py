"""gym-hil's Panda tasks through the env registry: specs, seeding, success, the scripted experts, cameras at decision points."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from fdtorchrl import keys
from fdtorchrl.envs import ENVS, TaskEnv, make_env
from fdtorchrl.envs.cameras import render_cameras
from fdtorchrl.operators.scripted import ArrangeBoxesExpert, PickCubeExpert, scripted_expert
from tiny import render_every

if os.environ.get("FDTORCHRL_REQUIRE_HIL") != "1":  # CI sets it: there a missing extra fails, never skips
    pytest.importorskip("gym_hil", reason='gym-hil is in the [hil] extra: pip install -e ".[hil]"')

PICK, BOXES = "gym_hil/PandaPickCubeBase-v0", "gym_hil/PandaArrangeBoxesBase-v0"
IMAGE = (keys.OBS, keys.IMAGES)


def _expert_policy(operator):
    def policy(td):
        td[keys.ACTION] = operator.act(td.get(keys.PRIVILEGED) if keys.PRIVILEGED in td.keys() else td[keys.OBS])
        return td

    return policy


@pytest.mark.parametrize(("task", "dim"), [(PICK, 21), (BOXES, 33)])
def test_state_env_specs_seeding_and_one_episode(task, dim):
    assert task in ENVS and ENVS.meta(task)["expert"].endswith("Expert")
    env = make_env(task, num_envs=2, max_episode_steps=8, seed=0)
    check_env_specs(env)
    assert env.action_spec.shape == (2, 4)
    before = np.random.get_state()[1].copy()
    env.set_seed(5)
    first = env.reset()[keys.OBS]
    assert np.array_equal(np.random.get_state()[1], before)  # gym-hil's shuffle does not touch numpy's global generator
    assert first.shape == (2, dim) and first.dtype == torch.float32
    assert not torch.equal(first[0, 18:], first[1, 18:])  # each copy its own cube / boxes
    env.set_seed(5)
    torch.testing.assert_close(env.reset()[keys.OBS], first, rtol=0, atol=0)  # an episode is a function of its seed
    rollout = env.rollout(8, break_when_any_done=False)  # one episode of random actions: truncated, not a success
    assert rollout[keys.NEXT, keys.TRUNCATED][:, -1].all() and not rollout[keys.NEXT, keys.SUCCESS].any()
    assert rollout[keys.NEXT, "step_count"][:, -1].flatten().tolist() == [8, 8]
    env.close()


@pytest.mark.slow
def test_pick_cube_expert_lifts_and_success_ends_the_episode():
    env = make_env(PICK, num_envs=3, max_episode_steps=40, seed=0)
    rollout = env.rollout(40, _expert_policy(scripted_expert(PICK)), break_when_any_done=False)
    success = rollout[keys.NEXT, keys.SUCCESS].reshape(3, -1)
    assert isinstance(scripted_expert(PICK), PickCubeExpert)
    assert success.any(1).all()  # 20 / 20 over seeds 0-19 (docs/how-to/gym-hil.md), in 11-20 steps
    first = success.int().argmax(1)
    terminated = rollout[keys.NEXT, keys.TERMINATED].reshape(3, -1)
    assert all(terminated[i, first[i]] for i in range(3))  # gym-hil's info["succeed"] read as "success", ending the episode
    cube = rollout[keys.NEXT, keys.OBS][..., 20].reshape(3, -1)
    assert all(cube[i, first[i]] > 0.11 for i in range(3))  # the cube (z = 0.02 at rest) is 10 cm up


@pytest.mark.slow
def test_arrange_boxes_expert_places_every_box():
    env = make_env(BOXES, num_envs=2, max_episode_steps=300, seed=0)
    assert isinstance(scripted_expert(BOXES), ArrangeBoxesExpert)
    rollout = env.rollout(300, _expert_policy(scripted_expert(BOXES)), break_when_any_done=False, break_when_all_done=True)
    assert rollout[keys.NEXT, keys.SUCCESS].reshape(2, -1).any(1).all()  # 20 / 20 over seeds 0-19 in 300 steps


@pytest.mark.slow
def test_cameras_render_only_where_the_flag_asks():
    env = make_env(PICK, image_obs=True, image_size=32, max_episode_steps=12, seed=0, num_envs=2)
    check_env_specs(env)
    before = render_cameras(env).renders.copy()
    td = env.rollout(12, render_every(env, 4))
    for cam in ("front", "wrist"):  # gym-hil's pixels keys
        image = td[keys.NEXT, *IMAGE, cam]
        assert image.dtype == torch.uint8 and image.shape == (2, 12, 3, 32, 32) and image.float().std() > 5
    state, privileged = td[keys.NEXT, keys.OBS, keys.STATE], td[keys.NEXT, keys.PRIVILEGED]
    assert state.shape[-1] == 18 and privileged.shape[-1] == 21 and torch.equal(state, privileged[..., :18])
    flags = td[keys.RENDER].reshape(2, 12)
    assert (render_cameras(env).renders - before).tolist() == (flags.sum(1) + 1).tolist()  # + the reset's render
    images = td[keys.NEXT, *IMAGE, "front"]
    for t in range(1, 12):  # unrendered steps keep the previous frame
        if not flags[0, t]:
            assert torch.equal(images[0, t], images[0, t - 1])
    env.close()


@pytest.mark.slow
def test_image_obs_is_gym_hils_two_cameras_and_the_expert_lifts_from_privileged_state():
    env = make_env(PICK, image_obs=True, max_episode_steps=30, seed=1)
    td = env.reset()
    assert set(td[keys.OBS, keys.IMAGES].keys()) == {"front", "wrist"} and td[*IMAGE, "wrist"].shape == (3, 128, 128)
    expert = _expert_policy(PickCubeExpert())

    def policy(td):  # the deployed policy reads an image every 5th step only
        expert(td)
        td.set(keys.RENDER, torch.tensor([int(td["step_count"]) % 5 == 4]))
        return td

    rollout = env.rollout(30, policy)
    assert rollout[keys.NEXT, keys.SUCCESS].any()
    steps = rollout.shape[0]
    renders = render_cameras(env).renders  # the two resets' (this test's and the rollout's) and the flagged steps'
    assert renders.tolist() == [2 + int(rollout[keys.RENDER].sum())] and renders[0] < steps
    env.close()


def test_task_env_and_bad_input():
    factory = TaskEnv(PICK, max_episode_steps=5, cameras=("wrist",), image_size=16)
    assert factory().reset()[*IMAGE, "wrist"].shape == (3, 16, 16)
    with pytest.raises(ValueError, match="'nope'"):
        make_env(PICK, cameras=("front", "nope"))
    with pytest.raises(ValueError, match="unknown gym-hil task 'gym_hil/Nope-v0'"):
        from fdtorchrl.envs.hil import make_gym_hil_env

        make_gym_hil_env("gym_hil/Nope-v0")


@pytest.mark.slow
def test_the_docs_example_runs():
    from docs_blocks import doc_block

    exec(compile(doc_block("how-to/gym-hil.md", "gym-hil-env"), "docs/how-to/gym-hil.md", "exec"), {})  # noqa: S102  (our own docs)
