"""Write a randomly initialised ViT-S/8 in DINO's exact checkpoint format, a stand-in for the real weights.

    python -m convert.random_dino --out runs/random_dino_vits8.pth [--depth 12] [--seed 0]

The file has the keys, shapes and dtypes of `dino_deitsmall8_300ep_pretrain.pth` (a plain state_dict of float32
tensors) with DINO's initialisation, so the whole pipeline can be tried before the real file is at hand. Its
features are random: the paper's results need the DINO weights, supplied by the user.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax

from convert import dino_names
from vitjax import vit
from vitjax.cli_exit import EXIT_REFUSED


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m convert.random_dino", description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--depth", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not 1 <= args.depth <= 12:
        print(f"random_dino: error: --depth must be 1..12, got {args.depth}", file=sys.stderr)
        return EXIT_REFUSED
    import torch

    params = vit.init(jax.random.key(args.seed), vit.ViTConfig(depth=args.depth))
    state_dict = {k: torch.tensor(v) for k, v in dino_names.to_dino(params).items()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp-{os.getpid()}")
    torch.save(state_dict, tmp)
    os.replace(tmp, args.out)  # never leave a truncated file under the final name
    print(f"wrote {args.out}: random DINO ViT-S/8, {args.depth} blocks, {vit.param_count(params):,} parameters")
    return 0


if __name__ == "__main__":
    sys.exit(main())
