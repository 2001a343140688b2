"""The controller against plain numpy versions of the deployed agent (at 480x480 display pixels) and of
the paper's equation, on hand-made class maps."""

import jax
import numpy as np
import pytest

from vitjax import controller
from vitjax.classes import CLASS_ID

Y, W, BOT, DUCK, SIGN, HAND = (CLASS_ID[n] for n in ("yellow-lane", "white-lane", "duckiebot", "duck", "sign", "hand"))


def numpy_deployed(class_map, task, v=0.22, omega_max=6.0):
    """The deployed agent as the authors ran it: upsample the patch map to 480x480 by repetition, then
    per-pixel weights in the bottom 3/8, -0.01 left / +0.01 right."""
    rep = 480 // class_map.shape[0]
    disp = np.repeat(np.repeat(class_map, rep, 0), rep, 1)  # (480, 480)
    weights = {
        "lane": ({Y: 3.0}, {W: 1.5}),
        "obstacles": ({W: 1.5, BOT: 1.5, DUCK: 2.0, SIGN: 1.0},) * 2,
    }[task]
    steer = 0.0
    for r in range(int(480 * 5 / 8), 480):
        for half, sign, cols in ((0, -0.01, range(0, 240)), (1, 0.01, range(240, 480))):
            row = disp[r, cols.start : cols.stop]
            steer += sign * sum(np.sum(row == c) * w for c, w in weights[half].items())
    omega = np.sign(steer) * min(abs(steer), 300) / 300 * omega_max
    return steer, (0.0 if np.sum(disp == HAND) > 10_000 else v), omega


def maps(grid):
    g = grid
    empty = np.zeros((g, g), np.int32)
    right_white = empty.copy()
    right_white[g // 2 :, -g // 6 :] = W
    left_yellow = empty.copy()
    left_yellow[g // 2 :, : g // 8] = Y
    both = np.maximum(right_white, left_yellow)
    symmetric = empty.copy()
    symmetric[-g // 4 :, : g // 5] = W
    symmetric[-g // 4 :, -(g // 5) :] = W
    hand = both.copy()
    hand[: g // 2, g // 4 : 3 * g // 4] = HAND
    duck_right = empty.copy()
    duck_right[-g // 3 :, g // 2 + 1 : g // 2 + 4] = DUCK
    yellow_on_right = empty.copy()
    yellow_on_right[-g // 3 :, -3:] = Y
    return {"empty": empty, "right-white": right_white, "left-yellow": left_yellow, "both": both,
            "symmetric": symmetric, "hand": hand, "duck-right": duck_right, "yellow-on-right": yellow_on_right}


@pytest.mark.parametrize("grid", [30, 60, 48])
@pytest.mark.parametrize("task", ["lane", "obstacles"])
def test_proportional_matches_the_deployed_agent(grid, task):
    cfg = controller.ControllerConfig(task=task)
    run = jax.jit(controller.steer, static_argnums=2)
    for name, cmap in maps(grid).items():
        steer, v, omega = numpy_deployed(cmap, task)
        _, out = run(cmap, 0.0, cfg)
        assert float(out["steer"]) == pytest.approx(steer, abs=1e-3), name
        assert float(out["v"]) == pytest.approx(v), name
        assert float(out["omega"]) == pytest.approx(omega, abs=1e-5), name


def test_sign_convention():
    cfg = controller.ControllerConfig(task="lane")
    m = maps(30)
    assert float(controller.steer(m["right-white"], 0.0, cfg)[1]["omega"]) > 0  # line on the right: turn left
    assert float(controller.steer(m["left-yellow"], 0.0, cfg)[1]["omega"]) < 0
    assert float(controller.steer(m["symmetric"], 0.0, cfg)[1]["omega"]) > 0  # lane task: white counts on the right only
    assert float(controller.steer(m["yellow-on-right"], 0.0, cfg)[1]["omega"]) == 0.0  # yellow counts on the left only
    obst = controller.ControllerConfig(task="obstacles")
    assert float(controller.steer(m["duck-right"], 0.0, obst)[1]["omega"]) > 0
    assert float(controller.steer(m["symmetric"], 0.0, obst)[1]["omega"]) == 0.0
    assert float(controller.steer(m["hand"], 0.0, cfg)[1]["v"]) == 0.0


def test_integrating_form_is_the_paper_equation():
    cfg = controller.ControllerConfig(task="obstacles", form="integrating", gamma=0.02, omega_max=6.0)
    rng = np.random.default_rng(0)
    phi = 0.0
    ref_phi = 0.0
    for t in range(5):
        cmap = rng.choice([0, W, BOT, DUCK, SIGN, Y], size=(30, 30)).astype(np.int32)
        weights = np.array([0, 0, 1.5, 1.5, 1.0, 2.0, 0], np.float32)[cmap]  # yellow ignored
        weights[:18] = 0  # display rows >= 300: patch rows 19.. whole, row 18 (rows 288..303) a quarter
        weights[18] *= 0.25
        p = np.where(np.arange(30)[None, :] < 15, -1.0, 1.0)
        ref_phi = ref_phi - 0.02 * np.sum(p * weights)
        phi, out = controller.steer(cmap, phi, cfg)
        assert float(phi) == pytest.approx(ref_phi, rel=1e-5, abs=1e-5)
        assert float(out["omega"]) == pytest.approx(np.clip(-ref_phi, -6, 6), rel=1e-5, abs=1e-5)


def test_bad_config():
    with pytest.raises(ValueError, match="task must be one of"):
        controller.ControllerConfig(task="parking")
    with pytest.raises(ValueError, match="form must be"):
        controller.ControllerConfig(form="pid")
