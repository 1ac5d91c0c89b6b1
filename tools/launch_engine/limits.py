"""The limits of a launch description, so that no file can exhaust memory or time.

Each is checked before anything starts and refused with file:line (README, Security).
"""

MAX_FILE_BYTES = 256 * 1024
"""Size of one launch file (the top-level one and each included one)."""

MAX_YAML_DEPTH = 64
"""Nesting of YAML collections within one file."""

MAX_INCLUDE_DEPTH = 16
"""Includes within includes."""

MAX_INCLUDES = 1_000
"""``include`` actions resolved in total (one file included from many places counts each)."""

MAX_NODES = 1_000
"""Nodes in a resolved graph."""

MAX_VALUE_CHARS = 64 * 1024
"""Length of an attribute once its substitutions are performed."""
