# vitjax_heldout: the held-out lane-following map. No training frame comes from it (train.make_dataset's
# default --maps are vitjax_loop and vitjax_obstacles). An L-shaped loop: the top-right quadrant is cut out,
# so the road has five left curves, one right curve (3, 3) at the inner corner of the L, and a one-tile
# straight between that right curve and the next left one. Driving the right lane counter-clockwise (seen
# from above, j down) is the OUTER loop, clockwise the INNER loop. No objects. Tile (i, j) = column i, row j.
# Tile spec as in vitjax_loop.yaml: KIND/D, D the heading of a robot driving the tile counter-clockwise.
# 8 wide x 7 high (width == height + 1) so the obstacles variant can place objects in tile units.
tiles:
- [floor, floor       , floor     , floor        , floor     , floor     , floor       , floor]
- [floor, curve_left/W, straight/W, curve_left/N , floor     , floor     , floor       , floor]
- [floor, straight/S  , floor     , straight/N   , floor     , floor     , floor       , floor]
- [floor, straight/S  , floor     , curve_right/W, straight/W, straight/W, curve_left/N, floor]
- [floor, straight/S  , floor     , floor        , floor     , floor     , straight/N  , floor]
- [floor, curve_left/S, straight/E, straight/E   , straight/E, straight/E, curve_left/E, floor]
- [floor, floor       , floor     , floor        , floor     , floor     , floor       , floor]
tile_size: 0.585
