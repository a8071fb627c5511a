"""Tools around the node that are not the node: the real-time replay harness of the demo, tests and benchmarks."""
