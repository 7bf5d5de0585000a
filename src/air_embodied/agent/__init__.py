"""The AIR agent (paper §III-D), one module per stage:

- ``voxelmap``: the voxel map gamma, a mapping object with read/write and a rigid move;
- ``mapping``: Omega sampled around the object into the map, summarised by direction;
- ``schema``: the reasoner's answer L_H, validated; ``answer``: the compact answer a
  language model writes, its schema built per decision from the situation;
- ``reasoner``: the reasoner protocol, the situation it is told, the ``rule`` backend;
- ``llm``: the OpenAI-compatible backend and the replay of a recorded run; ``tools``: what
  a model may ask for; ``backends``: the reasoners by name;
- ``viewpoints``: free-space viewpoint synthesis (eqs. 8-11 and eq. 1's path cost);
- ``manipulation``: contact-point scoring (phi_a) and the executable push;
- ``closed_loop``: checks of executed views against the model, corrective moves;
- ``planner``: the planners ``air``, ``air-no-manip``, ``air-no-loop`` and ``llm-only``.
"""

from .backends import REASONERS, make_reasoner
from .config import AgentConfig
from .reasoner import Reasoner, RuleReasoner, Situation
from .schema import Understanding
from .voxelmap import VoxelMap

__all__ = [
    "REASONERS",
    "AgentConfig",
    "Reasoner",
    "RuleReasoner",
    "Situation",
    "Understanding",
    "VoxelMap",
    "make_reasoner",
]
