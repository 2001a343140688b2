"""The one input-size rule of the project: an input side is a positive multiple of the ViT patch (8 pixels).

Every CLI and library entry point that takes a resolution checks it here, so the rule and its message
("--resolution must be a positive multiple of 8, got 100") are spelled once.
"""

from __future__ import annotations

import numbers

PATCH = 8  # pixels per patch side: DINO ViT-S/8 (the default of vitjax.vit.ViTConfig.patch_size)


def resolution_error(value, name: str = "resolution", patch: int = PATCH) -> str | None:
    """None when `value` is a positive multiple of `patch`, else the one-line message naming `name` and `value`
    (for callers that report through their own channel, e.g. argparse's `error`)."""
    # Integral admits numpy ints (sizes read from arrays); bool is excluded, or True would pass as 1.
    if isinstance(value, numbers.Integral) and not isinstance(value, bool) and value > 0 and value % patch == 0:
        return None
    return f"{name} must be a positive multiple of {patch}, got {value}"


def check_resolution(value, name: str = "resolution", patch: int = PATCH, error: type[Exception] = ValueError) -> int:
    """`value` unchanged when valid; otherwise raises `error` (ValueError unless the caller has its own type)."""
    message = resolution_error(value, name, patch)
    if message is not None:
        raise error(message)
    return value
