"""Navigation: frame sources, the robot loop, the simulator bridge, evaluation and benchmarks."""
