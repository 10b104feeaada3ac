"""MetaWorld's scripted policy (the demonstrator) as a chunk policy for the closed loop."""

from __future__ import annotations

from sgdapp.drivers.interfaces import Action, Observation
from sgdapp.sim.metaworld.env import MetaWorldEnv

EXPERT = "expert (metaworld.policies)"
"""`EvalReport.checkpoint` of the scripted expert's evaluation."""


class ExpertPolicy:
    """One action per chunk from the env's scripted policy: its success on the evaluation scenes
    is the ceiling of its demos."""

    n_obs_steps = 1

    def __init__(self, env: MetaWorldEnv) -> None:
        self.env = env

    def reset(self) -> None:
        pass

    def act(self, history: list[Observation]) -> list[Action]:
        return [self.env.expert_action()]
