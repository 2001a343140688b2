"""Runtime fixes for gym-duckietown 6.1.34, applied from the bridge side (SIMULATOR VENV ONLY).

Nothing in site-packages is edited: we rebind module attributes at import time in the server process.

1. `render_obs(segment=True)` crashes with "unhashable type: 'list'": `graphics.load_texture` is
   `lru_cache`d and `objmesh` passes `segment_into_color` as a list. We hand `objmesh` a wrapper that
   turns lists into tuples before the cached call.
2. `domain_rand=True` + segment mode crashes in `graphics.get_texture`: it calls `rng.randint`, but the
   simulator's rng is a numpy `Generator` (which has `integers`). `Texture.bind` looks `get_texture` up
   in the module globals at call time, so rebinding `graphics.get_texture` fixes every caller.
3. Map files outside the package: `Simulator._load_map` reduces a path to its basename and resolves it
   with `get_resource_path`, which only knows the package's data (and the current directory). We
   rebind `simulator.get_resource_path` to look in our own registry first.
"""
from __future__ import annotations

import os

_MAPS: dict[str, str] = {}  # "name.yaml" -> absolute path of one of our map files
_applied = False


class _RandintAdapter:
    """Gives a numpy Generator the legacy `randint(low, high)` that graphics.get_texture calls."""

    def __init__(self, gen):
        self._gen = gen

    def randint(self, low, high=None, size=None):
        return self._gen.integers(low, high, size=size)

    def __getattr__(self, name):
        return getattr(self._gen, name)


def register_map(path: str) -> str:
    """Make a map YAML file loadable by name; returns the name to pass as `map_name`."""
    path = os.path.abspath(path)
    base = os.path.basename(path)
    if not base.endswith(".yaml"):
        raise ValueError(f"map file must end in .yaml: {path}")
    _MAPS[base] = path
    return base[: -len(".yaml")]


def apply() -> None:
    """Install the three fixes once (call after DISPLAY is set, before gym_duckietown is imported)."""
    global _applied
    if _applied:
        return
    import pyglet

    # pyglet's default debug_gl calls glGetError after every GL call: pure overhead for us.
    pyglet.options["debug_gl"] = False
    from gym_duckietown import graphics, objmesh, simulator
    import logging

    logging.getLogger("gym-duckietown").setLevel(logging.WARNING)  # it logs every texture at DEBUG

    cached_load = graphics.load_texture

    def load_texture(tex_path, segment=False, segment_into_color=None):
        if isinstance(segment_into_color, list):
            segment_into_color = tuple(segment_into_color)
        return cached_load(tex_path, segment, segment_into_color)

    objmesh.load_texture = load_texture

    orig_get_texture = graphics.get_texture

    def get_texture(tex_name, rng=None, segment=False):
        if rng is not None and not hasattr(rng, "randint"):
            rng = _RandintAdapter(rng)
        return orig_get_texture(tex_name, rng, segment)

    graphics.get_texture = get_texture

    orig_resource = simulator.get_resource_path

    def get_resource_path(basename):
        if basename in _MAPS:
            return _MAPS[basename]
        return orig_resource(basename)

    simulator.get_resource_path = get_resource_path
    _applied = True


def map_exists(name: str) -> bool:
    """True if `name` (no .yaml) is one of ours or one of the package's maps."""
    from duckietown_world.resources import get_resource_path

    if f"{name}.yaml" in _MAPS:
        return True
    try:
        get_resource_path(f"{name}.yaml")
        return True
    except Exception:  # ZKeyError: unknown resource
        return False
