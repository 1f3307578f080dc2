"""Operator models (fdtorchrl.operators.imperfect): each changes what it must and nothing else."""
import dataclasses
import json

import pytest
import torch
from tensordict import TensorDict

from conftest import LinearFieldPolicy
from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.experiment import ExperimentConfig, gated, load_config_json
from fdtorchrl.operators import Gate, InterventionPolicy, Operator
from fdtorchrl.operators.imperfect import BiasedOperator, ImperfectControl, NoisyOperator, SloppyOperator, apply_operator_model
from fdtorchrl.randomness import generators, undeclared_generators
from fdtorchrl.io import safe_torch_load
from fdtorchrl.session import CHECKPOINT, Session
from test_open_library import point_config
from tiny import ZeroExecutor, crash_on_update
from user_env import GoalOperator, PointEnv


class Const(Operator):
    """Always the same action (A = 4)."""

    def __init__(self, value=(0.0, 0.0, 0.0, 0.0)):
        self.value = torch.tensor(value)
        self.resets = 0

    def act(self, obs):
        return self.value.expand(obs.shape[0], -1).clone()

    def reset(self, mask):
        self.resets += 1


class FiresAt(Gate):
    """Fires at the given steps of every episode."""

    def __init__(self, *steps):
        self.steps = set(steps)

    def __call__(self, td):
        step = td.get(keys.STEP_COUNT).reshape(td.batch_size)
        return torch.tensor([int(s) in self.steps for s in step])


class RandomFiring(Gate):
    """Fires with probability ``p`` at each step (its own generator)."""

    def __init__(self, p, seed):
        self.p, self.gen = p, torch.Generator().manual_seed(seed)

    def generators(self):
        return [self.gen]

    def __call__(self, td):
        return torch.rand(td.batch_size, generator=self.gen) < self.p


class SelfGating(Const, Gate):
    """A self-gating operator (as a replay or a device): in control at steps 2..4, counts its resets."""

    def __call__(self, td):
        return (td.get(keys.STEP_COUNT).reshape(td.batch_size) >= 2) & (td.get(keys.STEP_COUNT).reshape(td.batch_size) <= 4)

    def release(self, td):
        return ~self(td)


def rollout(operator, gate, takeover_steps, steps, n=1):
    """The ``[steps, n]`` intervened flags and the ``[steps, n, 4]`` actions of an InterventionPolicy over a zero policy."""
    policy = InterventionPolicy(ZeroExecutor(), operator, gate, takeover_steps=takeover_steps)
    carry, flags, actions = {}, [], []
    for t in range(steps):
        td = policy(TensorDict({keys.OBS: torch.zeros(n, 4), keys.STEP_COUNT: torch.full((n, 1), t), **carry}, [n]))
        carry = {keys.TAKEOVER_LEFT: td.get(keys.TAKEOVER_LEFT)}
        flags.append(td.get(keys.INTERVENED)[:, 0])
        actions.append(td.get(keys.ACTION))
    return torch.stack(flags), torch.stack(actions)


def steps_in_control(operator, gate, takeover_steps, steps):
    return rollout(operator, gate, takeover_steps, steps)[0][:, 0].nonzero().flatten().tolist()


# --- action models -------------------------------------------------------------------------
def test_noise_has_mean_zero_and_std_sigma_per_dim():
    sigma = [0.05, 0.1, 0.2, 0.3]
    op = NoisyOperator(Const(), sigma, generator=torch.Generator().manual_seed(0))
    draws = torch.cat([op.act(torch.zeros(2000, 4)) for _ in range(5)])  # 10,000 draws per dim; clipping at 1 is > 3 sigma away
    assert draws.mean(0).abs().max() < 0.01
    assert torch.allclose(draws.std(0), torch.tensor(sigma), rtol=0.03)
    assert (draws[1:] != draws[:-1]).all()  # independent per env


