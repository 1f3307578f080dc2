"""Camera observations: specs, keys, renders only where the render flag asks, and the vector env unchanged."""
from __future__ import annotations

import os
import pickle

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

import pytest
import torch
from torchrl.data import Unbounded
from torchrl.envs.utils import check_env_specs

from fdtorchrl import keys
from fdtorchrl.envs import TaskEnv, make_env
from fdtorchrl.envs.cameras import render_cameras
from tiny import render_every

pytest.importorskip("metaworld")

TASK, SIZE, STEPS = "reach-v3", 48, 20
IMAGE = (keys.OBS, keys.IMAGES)



@pytest.mark.parametrize("cameras", [("corner",), ("corner", "gripperPOV")])
@pytest.mark.parametrize("num_envs", [None, 2])
def test_specs_shapes_and_state(cameras, num_envs):
    env = make_env(TASK, cameras=cameras, image_size=SIZE, max_episode_steps=STEPS, seed=0, num_envs=num_envs)
    check_env_specs(env)
    td = env.rollout(3)
    batch = () if num_envs is None else (num_envs,)
    for cam in cameras:
        image = td["next", *IMAGE, cam]
        assert image.dtype == torch.uint8 and image.shape == (*batch, 3, 3, SIZE, SIZE)
    state, privileged = td["next", keys.OBS, keys.STATE], td["next", keys.PRIVILEGED]
    assert state.dtype == privileged.dtype == torch.float32 and privileged.shape[-1] == 39
    assert torch.equal(state, privileged[..., :4])
    env.close()


def test_renders_only_where_the_flag_asks():
    env = make_env(TASK, cameras=("corner",), image_size=SIZE, max_episode_steps=STEPS, seed=0, num_envs=2)
    td = env.rollout(STEPS, render_every(env, 4))
    assert td["next", keys.DONE][:, -1].all() and not td["next", keys.DONE][:, :-1].any()  # one episode
    flags = td[keys.RENDER].reshape(2, STEPS)
    assert render_cameras(env).renders.tolist() == (flags.sum(1) + 1).tolist()  # + the reset's render
    images = td["next", *IMAGE, "corner"]
    for t in range(1, STEPS):  # unrendered steps keep the previous frame
        if not flags[0, t]:
            assert torch.equal(images[0, t], images[0, t - 1])
    env.close()


def test_renders_every_step_without_the_flag_and_at_reset():
    env = make_env(TASK, cameras=("corner",), image_size=SIZE, max_episode_steps=STEPS, seed=0, num_envs=2)
    env.rollout(5)
    counter = render_cameras(env)
    assert counter.renders.tolist() == [6, 6]
    td = env.reset()
    td.set("_reset", torch.tensor([[True], [False]]))
    env.reset(td)  # a partial reset renders the copies it starts only
    assert counter.renders.tolist() == [8, 7]
    env.close()


def test_vector_env_unchanged_and_rendering_changes_no_physics():
    vector = make_env(TASK, max_episode_steps=STEPS, seed=3)
    assert isinstance(vector.observation_spec[keys.OBS], Unbounded) and keys.PRIVILEGED not in vector.observation_spec.keys()
    pixels = make_env(TASK, cameras=("corner", "gripperPOV"), image_size=SIZE, max_episode_steps=STEPS, seed=3)
    torch.manual_seed(0)
    actions = torch.rand(10, 4) * 2 - 1
    out = []
    for env, flags in ((vector, None), (pixels, torch.arange(10) % 3 == 0)):
        td, obs = env.reset(), []
        for t, action in enumerate(actions):
            td.set(keys.ACTION, action)
            if flags is not None:
                td.set(keys.RENDER, flags[t : t + 1])
            td = env.step(td)
            obs.append(td["next", keys.PRIVILEGED if flags is not None else keys.OBS])
            td = td["next"]
        out.append(torch.stack(obs))
    assert torch.equal(out[0], out[1])
    assert render_cameras(pixels).renders.tolist() == [1 + 4]
    pixels.close()


def test_images_follow_the_arm():
    env = make_env(TASK, cameras=("corner", "gripperPOV"), image_size=SIZE, max_episode_steps=STEPS, seed=0)
    td = env.reset()
    first = {c: td[*IMAGE, c].clone() for c in ("corner", "gripperPOV")}
    for _ in range(8):
        td.set(keys.ACTION, torch.tensor([1.0, 0.0, 1.0, 0.0]))
        td = env.step(td)["next"]
    for cam, image in first.items():
        assert image.float().std() > 10  # not a blank frame
        assert (td[*IMAGE, cam].float() - image.float()).abs().mean() > 1.0, cam
    env.close()


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="'nope'"):
        make_env(TASK, cameras=("corner", "nope"), max_episode_steps=STEPS)
    with pytest.raises(ValueError, match="string 'corner'"):
        TaskEnv(TASK, cameras="corner")
    env = make_env(TASK, cameras=("corner",), image_size=SIZE, max_episode_steps=STEPS, num_envs=2)
    td = env.reset().set(keys.ACTION, env.action_spec.rand()).set(keys.RENDER, torch.ones(2, dtype=torch.bool))
    with pytest.raises(ValueError, match="'render' must be a bool tensor of shape \\[2, 1\\]"):
        env.step(td)
    env.close()


@pytest.mark.slow  # with the robosuite test below, what kept this module's fast tests past the guard's 20 s of CPU on a clean clone
def test_task_env_pickles_and_batches():
    factory = pickle.loads(pickle.dumps(TaskEnv(TASK, max_episode_steps=STEPS, cameras=("gripperPOV",), image_size=SIZE)))
    assert "cameras=('gripperPOV',)" in repr(factory)
    env = factory.batched(2)
    assert env.reset()[*IMAGE, "gripperPOV"].shape == (2, 3, SIZE, SIZE)
    env.close()
    assert repr(TaskEnv(TASK)) == f"TaskEnv({TASK!r}, max_episode_steps=300)"  # the vector factory as before
    conditioned = TaskEnv(TASK, max_episode_steps=STEPS, cameras=("corner",), image_size=SIZE, conditioning=[0.0, 1.0])()
    check_env_specs(conditioned)
    td = conditioned.reset()
    assert torch.equal(td[keys.OBS, keys.STATE], torch.cat([td[keys.PRIVILEGED][:4], torch.tensor([0.0, 1.0])]))
    conditioned.close()


@pytest.mark.slow
def test_robosuite_lift_cameras():
    pytest.importorskip("robosuite")
    env = make_env("Lift", cameras=("agentview", "robot0_eye_in_hand"), image_size=SIZE, max_episode_steps=10, seed=0)
    check_env_specs(env)
    td = env.rollout(2)
    assert torch.equal(td["next", keys.OBS, keys.STATE], td["next", keys.PRIVILEGED][..., :5])
    for cam in ("agentview", "robot0_eye_in_hand"):
        image = td["next", *IMAGE, cam]
        assert image.shape == (2, 3, SIZE, SIZE) and image.dtype == torch.uint8 and image.float().std() > 10
    env.close()
