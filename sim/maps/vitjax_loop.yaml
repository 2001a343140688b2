# vitjax_loop: the paper-like lane-following scene. One closed two-lane road with a dent at the top
# (straights, left and right curves, two hairpins). Driving the right lane counter-clockwise (as seen
# from above, j down) is the OUTER loop; driving it clockwise is the INNER loop (the lane nearer the
# centre). No objects. Tile (i, j) = column i, row j; tile size 0.585 m.
# Tile spec: KIND/D with D the heading (N/E/S/W) in which a robot drives through it counter-clockwise;
# curve_left/D = enter heading D and turn left, curve_right/D = enter heading D and turn right.
tiles:
- [floor, floor       , floor       , floor     , floor        , floor       , floor]
- [floor, curve_left/W, curve_left/N, floor     , curve_left/W , curve_left/N, floor]
- [floor, straight/S  , curve_right/W, straight/W, curve_right/S, straight/N , floor]
- [floor, straight/S  , floor       , floor     , floor        , straight/N  , floor]
- [floor, straight/S  , floor       , floor     , floor        , straight/N  , floor]
- [floor, curve_left/S, straight/E  , straight/E, straight/E   , curve_left/E, floor]
- [floor, floor       , floor       , floor     , floor        , floor       , floor]
tile_size: 0.585
