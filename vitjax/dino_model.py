"""A DINO pretraining's networks on disk: student and teacher (backbone + DINO head) and the loss's centre.

    DIR/params/    orbax: {"student": {"backbone", "head"}, "teacher": {"backbone", "head"}, "center": (1, K)}
    DIR/dino.json  {"format": "vitjax.dino", "format_version": 1, "vit": ViTConfig, "head": DINOHeadConfig,
                    "epoch": epochs done, "source": ...}

Written by `python -m train.pretrain` at the end of a run (vitjax/store.py: atomic, strict on reading back) and
read by `python -m convert.flax_to_dino`, which turns it into DINO's own checkpoint.pth. The teacher's backbone
alone is also written as a plain backbone directory (`vitjax.vit.save`) for `train.run --init`.
"""

from __future__ import annotations

import dataclasses

from vitjax import dino_head, param_tree, store, vit

DINO = store.Format("vitjax.dino", 1, "dino.json", "{path} is not a vitjax DINO directory: dino.json is missing")


def expected_shapes(vit_config: vit.ViTConfig, head_config: dino_head.DINOHeadConfig) -> dict:
    """Flat {name: shape} of the saved tree."""
    net = {"backbone": vit.param_shapes(vit_config), "head": dino_head.param_shapes(head_config)}
    return param_tree.flatten({"student": net, "teacher": net}) | {"center": (1, head_config.out_dim)}


def save(out_dir, state: dict, vit_config: vit.ViTConfig, head_config: dino_head.DINOHeadConfig, epoch: int,
         source: dict, *, overwrite: bool = False):
    """Write student, teacher and centre of a DINO train state (train/pretrain/dino_step.py) to `out_dir`."""
    tree = {"student": state["student"], "teacher": state["teacher"], "center": state["center"]}
    store.check_shapes(tree, expected_shapes(vit_config, head_config), "DINO state does not match its configs")
    record = {"vit": dataclasses.asdict(vit_config), "head": dataclasses.asdict(head_config), "epoch": int(epoch),
              "source": source}
    return store.save(out_dir, tree, DINO, record, overwrite=overwrite)


def load(path) -> tuple[dict, dict]:
    """(record, {"student", "teacher", "center"}) of a directory `save` wrote; strict (vitjax/store.py)."""
    record = store.read_record(path, DINO)
    try:
        vit_config = vit.config_from_record({"config": record.get("vit")})
        head_config = dino_head.DINOHeadConfig(**record.get("head", {}))
    except store.CheckpointFormatError:
        raise
    except TypeError as e:
        raise store.CheckpointFormatError(f"{path}: dino.json head config is invalid: {e}") from None
    except ValueError as e:
        raise store.CheckpointFormatError(f"{path}: dino.json is invalid: {e}") from None
    if not isinstance(record.get("epoch"), int):
        raise store.CheckpointFormatError(f"{path}: dino.json has no integer epoch")
    state = store.load_params(path, DINO, expected_shapes(vit_config, head_config))
    return record | {"vit": dataclasses.asdict(vit_config), "head": dataclasses.asdict(head_config)}, state
