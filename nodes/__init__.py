"""The processes of the graph; each package keeps a pure core apart from its node loop."""
