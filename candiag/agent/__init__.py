"""The agent: the paper's loop (core, pure) and its execution at the edge."""

from .core import AgentCore, Decision, Phase

__all__ = ["AgentCore", "Decision", "Phase"]
