"""The closed-loop harness (infractions, laps, the episode), the privileged yardstick and the baselines."""
