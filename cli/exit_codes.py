"""The exit status of every project CLI that refuses its input (one line on stderr, nothing written).

2 is argparse's own status for a bad flag, so a malformed command line and a well-formed one with a bad value
(an unknown map, a resolution that is not a multiple of 8, a missing checkpoint) read the same to a script.
"""

EXIT_REFUSED = 2
EXIT_PEER_LOST = 3  # a multi-process run whose other process died or never came (train/peer_watch.py)
