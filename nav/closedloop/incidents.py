"""Incident reports: for every infraction, the WINDOW_S seconds before it as one PNG strip, and a cause.

    recorder = Recorder(frame_rate=30.0, sim=sim)   # handed to harness.drive (nav.evaluate --incidents DIR)
    ...                                             # the episode calls command(), frame(), charged()
    write(DIR, incidents, top_down, track)          # DIR/incidents.json + DIR/NNN_<direction>_<reason>.png

Each moment of the window keeps the camera frame, the policy's class map (when it has one: the ViT and CNN
drivers), the simulator's true labels on the same patch grid, the left / right energies, the command (v, omega)
and how many frames it was held, and the pose. The strip shows SHOWN moments (frame with the class map over it,
truth below), the energies and omega over the window, and a top-down close-up of the path.

The cause is one of CAUSES, decided in this order from the last JUDGED_S seconds of the window:
- harness: the robot had been placed (start, or a recovery) less than PLACED_S s before: the harness set it up;
- perception: the thing it hit or crossed (obstacle classes for a collision, contact or stuck; the lines for a
  line excursion or leaving the road) was in the true labels but less than half of those patches were in the
  class map (recall < MIN_RECALL); the detail says what the class map called them instead;
- dynamics/latency: seen, but each command was held HELD_FRAMES frames or more (the policy is slow);
- control: seen and steered every frame or two, yet not away in time; the detail says whether the steering
  cancelled (the left and right energies within 15 % of each other while an obstacle was seen) or was late.
A driver without a class map (privileged, HSV, dt-core) is never judged on perception.
"""
from __future__ import annotations

import collections
import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np

from nav.closedloop import trajectory_plot
from nav.closedloop.label_driver import grid_classes
from vitjax.classes import CLASS_ID, CLASS_NAMES, voc_colormap

WINDOW_S = 2.0
JUDGED_S = 1.0
PLACED_S = 1.0
MIN_RECALL = 0.5
HELD_FRAMES = 3
SHOWN = 6
CAUSES = ("perception", "control", "dynamics/latency", "harness")
OBSTACLES = tuple(CLASS_ID[n] for n in ("duckiebot", "sign", "duck"))
LINES = (CLASS_ID["yellow-lane"], CLASS_ID["white-lane"])
CELL = (160, 120)  # (w, h) of one shown frame
FORMAT = "vitjax.incidents"


@dataclasses.dataclass
class Moment:
    t: float
    frame: np.ndarray | None  # (CELL h, CELL w, 3) uint8 RGB
    class_map: np.ndarray | None  # (gh, gw) int: the policy's
    truth: np.ndarray | None  # (gh, gw) int32: the simulator's labels at the same grid's cell centres
    energies: tuple  # (left, right) or (None, None)
    command: tuple  # (v, omega)
    hold: int
    pose: tuple  # (x, z, angle)


class Recorder:
    """The ring of the last WINDOW_S s of moments of one episode, and the incidents captured from it."""

    def __init__(self, frame_rate: float, sim=None):
        self.ring = collections.deque(maxlen=max(1, int(round(WINDOW_S * frame_rate))))
        self.sim, self._kept, self.placed_t = sim, [], 0.0
        self._out, self._command, self._hold = {}, (0.0, 0.0), 1

    def command(self, out: dict, command, hold: int) -> None:
        """The policy's answer (its out dict), the command applied and its hold."""
        self._out, self._command, self._hold = out or {}, tuple(map(float, command)), int(hold)

    def placed(self, t: float) -> None:
        self.placed_t = t

    def frame(self, t: float, frame, info: dict) -> None:
        class_map = self._out.get("class_map")
        class_map = None if class_map is None else np.asarray(class_map)
        truth = None
        if class_map is not None and self.sim is not None:  # the true labels on the class map's grid
            truth = grid_classes(self.sim.labels(), class_map.shape)  # at the patch centres, as trained
        small = None if frame is None else cv2.resize(np.asarray(frame), CELL, interpolation=cv2.INTER_AREA)
        energies = tuple(float(self._out[k]) if k in self._out else None for k in ("left_energy", "right_energy"))
        self.ring.append(Moment(t, small, class_map, truth, energies, self._command, self._hold,
                                (*info["pos"], info["angle"])))

    def charged(self, event: dict, direction: str) -> None:
        """An infraction was charged: keep the window before it, with its cause. `event` is the harness's own
        dict: a line excursion that ends in a major is marked cancelled there later, and is then no incident."""
        moments = list(self.ring)
        cause, detail = classify(event, moments, self.placed_t)
        self._kept.append({"event": event, "direction": direction, "cause": cause, "detail": detail,
                           "moments": moments})

    @property
    def incidents(self) -> list[dict]:
        """The incidents of the infractions still charged (not cancelled)."""
        return [i for i in self._kept if not i["event"].get("cancelled")]