def test_bias_is_added_exactly_and_clamped_to_the_bound():
    inner = Const((0.1, -0.2, 0.3, 0.9))
    out = BiasedOperator(inner, [0.25, 0.5, -0.125, 0.5], bounds=ActionBounds.box(-1.0, 1.0, 4)).act(torch.zeros(3, 4))
    assert torch.equal(out, (inner.value + torch.tensor([0.25, 0.5, -0.125, 0.5])).clamp(-1, 1).expand(3, -1))
    assert out[0, 3] == 1.0  # 0.9 + 0.5 at the bound
    asymmetric = BiasedOperator(inner, [0.25, 0.5, -0.125, 0.5], bounds=ActionBounds([0.0, 0.0, 0.2, 0.0], [0.3, 1.0, 1.0, 255.0])).act(torch.zeros(1, 4))
    assert asymmetric[0].tolist() == pytest.approx([0.3, 0.3, 0.2, 1.4])  # clamped per dim to the env's bounds, whatever they are
    assert BiasedOperator(inner, 5.0).act(torch.zeros(1, 4))[0].tolist() == pytest.approx([5.1, 4.8, 5.3, 5.9])  # no bounds given: not clamped
    assert torch.equal(BiasedOperator(inner, 0.0).act(torch.zeros(1, 4))[0], inner.value)  # nothing else changes
    with pytest.raises(ValueError, match=r"got 3 values per dim \[.*\], expected one number or 4"):
        BiasedOperator(inner, [0.1, 0.1, 0.1]).act(torch.zeros(1, 4))


def test_sloppy_scales_and_wobbles_at_its_period_with_a_phase_drawn_per_episode():
    inner = Const((0.8, 0.8, 0.8, 1.0))
    op = SloppyOperator(inner, scale=[0.5, 0.5, 0.5, 1.0], wobble=[0.2, 0.2, 0.2, 0.0], period=10, generator=torch.Generator().manual_seed(0))
    a = torch.stack([op.act(torch.zeros(2, 4)) for _ in range(20)])  # [t, env, dim]
    assert torch.equal(a[..., 3], torch.ones(20, 2))  # the gripper, scale 1 and no wobble, is untouched
    wave = a[..., :3] - 0.4
    assert wave.abs().max() <= 0.2 + 1e-6 and wave.abs().max() > 0.15
    assert torch.allclose(wave[:10], wave[10:], atol=1e-5)  # period 10
    assert not torch.allclose(wave[:, 0], wave[:, 1])  # another phase per env
    op.reset(torch.tensor([True, False]))
    b = op.act(torch.zeros(2, 4))
    assert not torch.allclose(b[0], a[0, 0]) and torch.allclose(b[1], a[0, 1])  # env 0 restarts at a new phase, env 1 goes on (t = 20 = 2 periods)


# --- control models ------------------------------------------------------------------------
def test_with_every_model_off_it_intervenes_exactly_where_the_intervention_policy_would():
    for steps in (3, None):
        expected, _ = rollout(Const(), RandomFiring(0.2, seed=1), steps, 200, n=3)
        gate = RandomFiring(0.2, seed=1)
        control = ImperfectControl(Const(), gate, steps)
        got, _ = rollout(control, control, None, 200, n=3)
        assert torch.equal(got, expected)


@pytest.mark.parametrize("lag", [0, 1, 4])
def test_lag_takes_over_exactly_k_steps_after_the_gate_fires_and_ignores_it_meanwhile(lag):
    control = ImperfectControl(Const(), FiresAt(5, 6, 7), 3, lag=lag)  # it keeps firing during the wait: one takeover
    assert steps_in_control(control, control, None, 20) == [5 + lag, 6 + lag, 7 + lag] if lag else [5, 6, 7]
    control = ImperfectControl(Const(), FiresAt(5, 12), 3, lag=4)
    assert steps_in_control(control, control, None, 25) == [9, 10, 11, 16, 17, 18]


def test_lag_policy_acts_meanwhile_and_a_new_episode_drops_a_pending_takeover():
    control = ImperfectControl(Const((0.5, 0.5, 0.5, 0.5)), FiresAt(3), 2, lag=5)
    flags, actions = rollout(control, control, None, 12)
    assert flags[:, 0].nonzero().flatten().tolist() == [8, 9]
    assert (actions[:8] == 0).all() and (actions[8:10] == 0.5).all()  # the zero policy acts while the operator reacts
    control = ImperfectControl(Const(), FiresAt(3), 2, lag=5)
    rollout(control, control, None, 5)
    assert steps_in_control(control, control, None, 3) == []  # restarted at step 0: the takeover latched at 3 + 5 never comes


@pytest.mark.parametrize(("fraction", "steps"), [(1.0, 10), (0.5, 5), (0.34, 3), (0.01, 1)])
def test_hand_back_after_the_fraction_of_takeover_steps(fraction, steps):
    control = ImperfectControl(Const(), FiresAt(2), 10, hand_back=fraction)
    assert steps_in_control(control, control, None, 20) == list(range(2, 2 + steps))


