"""The benchmarks: Table I with its deployment peers, the step profile, robot latency. Nothing imports this room."""
