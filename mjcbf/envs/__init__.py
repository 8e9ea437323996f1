"""Gymnasium environments and the paper's scenarios."""

from mjcbf.envs.model import ArmParameters, build_model
from mjcbf.envs.scenarios import SCENARIOS, Scenario, get_scenario
from mjcbf.envs.two_link_arm import TwoLinkArmEnv

__all__ = ["SCENARIOS", "ArmParameters", "Scenario", "TwoLinkArmEnv", "build_model", "get_scenario"]
