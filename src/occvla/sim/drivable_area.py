"""A layout's drivable area as one polygon: the main road between its outer edges (shoulders
included), with the crossing road where the layout has an intersection, in the layout's frame.

The intersection's kerbs are rounded (a closing: grow, then shrink), as real corners are: the turn
arcs (7-9 m radius) sweep a car's corners over the two strips' sharp inner corner. The simulator's
truth (`occvla.drive.logged_scene`) and the map expansion it writes (`occvla.sim.hd_map`) both read
this one definition, so a scorer on the written map and one on the truth see the same road.
"""

from __future__ import annotations

from shapely import Polygon, box, unary_union

from occvla.sim.world import CROSS_ROAD_HALF_LENGTH_M, Layout

KERB_RADIUS_M = 5.0


def drivable_area(lay: Layout) -> Polygon:
    road = [box(lay.x_min, lay.road_right_y, lay.x_max, lay.road_left_y)]
    if lay.intersection_x is not None:
        half = lay.cross_half_width
        road.append(box(lay.intersection_x - half, -CROSS_ROAD_HALF_LENGTH_M, lay.intersection_x + half,
                        CROSS_ROAD_HALF_LENGTH_M))
    area = unary_union(road).buffer(KERB_RADIUS_M).buffer(-KERB_RADIUS_M)
    assert isinstance(area, Polygon) and not area.interiors, "a layout's roads are one piece without holes"
    return area
