"""Per-pixel class labels from the simulator's own scene (SIMULATOR VENV ONLY).

Why not the simulator's segment mode: duckies and duckiebots share one colour, duckiebot materials keep
their own vertex colours, and lane lines keep their texture shades, so colours cannot be mapped back to
classes. Instead we re-render the exact camera view (same `_render_img`, same pose, same camera noise)
with every surface drawn in a flat colour that encodes its class id in the green channel:
  - road tiles get a class texture made from the tile photo: yellow texels -> yellow-lane, white texels
    -> white-lane, the rest -> background (NEAREST filtering, so no blended ids);
  - every object is drawn with lighting emission = its class colour (vertex colours and textures off),
    so each kind gets its own id whatever its materials;
  - sky and ground are magenta in segment mode (green 0 -> background).
The pass renders into our own single-sample framebuffers, so edges are not anti-aliased into mixtures.
Result: (H, W) uint8 in the project's classes (0 background .. 5 duck; 6 hand never occurs here).
"""
from __future__ import annotations

import ctypes

import cv2
import numpy as np

# A copy of vitjax.classes.CLASS_NAMES: this file runs in the simulator venv, which has no vitjax (nor jax).
# tests/test_sim_bridge.py parses it and fails if the two lists ever differ.
CLASSES = ["_background_", "yellow-lane", "white-lane", "duckiebot", "sign", "duck", "hand"]
_ID = {name: i for i, name in enumerate(CLASSES)}
_STEP = 36  # green = class * 36; 6 * 36 = 216 < 255, far apart enough to decode by rounding
DRIVABLE = {"straight", "curve_left", "curve_right", "3way_left", "3way_right", "4way"}


def class_of_kind(kind: str) -> int:
    """Object kind in a map file -> project class. Other kinds (cone, barrier, house...) are background."""
    if kind == "duckie":
        return _ID["duck"]
    if kind == "duckiebot":
        return _ID["duckiebot"]
    if kind.startswith("sign") or kind == "trafficlight":
        return _ID["sign"]
    return _ID["_background_"]


def tile_classes(texture_path: str) -> np.ndarray:
    """(H, W) uint8 class map of a road tile photo by colour thresholds (top row first, as in the file).

    Measured on the 'photos' tiles: white tape has saturation < 48 (the curves' tape is beige), yellow
    tape >= 48 with hue 15..40 (OpenCV 0..180 scale); asphalt is darker than value 100. So: white =
    S <= 50 and V >= 140; yellow = hue 15..40, S >= 52, V >= 100. Red stop lines and asphalt stay
    background. A 5x5 closing per class fills texture speckle; white wins where both claim a texel.
    """
    hsv = cv2.cvtColor(cv2.imread(texture_path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2HSV)
    h, s, v = (hsv[..., i].astype(np.int32) for i in range(3))
    kernel = np.ones((5, 5), np.uint8)
    white = cv2.morphologyEx(((s <= 50) & (v >= 140)).astype(np.uint8), cv2.MORPH_CLOSE, kernel)
    yellow = cv2.morphologyEx(((h >= 15) & (h <= 40) & (s >= 52) & (v >= 100)).astype(np.uint8),
                              cv2.MORPH_CLOSE, kernel)
    out = np.zeros(h.shape, np.uint8)
    out[yellow > 0] = _ID["yellow-lane"]
    out[white > 0] = _ID["white-lane"]
    return out


class _ClassTexture:
    """Stands in for a tile's `Texture`: `bind()` binds our class texture with NEAREST filtering."""

    def __init__(self, tex):
        self.tex = tex

    def bind(self, segment=False):
        from pyglet import gl

        gl.glBindTexture(self.tex.target, self.tex.id)
        # _render_img sets LINEAR on whatever texture is bound; force NEAREST so ids never blend.
        gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, gl.GL_NEAREST)
        gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MAG_FILTER, gl.GL_NEAREST)


class _FlatMesh:
    """Stands in for an object's mesh: draws its triangles in one emissive colour, nothing else."""

    def __init__(self, mesh, cls: int):
        self.mesh, self.cls = mesh, cls

    def render(self, segment=False):
        from pyglet import gl

        def vec(*x):
            return (gl.GLfloat * 4)(*x)

        gl.glDisable(gl.GL_TEXTURE_2D)
        gl.glEnable(gl.GL_LIGHTING)  # lighting on + COLOR_MATERIAL off => vertex colours are ignored
        gl.glDisable(gl.GL_COLOR_MATERIAL)
        gl.glDisable(gl.GL_LIGHT0)
        gl.glLightModelfv(gl.GL_LIGHT_MODEL_AMBIENT, vec(0, 0, 0, 1))
        for which in (gl.GL_AMBIENT, gl.GL_DIFFUSE, gl.GL_SPECULAR):
            gl.glMaterialfv(gl.GL_FRONT_AND_BACK, which, vec(0, 0, 0, 1))
        gl.glMaterialfv(gl.GL_FRONT_AND_BACK, gl.GL_EMISSION, vec(0, self.cls * _STEP / 255.0, 0, 1))
        for vlist in self.mesh.vlists:
            vlist.draw(gl.GL_TRIANGLES)
        # Back to OpenGL's default material so the normal (lit) render is unaffected.
        gl.glMaterialfv(gl.GL_FRONT_AND_BACK, gl.GL_EMISSION, vec(0, 0, 0, 1))
        gl.glMaterialfv(gl.GL_FRONT_AND_BACK, gl.GL_AMBIENT, vec(0.2, 0.2, 0.2, 1))
        gl.glMaterialfv(gl.GL_FRONT_AND_BACK, gl.GL_DIFFUSE, vec(0.8, 0.8, 0.8, 1))
        gl.glDisable(gl.GL_LIGHTING)


