"""Scenarios: plain data describing vehicles, references, sensing, designs and obstacles."""

from .base import AgentSpec, Obstacle, Scenario
from .paper import PAPER_SCENARIOS, paper_scenario

__all__ = ["AgentSpec", "Obstacle", "Scenario", "PAPER_SCENARIOS", "paper_scenario"]