def _relevant(reason: str) -> tuple:
    return OBSTACLES if reason in ("collision", "contact", "stuck") else LINES


def classify(event: dict, moments: list[Moment], placed_t: float) -> tuple[str, str]:
    """(cause, detail) of one incident (module docstring)."""
    if event["t"] - placed_t < PLACED_S:
        return "harness", f"placed {event['t'] - placed_t:.2f} s before"
    judged = [m for m in moments if m.t > event["t"] - JUDGED_S]
    relevant = _relevant(event["reason"])
    seen = [m for m in judged if m.class_map is not None and m.truth is not None]
    truth_n = sum(int(np.isin(m.truth, relevant).sum()) for m in seen)
    if seen and truth_n:
        hits = sum(int((np.isin(m.truth, relevant) & np.isin(m.class_map, relevant)).sum()) for m in seen)
        if hits / truth_n < MIN_RECALL:
            called = np.concatenate([m.class_map[np.isin(m.truth, relevant)] for m in seen])
            instead = CLASS_NAMES[int(np.bincount(called, minlength=len(CLASS_NAMES)).argmax())]
            return "perception", f"recall {hits / truth_n:.2f} of {truth_n} true patches; mostly called {instead}"
    holds = [m.hold for m in judged] or [1]
    if float(np.median(holds)) >= HELD_FRAMES:
        return "dynamics/latency", f"commands held {float(np.median(holds)):.0f} frames"
    balanced = [m for m in judged if None not in m.energies and sum(m.energies) > 0
                and abs(m.energies[0] - m.energies[1]) <= 0.15 * sum(m.energies)]
    if relevant == OBSTACLES and judged and len(balanced) >= len(judged) / 2:
        return "control", f"steering cancelled: left and right energies within 15 % in {len(balanced)} frames"
    omegas = [abs(m.command[1]) for m in judged] or [0.0]
    if not seen:  # no class map: what it saw is not known
        return "control", f"no class map to judge perception by; max |omega| {max(omegas):.2f}"
    return "control", f"seen, steered too late or too little (max |omega| {max(omegas):.2f})"


def _overlay(m: Moment) -> np.ndarray:
    """The frame (or black) with the class map's colours at half opacity over it (background left clear); RGB
    (CELL h, CELL w, 3)."""
    base = m.frame if m.frame is not None else np.zeros((CELL[1], CELL[0], 3), np.uint8)
    if m.class_map is None:
        return base.copy()
    ids = cv2.resize(m.class_map.astype(np.uint8), CELL, interpolation=cv2.INTER_NEAREST)
    mixed = cv2.addWeighted(base, 0.5, voc_colormap()[ids], 0.5, 0.0)
    return np.where((ids > 0)[..., None], mixed, base)  # background patches stay as the camera saw them


def _truth(m: Moment) -> np.ndarray:
    if m.truth is None:
        return np.zeros((CELL[1], CELL[0], 3), np.uint8)
    return cv2.resize(voc_colormap()[m.truth.astype(np.int64)], CELL, interpolation=cv2.INTER_NEAREST)


