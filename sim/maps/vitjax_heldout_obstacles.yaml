# vitjax_heldout_obstacles: the held-out obstacle map, vitjax_heldout's L-shaped loop with its own objects
# (other kinds at other places than vitjax_obstacles). No training frame comes from it.
# Lane centres (tile units; outer = counter-clockwise seen from above with rows going down): bottom row z 5.7
# outer (heading E) / 5.3 inner; left column x 1.3 outer (S) / 1.7 inner; middle row (cols 4-5) z 3.3 outer
# (W) / 3.7 inner; right column (rows 3-4) x 6.7 outer (N) / 6.3 inner; top row (col 2) z 1.3 outer (W) / 1.7
# inner; column 3 (row 2) x 3.7 outer (N) / 3.3 inner. `rotate` in degrees: 0 = heading E, 90 = N, 180 = W,
# -90 = S. All objects are static (fixed, collidable). Grid 8 x 7: gym-duckietown places `pos: [x, z]` at
# (x, z) * tile_size only when width == height + 1.
tiles:
- [floor, floor       , floor     , floor        , floor     , floor     , floor       , floor]
- [floor, curve_left/W, straight/W, curve_left/N , floor     , floor     , floor       , floor]
- [floor, straight/S  , floor     , straight/N   , floor     , floor     , floor       , floor]
- [floor, straight/S  , floor     , curve_right/W, straight/W, straight/W, curve_left/N, floor]
- [floor, straight/S  , floor     , floor        , floor     , floor     , straight/N  , floor]
- [floor, curve_left/S, straight/E, straight/E   , straight/E, straight/E, curve_left/E, floor]
- [floor, floor       , floor     , floor        , floor     , floor     , floor       , floor]
objects:
  duckie_road_bottom:   {kind: duckie, pos: [4.5, 5.72], rotate: 90, height: 0.08, static: true}
  duckiebot_road_left:  {kind: duckiebot, pos: [1.72, 3.4], rotate: 90, height: 0.12, static: true}
  duckie_road_middle:   {kind: duckie, pos: [5.3, 3.68], rotate: 0, height: 0.08, static: true}
  duckiebot_road_top:   {kind: duckiebot, pos: [2.5, 1.28], rotate: 180, height: 0.12, static: true}
  sign_left_out:        {kind: sign_stop, pos: [0.85, 2.5], rotate: 0, height: 0.18, static: true}
  sign_inside_l:        {kind: sign_yield, pos: [2.5, 2.5], rotate: 90, height: 0.18, static: true}
  sign_middle_out:      {kind: sign_pedestrian, pos: [4.6, 2.85], rotate: -90, height: 0.18, static: true}
  sign_bottom_out:      {kind: sign_left_T_intersect, pos: [3.0, 6.15], rotate: 90, height: 0.18, static: true}
  duckie_side_inside:   {kind: duckie, pos: [4.2, 4.5], rotate: 30, height: 0.08, static: true}
  duckiebot_side_right: {kind: duckiebot, pos: [7.2, 4.0], rotate: 90, height: 0.12, static: true}
  duckie_side_top:      {kind: duckie, pos: [1.8, 0.8], rotate: -45, height: 0.08, static: true}
tile_size: 0.585
