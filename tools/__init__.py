"""The ``torquematch`` command: launch engine, topic/bag/db/query/eval/bench tools."""