def _label(img: np.ndarray, lines) -> np.ndarray:
    for k, line in enumerate(lines):
        cv2.putText(img, line, (4, 12 + 12 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _columns(moments: list[Moment], t_event: float) -> np.ndarray:
    """SHOWN moments, evenly spread over the window: frame + class map above, true labels below."""
    picks = [moments[int(round(k))] for k in np.linspace(0, len(moments) - 1, min(SHOWN, len(moments)))]
    cols = []
    for m in picks:
        left, right = ("-" if e is None else f"{e:.2f}" for e in m.energies)
        top = _label(_overlay(m), [f"t{m.t - t_event:+.2f}s hold {m.hold}",
                                   f"v {m.command[0]:.2f} w {m.command[1]:+.2f}", f"L {left} R {right}"])
        cols.append(np.vstack([top, _label(_truth(m), ["truth"])]))
    while len(cols) < SHOWN:
        cols.append(np.zeros_like(cols[0]))
    return np.hstack(cols)


def _signals(moments: list[Moment], width: int, t_event: float, height: int = 120) -> np.ndarray:
    """omega (white) and the left (blue) / right (orange) energies over the window, the event at the right edge."""
    img = np.full((height, width, 3), 30, np.uint8)
    ts = np.array([m.t - t_event for m in moments])
    x = ((ts + WINDOW_S) / WINDOW_S * (width - 1)).astype(np.int32)
    series = [([m.command[1] for m in moments], (255, 255, 255), 8.0)]
    for k, colour in ((0, trajectory_plot.COLOURS["outer"]), (1, trajectory_plot.COLOURS["inner"])):
        values = [m.energies[k] for m in moments]
        if None not in values:
            series.append((values, colour, max(1e-6, max(abs(v) for v in values))))
    for values, colour, scale in series:
        y = (height / 2 - np.clip(np.array(values, float) / scale, -1, 1) * (height / 2 - 4)).astype(np.int32)
        cv2.polylines(img, [np.stack([x, y], 1).reshape(-1, 1, 2)], False, colour, 1, cv2.LINE_AA)
    return _label(img, ["omega (white, +-8), left / right energy (blue / orange)"])


def _fit(img: np.ndarray, side: int) -> np.ndarray:
    """img cropped or padded (black) to (side, side, 3)."""
    out = np.zeros((side, side, 3), np.uint8)
    h, w = min(side, img.shape[0]), min(side, img.shape[1])
    out[:h, :w] = img[:h, :w]
    return out


def strip(incident: dict, top_down, grid, tile_size: float, track) -> np.ndarray:
    """The incident's PNG strip, RGB."""
    moments, event = incident["moments"], incident["event"]
    body = _columns(moments, event["t"])
    body = np.vstack([body, _signals(moments, body.shape[1], event["t"])])
    side = body.shape[0]
    if top_down is not None:
        path = np.array([m.pose[:2] for m in moments])
        zoom = trajectory_plot.close_up(top_down, grid, tile_size, (event["x"], event["z"]), 0.5, track=track,
                                        lines={"path": (path, (255, 255, 255))},
                                        poses=[(*moments[-1].pose, trajectory_plot.FOOTPRINT)], out_px=side)
        zoom = _fit(zoom, side)  # near the map's edge the close-up is cut short on one side
    else:
        zoom = np.zeros((side, side, 3), np.uint8)
    title = f"{event['kind']} {event['reason']} at t {event['t']:.2f} s ({incident['direction']}): " \
            f"{incident['cause']}: {incident['detail']}"
    band = _label(np.full((18, body.shape[1] + side, 3), 0, np.uint8), [title])
    return np.vstack([band, np.hstack([body, zoom])])


def summary(incident: dict, png: str | None) -> dict:
    """The JSON of one incident (no arrays)."""
    return {"event": dict(incident["event"]), "direction": incident["direction"], "cause": incident["cause"],
            "detail": incident["detail"], "png": png}


def cause_counts(incidents: list[dict]) -> dict:
    return {cause: sum(i["cause"] == cause for i in incidents) for cause in CAUSES}


def owner(path: Path) -> str | None:
    """The overwrite rule's owner of an --incidents directory: empty, or an earlier report (incidents.json of
    this format and the PNGs it names, nothing else)."""
    if not path.is_dir():
        return "is a file, not an incidents directory"
    names = {p.name for p in path.iterdir()}
    if not names:
        return None
    try:
        doc = json.loads((path / "incidents.json").read_text())
        ours = {"incidents.json"} | {i["png"] for i in doc["incidents"] if i.get("png")}
        if doc.get("format") != FORMAT:
            raise ValueError
    except (OSError, ValueError, KeyError, TypeError):
        return "is not an incidents directory (no incidents.json of one)"
    stray = sorted(names - ours)
    return f"holds files an incidents directory does not have ({', '.join(stray[:3])})" if stray else None


def write(folder: Path, incidents: list[dict], top_down, grid, tile_size: float, track, record: dict) -> None:
    """Into an existing, empty `folder`: one PNG per incident and incidents.json ({format, the run record,
    cause counts, incidents})."""
    rows = []
    for k, incident in enumerate(incidents):
        name = f"{k:03d}_{incident['direction']}_{incident['event']['kind']}_{incident['event']['reason']}.png"
        image = strip(incident, top_down, grid, tile_size, track)
        if not cv2.imwrite(str(folder / name), np.ascontiguousarray(image[..., ::-1])):
            raise OSError(f"cannot write {folder / name}")
        rows.append(summary(incident, name))
    doc = {"format": FORMAT, **record, "causes": cause_counts(incidents), "incidents": rows}
    (folder / "incidents.json").write_text(json.dumps(doc, indent=1) + "\n")
