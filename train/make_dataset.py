"""Make a labelled dataset in the VOC layout (see train/datasets/voc_writer.py), from the simulator or from labelme.

    python -m train.make_dataset sim --out data/sim_3000 --n 3000 --seed 7 --resolution 240   # the sim preset's data
    python -m train.make_dataset sim --out data/duckietown_sim --n 100 --seed 42 --resolution 240 --poses lane
                                     [--maps vitjax_loop vitjax_obstacles]
    python -m train.make_dataset labelme --in my_annotations/ --out data/my_duckietown

`sim` renders frames from the Duckietown simulator (needs `bash sim/setup.sh` once) at poses spread along
the lanes with realistic offsets and heading errors, with per-pixel labels from the simulator's own scene
(sim). `labelme` imports labelme JSON files (the authors' real-data path). Both split 70/15/15 with
`--seed` (default 42), write atomically, and refuse bad input with one line and exit code 2. `--out` is checked
before any work: it never is, contains or lies inside `--in`, is never the current directory or a parent of it,
and an existing one is replaced (`--overwrite`) only when it is empty or a dataset this command wrote.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from train.datasets import labelme as labelme_import
from train.datasets import sim_dataset
from train.datasets import voc_writer
from vitjax.atomic_dir import check_output
from cli.exit_codes import EXIT_REFUSED


def inputs_of(args) -> list[tuple[str, Path]]:
    return [("--in", args.in_dir)] if args.source == "labelme" else []


def run_labelme(args) -> dict:
    paths = labelme_import.find_annotations(args.in_dir)

    def samples():
        for i, path in enumerate(tqdm(paths, desc="labelme", unit="file", disable=not sys.stderr.isatty())):
            rgb, label = labelme_import.read_annotation(path)
            yield i, path.stem, rgb, label

    info = {"source": "labelme", "input": str(args.in_dir)}
    # Images read through imagePath may lie outside --in (e.g. in an earlier dataset): inputs all the same.
    inputs = inputs_of(args) + labelme_import.referenced_images(paths)
    return voc_writer.write_dataset(args.out, len(paths), samples(), seed=args.seed, overwrite=args.overwrite,
                                    info=info, inputs=inputs)


def run_sim(args) -> dict:
    return sim_dataset.generate(args)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.make_dataset", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="source", required=True)
    sim = sub.add_parser("sim", help="render a labelled dataset in the Duckietown simulator")
    sim.add_argument("--n", type=int, default=100, help="number of frames")
    sim.add_argument("--maps", nargs="+", default=list(sim_dataset.SIM_MAPS))
    sim.add_argument("--resolution", type=int, default=480, help="camera frame height; width is 4/3 of it")
    sim.add_argument("--poses", choices=tuple(sim_dataset.POSE_SPREADS), default="drift",
                     help="drift: half the frames off course (up to 16 cm, 0.7 rad); lane: near the lane centre "
                          "(8 cm, 0.35 rad; the bundled set); hard: half of them before a road object, part way "
                          "into the other lane (the states of a pass), the rest as drift")
    sim.add_argument("--dress-objects", action="store_true",
                     help="every object at a random size and colour per frame (render and labels alike)")
    lm = sub.add_parser("labelme", help="import labelme JSON annotations")
    lm.add_argument("--in", dest="in_dir", required=True, type=Path)
    for p in (sim, lm):
        p.add_argument("--out", required=True, type=Path)
        p.add_argument("--seed", type=int, default=42, help="split (and, for sim, pose) seed")
        p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = parser.parse_args(argv)
    try:
        # Before reading or rendering anything: a refused --out costs one line, not a simulator run. The writer
        # checks again just before its rename.
        check_output(args.out, overwrite=args.overwrite, owner=voc_writer.DATASET_OWNER, inputs=inputs_of(args),
                     flag="--out")
        info = run_sim(args) if args.source == "sim" else run_labelme(args)
    except (ValueError, RuntimeError) as e:  # LabelmeError, SimError, bad arguments: all one line
        print(f"make_dataset: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as e:
        print(f"make_dataset: error: cannot write {args.out}: {e.strerror or e}", file=sys.stderr)
        return 1
    freq = ", ".join(f"{k} {v:.3f}" for k, v in info["class_pixel_frequency"].items() if v > 0)
    print(f"wrote {args.out}: {info['splits']}; class pixel frequency: {freq}")
    print(f"contact sheet: {args.out / 'contact_sheet.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