def test_hand_back_needs_a_planned_takeover_length():
    with pytest.raises(ValueError, match=r"^hand_back=0.5 is a fraction of takeover_steps, but this operator holds control until it hands back itself"):
        ImperfectControl(Const(), FiresAt(2), None, hand_back=0.5)


@pytest.mark.parametrize("p", [0.0, 0.3, 0.8, 1.0])
def test_attention_notices_a_fraction_p_of_the_firings(p):
    control = ImperfectControl(Const(), FiresAt(*range(1000)), 1, attention=p, generator=torch.Generator().manual_seed(0))
    flags, _ = rollout(control, control, None, 500, n=8)  # fires every step; a 1-step takeover leaves the next step idle
    assert control.firings == 4000
    assert abs(control.noticed / control.firings - p) < 0.025
    assert int(flags.sum()) == control.noticed  # each noticed firing is one takeover, nothing else


def test_self_gating_operators_are_reset_once_per_episode_start():
    inner = SelfGating()
    op, gate, steps = apply_operator_model({"noise": 0.0, "lag": 1}, inner, inner, None, seed=0)
    assert steps is None and op is gate
    rollout(op, gate, steps, 6)
    assert inner.resets == 1
    assert steps_in_control(op, gate, None, 8) == [3, 4]  # it takes over one step late and hands back when it says (at 5): lag is on takeovers only


# --- seeds, generators, composition ------------------------------------------------------
def test_same_seed_same_draws_and_every_generator_is_declared():
    spec = {"noise": 0.3, "wobble": 0.2, "attention": 0.5}

    def run(seed):
        op, gate, steps = apply_operator_model(spec, Const(), RandomFiring(0.5, seed=3), 4, seed=seed)
        return op, rollout(op, gate, steps, 60, n=2)

    a, (fa, xa) = run(7)
    _, (fb, xb) = run(7)
    _, (fc, xc) = run(8)
    assert torch.equal(fa, fb) and torch.equal(xa, xb)
    assert not torch.equal(xa, xc) and not torch.equal(fa, fc)
    declared = generators(a)
    assert len(declared) == 4  # attention, noise, sloppy's phases, then the gate's
    assert undeclared_generators(a) == [] and undeclared_generators(a.operator) == []
    for g in declared:  # reseeding exactly the declared generators replays every draw
        g.manual_seed(123)
    first = rollout(a, a, None, 30, n=2)
    for g in declared:
        g.manual_seed(123)
    assert all(torch.equal(x, y) for x, y in zip(first, rollout(a, a, None, 30, n=2)))


def test_two_models_stacked_each_do_their_part():
    op = NoisyOperator(BiasedOperator(Const(), 0.5), 0.1, generator=torch.Generator().manual_seed(0))
    draws = op.act(torch.zeros(5000, 4))
    assert (draws.mean(0) - 0.5).abs().max() < 0.01 and torch.allclose(draws.std(0), torch.full((4,), 0.1), rtol=0.05)
    op, gate, steps = apply_operator_model({"noise": 0.1, "lag": 2, "hand_back": 0.5}, Const(), FiresAt(3), 8, seed=0)
    flags, actions = rollout(op, gate, steps, 12)
    assert flags[:, 0].nonzero().flatten().tolist() == [5, 6, 7, 8]  # 2 late, 4 of 8
    assert (actions[5:9] != 0).all() and (actions[:5] == 0).all() and (actions[9:] == 0).all()


def test_the_config_applies_the_models_with_a_seed_from_its_own():
    cfg = ExperimentConfig(operator_model={"noise": 0.2, "lag": 3}, takeover_steps=16)
    op, gate, steps = gated(cfg, Const())
    assert isinstance(op, ImperfectControl) and gate is op and steps is None
    assert op.lag == 3 and op.control_steps == 16 and isinstance(op.operator, NoisyOperator) and op.operator.sigma == 0.2
    seeded = gated(dataclasses.replace(cfg, operator_model={"noise": 0.2, "lag": 3, "seed": cfg.seed + 3}), Const())[0]
    assert torch.equal(op.act(torch.zeros(4, 4)), seeded.act(torch.zeros(4, 4)))  # the default seed is cfg.seed + 3
    plain = gated(ExperimentConfig(), Const())
    assert type(plain[0]) is Const and plain[2] == 16  # no model: the operator as it is


