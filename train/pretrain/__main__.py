"""python -m train.pretrain: DINO / iBOT pretraining (see train/pretrain/cli.py)."""

import sys

from train.pretrain.cli import main

sys.exit(main())
