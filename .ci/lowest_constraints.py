"""Print pip constraints pinning every [project] dependency of pyproject.toml to its lower
bound (``name>=X`` -> ``name==X``), for the lowest-versions test run (``make test-lowest``).

A dependency without a ``>=`` lower bound is an error: the run could not test it.
"""

import re
import sys
import tomllib

with open(sys.argv[1] if len(sys.argv) > 1 else "pyproject.toml", "rb") as handle:
    dependencies = tomllib.load(handle)["project"]["dependencies"]
for dependency in dependencies:
    match = re.fullmatch(r"\s*([A-Za-z0-9_.\-]+)\s*>=\s*([0-9][0-9A-Za-z.]*)\s*(,.*)?", dependency)
    if match is None:
        sys.exit(f"lowest_constraints: {dependency!r} has no '>=' lower bound")
    print(f"{match.group(1)}=={match.group(2)}")
