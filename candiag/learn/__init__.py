"""``candiag model learn``: a draft model from what the robot does.

A bus (live, or recorded logs), the event channel and the processes are
watched; what they show becomes a model that passes ``model check`` as it
is, with every learned bound commented by the statistics it came from and
``FILL IN:`` comments where a person must say what no traffic tells
(strong dependencies, which service talks to which node).

- :mod:`~candiag.learn.stats`: streaming gap statistics (constant memory);
- :mod:`~candiag.learn.bus`: per CAN id and per CANopen node, from frames;
- :mod:`~candiag.learn.broker`: per topic and per call, from messages;
- :mod:`~candiag.learn.rules`: the rules that make bounds of statistics;
- :mod:`~candiag.learn.records`: what was learned of services and the broker, and names from files;
- :mod:`~candiag.learn.draft`: the model's YAML text;
- :mod:`~candiag.learn.sources`: the edges (python-can, psutil, MQTT,
  canopen's and cantools' file readers);
- :mod:`~candiag.learn.run`: one learning run, as the CLI asks for it.

docs/learn.md has the rules in words.
"""

from .bus import BusLearner
from .draft import Draft, draft
from .records import Names
from .run import LearnRequest, learn

__all__ = ["BusLearner", "Draft", "LearnRequest", "Names", "draft", "learn"]
