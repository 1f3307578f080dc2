"""Who corrects the robot and when: operators, gates, the intervention wrapper; scripted, replay, teleop."""
from fdtorchrl.operators.base import Gate, Operator
from fdtorchrl.operators.gating import AnyGate, DisagreementGate, RandomStepGate
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.operators.replay import ReplayOperator
from fdtorchrl.operators.scripted import LiftExpert, MetaWorldExpert, scripted_expert
from fdtorchrl.operators.teleop import DeviceEvent, DeviceStream, KeyboardDevice, QueueDevice, TeleopOperator

__all__ = [
    "AnyGate",
    "DeviceEvent",
    "DeviceStream",
    "DisagreementGate",
    "Gate",
    "InterventionPolicy",
    "KeyboardDevice",
    "LiftExpert",
    "MetaWorldExpert",
    "Operator",
    "QueueDevice",
    "RandomStepGate",
    "ReplayOperator",
    "TeleopOperator",
    "scripted_expert",
]
