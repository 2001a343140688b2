"""CLI plumbing shared by every command: exit codes, output-path checks, the run record of a results JSON."""
