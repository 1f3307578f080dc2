"""Who corrects the robot and when: operators, gates, the intervention wrapper; scripted, replay, teleop, env-reported."""

from fdtorchrl.operators.base import Gate, Operator
from fdtorchrl.operators.env_reported import EnvInterventionPolicy, EnvOperator, InterventionInfoReader, InterventionReport, ScriptedTakeover, read_interventions
from fdtorchrl.operators.gating import AnyGate, DisagreementGate, RandomStepGate
from fdtorchrl.operators.imperfect import ActionModel, BiasedOperator, ImperfectControl, NoisyOperator, SloppyOperator, apply_operator_model
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.operators.replay import ReplayOperator
from fdtorchrl.operators.scripted import LiftExpert, MetaWorldExpert, scripted_expert
from fdtorchrl.operators.teleop import DeviceEvent, DeviceStream, KeyboardDevice, QueueDevice, TeleopOperator

__all__ = [
    "ActionModel",
    "AnyGate",
    "BiasedOperator",
    "DeviceEvent",
    "DeviceStream",
    "DisagreementGate",
    "EnvInterventionPolicy",
    "EnvOperator",
    "Gate",
    "ImperfectControl",
    "InterventionInfoReader",
    "InterventionPolicy",
    "InterventionReport",
    "KeyboardDevice",
    "LiftExpert",
    "MetaWorldExpert",
    "NoisyOperator",
    "Operator",
    "QueueDevice",
    "RandomStepGate",
    "ReplayOperator",
    "ScriptedTakeover",
    "SloppyOperator",
    "TeleopOperator",
    "apply_operator_model",
    "read_interventions",
    "scripted_expert",
]
