"""The JSON behind every number the README shows, and the renderer that writes the README's tables from it.

Each results/*.json (and results/closed_loop/*.json) is the output of one command, and starts with the run
record of cli/run_record.py: {"command", "commit", "dirty", "machine", "date"}; files transcribed from an
earlier README, whose raw output was not kept, say so in "provenance". `python -m results.render` rewrites the
README between its `<!-- results:NAME -->` markers; `--check` only compares (tests/test_results.py runs it).
"""
