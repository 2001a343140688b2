"""An argparse parser whose errors are one line and exit code 2 (argparse's default also prints the usage):

    p = OneLineParser("profile_cnn", prog="python -m nav.bench.profile_cnn", description=...)
    p.parse_args(["--rounds", "x"])   # stderr: "profile_cnn: error: argument --rounds: invalid int value: 'x'"
"""

from __future__ import annotations

import argparse
import sys

from cli.exit_codes import EXIT_REFUSED


class OneLineParser(argparse.ArgumentParser):
    def __init__(self, name: str, **kwargs):
        super().__init__(**kwargs)
        self.name = name  # what the error line starts with

    def error(self, message):
        print(f"{self.name}: error: {message}", file=sys.stderr)
        sys.exit(EXIT_REFUSED)
