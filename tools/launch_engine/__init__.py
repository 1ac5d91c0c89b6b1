"""The launch engine: ROS 2-style YAML launch files, checked whole, run as supervised processes.

- ``parser``: ``load``/``loads`` read a launch file (``launch:`` list of ``arg``, ``node``,
  ``include``, ``group``; ``$(var ...)``/``$(env ...)``), check all of it and resolve it
  into a ``LaunchGraph`` of ``NodeSpec`` objects, or raise one ``LaunchError`` listing every
  problem with file, line, entity and attribute.
- ``actions``: one module per action; each parses its own entity.
- ``supervisor``: starts each process in its own session, prefixes its output lines with
  its name, respawns, and stops everything on request within a deadline.
"""

from tools.launch_engine.context import LaunchGraph, NodeSpec
from tools.launch_engine.errors import LaunchError, Problem
from tools.launch_engine.parser import load, loads, node_packages

__all__ = ["LaunchError", "LaunchGraph", "NodeSpec", "Problem", "load", "loads", "node_packages"]