class LabelRenderer:
    """Renders (H, W) class maps for one simulator instance. Create after the env exists."""

    def __init__(self, env):
        self.env = env
        w, h = env.camera_width, env.camera_height
        # Plain (not multisampled) buffers: exact ids at edges. The env's own are 4x multisampled, and
        # Mesa rounds a request for 1 sample up, which blends ids at every edge.
        self.fbo_a, self.fbo_b = _plain_fbo(w, h), _plain_fbo(w, h)
        self.buf = np.zeros((h, w, 3), np.uint8)
        self.textures: dict[str, object] = {}

    def _texture(self, kind: str):
        if kind not in self.textures:
            import pyglet
            from duckietown_world import get_texture_file

            path = get_texture_file(f"tiles-processed/{self.env.style}/{kind}/texture")[0]
            cls = tile_classes(path) if kind in DRIVABLE else None
            if cls is None:
                cls = np.zeros((8, 8), np.uint8)
            rgb = np.zeros(cls.shape + (3,), np.uint8)
            rgb[..., 1] = cls * _STEP
            hgt, wid = cls.shape
            # Negative pitch = rows given top first, the same orientation the simulator uses for its
            # cv2-loaded segment textures, so texture coordinates line up with the photo.
            img = pyglet.image.ImageData(wid, hgt, "RGB", rgb.tobytes(), pitch=-wid * 3)
            self.textures[kind] = _ClassTexture(img.get_texture())
        return self.textures[kind]

    def render(self) -> np.ndarray:
        env = self.env
        tiles = [t for t in env.grid if t is not None]
        saved = [(t, t["texture"], t["color"]) for t in tiles]
        meshes = [(o, o.mesh) for o in env.objects]
        try:
            for t in tiles:
                t["texture"], t["color"] = self._texture(t["kind"]), [1.0, 1.0, 1.0, 1.0]
            for o in env.objects:
                o.mesh = _FlatMesh(o.mesh, class_of_kind(o.kind))
            img = env._render_img(env.camera_width, env.camera_height, self.fbo_a, self.fbo_b,
                                  self.buf, top_down=False, segment=True)
        finally:
            for t, tex, col in saved:
                t["texture"], t["color"] = tex, col
            for o, m in meshes:
                o.mesh = m
        return decode(img)


def _plain_fbo(width: int, height: int):
    """Framebuffer with an RGBA8 colour texture and a depth renderbuffer, one sample per pixel."""
    from pyglet import gl

    fbo, tex, depth = gl.GLuint(0), gl.GLuint(0), gl.GLuint(0)
    gl.glGenFramebuffers(1, ctypes.byref(fbo))
    gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, fbo)
    gl.glGenTextures(1, ctypes.byref(tex))
    gl.glBindTexture(gl.GL_TEXTURE_2D, tex)
    gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGBA8, width, height, 0, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE,
                    None)
    gl.glFramebufferTexture2D(gl.GL_FRAMEBUFFER, gl.GL_COLOR_ATTACHMENT0, gl.GL_TEXTURE_2D, tex, 0)
    gl.glGenRenderbuffers(1, ctypes.byref(depth))
    gl.glBindRenderbuffer(gl.GL_RENDERBUFFER, depth)
    gl.glRenderbufferStorage(gl.GL_RENDERBUFFER, gl.GL_DEPTH_COMPONENT, width, height)
    gl.glFramebufferRenderbuffer(gl.GL_FRAMEBUFFER, gl.GL_DEPTH_ATTACHMENT, gl.GL_RENDERBUFFER, depth)
    status = gl.glCheckFramebufferStatus(gl.GL_FRAMEBUFFER)
    gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, 0)
    if status != gl.GL_FRAMEBUFFER_COMPLETE:
        raise RuntimeError(f"label framebuffer incomplete (status {status:#x})")
    return fbo


def decode(img: np.ndarray) -> np.ndarray:
    """(H, W, 3) id render -> (H, W) uint8 classes. Magenta sky/ground (red 255) -> background."""
    cls = np.rint(img[..., 1].astype(np.float32) / _STEP).astype(np.uint8)
    cls[img[..., 0] > 127] = 0
    return np.minimum(cls, len(CLASSES) - 1)
