"""dt-core's lane follower (Duckietown's own lane-following stack) as a baseline driver, numpy/OpenCV, no ROS.

    from nav.closedloop.dtcore import DtCorePolicy
    policy = DtCorePolicy()                 # dt-core's defaults: 160x120 detector input, v_bar 0.19
    v, omega, out = policy(frame)           # frame (H, W, 3) uint8 RGB; out: d, phi, belief, segments
    policy.reset()

    python -m nav.evaluate --baseline dt-core --scene lane --laps 5 --resolution 480 \
        --json results/closed_loop/lane_dtcore.json
    python -m nav.evaluate --baseline dt-core-agent --scene lane --laps 5 --max-seconds 300   # agent.yaml

--resolution is the height of the image the line detector works on (dt-core's img_size: 120 = its 160x120
default; 480 = the whole 640x480 camera frame, with dt-core's pixel thresholds unchanged).

The pipeline of dt-core's lane_following demo (github.com/duckietown/dt-core, branch daffy), one module per node:
line_detector.py (HSV colour ranges, Canny edges, HoughLinesP segments, normals) -> ground_projection.py
(pixel -> ground plane; the homography is built from the simulated camera instead of a checkerboard) ->
lane_filter.py (histogram filter over lateral offset d and heading phi) -> lane_controller.py (PI controller
on d and phi) -> (v, omega). policy.py wires them per frame the way the ROS nodes pass messages.
Written from dt-core's published constants and formulas; no dt-core code is copied or imported.
"""
from nav.closedloop.dtcore.policy import DtCorePolicy

__all__ = ["DtCorePolicy"]