def test_sfts_demonstrations_come_from_the_imperfect_operator_without_its_control_models():
    from types import SimpleNamespace

    from fdtorchrl.experiment import make_behaviour
    from fdtorchrl.pretrain import NoisyExpertPolicy

    adapter = SimpleNamespace(collects="demonstration")  # what make_behaviour reads of SFT's adapter
    cfg = ExperimentConfig(algorithm="sft", operator_model={"bias": 0.25, "lag": 3, "attention": 0.5}, takeover_steps=16)
    behaviour = make_behaviour(cfg, adapter, ZeroExecutor(), operator=Const())
    assert isinstance(behaviour, NoisyExpertPolicy) and isinstance(behaviour.operator, BiasedOperator)  # bias: what it does
    assert not isinstance(behaviour.operator, ImperfectControl)  # lag / attention decide takeovers; a demonstrator drives every step
    assert torch.equal(behaviour.operator.act(torch.zeros(2, 4)), torch.full((2, 4), 0.25))
    plain = make_behaviour(ExperimentConfig(algorithm="sft"), adapter, ZeroExecutor(), operator=Const())
    assert type(plain.operator) is Const


@pytest.mark.parametrize(("spec", "message"), [
    ({"nosie": 0.1}, r"^operator_model has no setting 'nosie'; did you mean 'noise'\?"),
    ({"noise": -0.1}, r"^operator_model\['noise'\] = -0.1: expected sigma of Gaussian action noise"),
    ({"noise": [0.1, float("nan")]}, r"^operator_model\['noise'\] = \[0.1, nan\]: expected"),
    ({"lag": 1.5}, r"^operator_model\['lag'\] = 1.5: expected reaction lag in steps, an integer >= 0$"),
    ({"lag": True}, r"^operator_model\['lag'\] = True: expected"),
    ({"hand_back": 1.5}, r"^operator_model\['hand_back'\] = 1.5: expected hand back after this fraction of takeover_steps, in \(0, 1\]$"),
    ({"attention": -0.1}, r"^operator_model\['attention'\] = -0.1: expected probability"),
    ({"sloppy": 0}, r"^operator_model\['sloppy'\] = 0: expected"),
    ({"seed": -1}, r"^operator_model\['seed'\] = -1: expected"),
    ([("noise", 0.1)], r"^ExperimentConfig.operator_model must be a dict such as"),
])
def test_config_refuses_a_bad_operator_model_in_one_line(spec, message):
    with pytest.raises(ValueError, match=message):
        ExperimentConfig(operator_model=spec)


def test_hand_back_without_takeover_steps_is_refused_by_the_config():
    with pytest.raises(ValueError, match=r"^operator_model\['hand_back'\] = 0.5 is a fraction of takeover_steps, but takeover_steps is None"):
        ExperimentConfig(operator_model={"hand_back": 0.5}, takeover_steps=None)


def test_a_config_json_from_before_operator_model_still_loads(tmp_path):
    d = dataclasses.asdict(ExperimentConfig())
    del d["operator_model"]
    (tmp_path / "config.json").write_text(json.dumps(d))
    assert load_config_json(tmp_path / "config.json")["operator_model"] == {}


# --- end to end ---------------------------------------------------------------------------
def test_a_session_with_an_operator_model_learns_and_records_it(tmp_path):
    model = {"noise": 0.1, "lag": 1, "seed": 5}
    cfg = point_config(tmp_path, episodes=2, eval_every=2, eval_episodes=1, eval_in_background=False, operator_model=model)
    session = Session.create(cfg, base=LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2), env_fn=PointEnv, operator=GoalOperator())
    assert isinstance(session.behaviour.operator, ImperfectControl)
    metrics = session.run()
    assert metrics["totals"]["updates"] > 0 and metrics["totals"]["intervened_steps"] > 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["operator_model"] == model


def test_a_resumed_session_restores_the_models_draws(tmp_path):
    cfg = point_config(tmp_path, episodes=3, eval_every=3, eval_episodes=1, eval_in_background=False, operator_model={"noise": 0.1, "attention": 0.5})
    session = Session.create(cfg, base=LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2), env_fn=PointEnv, operator=GoalOperator())
    crash_on_update(session, 2)
    with pytest.raises(KeyboardInterrupt):
        session.run()
    saved = safe_torch_load(tmp_path / "run" / CHECKPOINT)["rng"]["operator"]
    assert len(saved) == 2  # attention, noise (the disagreement gate draws none)
    resumed = Session.open(tmp_path / "run", base=LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2), env_fn=PointEnv, operator=GoalOperator())
    assert all(torch.equal(g.get_state(), s) for g, s in zip(generators(resumed.behaviour.operator), saved))
    assert resumed.run()["totals"]["updates"] > 0
