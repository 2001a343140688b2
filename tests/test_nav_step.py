"""vitjax.nav.step: one compiled call per frame, equal to the pieces run separately."""

import cv2
import jax
import numpy as np

from vitjax import controller, heads, nav, preprocess, segmenter, vit


def random_model(resolution=64, depth=1):
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=depth), heads.HeadConfig("mlp", 7))
    key = jax.random.key(0)
    params = {"backbone": vit.init(key, cfg.backbone), "head": heads.init(jax.random.fold_in(key, 1), cfg.head)}
    return segmenter.Segmenter(params, cfg, tuple(range(7)), resolution, {})


def test_step_equals_its_parts_and_compiles_once():
    model = random_model()
    pilot = nav.pilot(model, task="obstacles", resolution=64)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(20)]
    before = nav.compiled_cache_size()
    phi = nav.initial_state()
    for i, frame in enumerate(frames):
        phi, out = nav.step(pilot, frame, phi)
        if i in (0, 7):
            # The same frame through cv2 + the segmenter + the controller, separately.
            resized = cv2.resize(frame, (64, 64), interpolation=cv2.INTER_LINEAR)
            labels = np.asarray(model.predict(preprocess.normalize_uint8(resized)[None]))[0]
            np.testing.assert_array_equal(np.asarray(out["class_map"]), labels)
            _, ref = controller.steer(labels, 0.0, pilot.config.controller)
            assert float(out["omega"]) == float(ref["omega"]) and float(out["v"]) == float(ref["v"])
    assert nav.compiled_cache_size() == before + 1
    assert out["class_map"].shape == (8, 8) and out["left"].shape == (8, 8)
    assert set(out) >= {"class_map", "left", "right", "left_energy", "right_energy", "v", "omega"}


def test_loaded_model_runs_as_a_lane_pilot_at_its_resolution():
    model = random_model(resolution=32)
    phi, out = nav.step(model, np.zeros((48, 64, 3), np.uint8), nav.initial_state())
    assert out["class_map"].shape == (4, 4)
