# vitjax_obstacles: obstacle-avoidance scene. A rectangular two-lane loop (tiles cols 1..6, rows 1..5)
# with duckies and duckiebots ON the road (outer and inner lanes) and signs and duckies BESIDE it.
# Grid is 8 wide x 7 high: gym-duckietown maps an object's `pos: [x, z]` (tile units: x = column,
# z = row, fractions allowed) to world (x * 0.585, z * 0.585) only when width == height + 1, so keep it.
# Lane centres (tile units; outer = counter-clockwise seen from above with rows going down):
# top row z 1.3 outer (heading W) / 1.7 inner (E); bottom row z 5.7 outer (E) / 5.3 inner (W);
# left column x 1.3 outer (S) / 1.7 inner (N); right column x 6.7 outer (N) / 6.3 inner (S).
# All objects are static (fixed, collidable). `rotate` is in degrees.
tiles:
- [floor, floor       , floor     , floor     , floor     , floor     , floor       , floor]
- [floor, curve_left/W, straight/W, straight/W, straight/W, straight/W, curve_left/N, floor]
- [floor, straight/S  , floor     , floor     , floor     , floor     , straight/N  , floor]
- [floor, straight/S  , floor     , floor     , floor     , floor     , straight/N  , floor]
- [floor, straight/S  , floor     , floor     , floor     , floor     , straight/N  , floor]
- [floor, curve_left/S, straight/E, straight/E, straight/E, straight/E, curve_left/E, floor]
- [floor, floor       , floor     , floor     , floor     , floor     , floor       , floor]
objects:
  duckie_road_top:     {kind: duckie, pos: [3.5, 1.25], rotate: 0, height: 0.08, static: true}
  duckie_road_bottom:  {kind: duckie, pos: [2.6, 5.3], rotate: 180, height: 0.08, static: true}
  duckiebot_road_left: {kind: duckiebot, pos: [1.25, 3.0], rotate: -90, height: 0.12, static: true}
  duckiebot_road_right: {kind: duckiebot, pos: [6.3, 3.6], rotate: -90, height: 0.12, static: true}
  sign_top_out:        {kind: sign_stop, pos: [2.5, 0.9], rotate: 90, height: 0.18, static: true}
  sign_top_in:         {kind: sign_yield, pos: [4.8, 2.1], rotate: -90, height: 0.18, static: true}
  sign_left_in:        {kind: sign_pedestrian, pos: [2.1, 4.2], rotate: 0, height: 0.18, static: true}
  sign_right_out:      {kind: sign_left_T_intersect, pos: [7.1, 2.2], rotate: 180, height: 0.18, static: true}
  sign_bottom_out:     {kind: sign_T_intersect, pos: [4.0, 6.1], rotate: -90, height: 0.18, static: true}
  duckie_side_top:     {kind: duckie, pos: [5.0, 0.85], rotate: 45, height: 0.08, static: true}
  duckie_side_in:      {kind: duckie, pos: [3.5, 3.5], rotate: 0, height: 0.08, static: true}
  duckiebot_side:      {kind: duckiebot, pos: [0.8, 4.5], rotate: 0, height: 0.12, static: true}
tile_size: 0.585
