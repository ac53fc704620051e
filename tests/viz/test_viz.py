import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from occvla.constants import CAMERA_NAMES, OCC_CLASS_NAMES, OCC_FREE_CLASS, OCC_GRID_SHAPE  # noqa: E402
from occvla.viz.bev import bev_classes, bev_rgb, box_corners_N42, draw_bev  # noqa: E402
from occvla.viz.palette import OCC_CLASS_COLORS  # noqa: E402
from occvla.viz.views import tile_views  # noqa: E402

CAR = OCC_CLASS_NAMES.index("car")
ROAD = OCC_CLASS_NAMES.index("driveable_surface")


def test_tile_views_puts_front_cameras_on_top_in_nuscenes_order():
    images = [np.full((10, 16, 3), 20 * (i + 1), np.uint8) for i in range(len(CAMERA_NAMES))]
    tiled = tile_views(images, label=False)
    assert tiled.shape == (20, 48, 3)
    value = {name: 20 * (i + 1) for i, name in enumerate(CAMERA_NAMES)}
    layout = [["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"], ["CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]]
    for r, row in enumerate(layout):
        for c, cam in enumerate(row):
            assert (tiled[r * 10 : (r + 1) * 10, c * 16 : (c + 1) * 16] == value[cam]).all()
    with pytest.raises(ValueError, match="one image per camera"):
        tile_views(images[:5])


def test_bev_shows_the_top_non_free_class_and_dims_unobserved_columns():
    occ = np.full(OCC_GRID_SHAPE, OCC_FREE_CLASS, np.uint8)
    occ[10, 20, 0] = ROAD
    occ[10, 20, 3] = CAR
    occ[11, 20, 0] = ROAD
    classes = bev_classes(occ)
    assert classes[10, 20] == CAR and classes[11, 20] == ROAD and classes[0, 0] == OCC_FREE_CLASS
    mask = np.zeros(OCC_GRID_SHAPE, bool)
    mask[10, 20, :] = True
    rgb = bev_rgb(occ, mask)
    assert (rgb[10, 20] == OCC_CLASS_COLORS[CAR]).all()
    assert (rgb[11, 20] < OCC_CLASS_COLORS[ROAD]).any()  # outside the mask: dimmed


def test_draw_bev_places_x_forward_up_and_y_left_on_the_left():
    occ = np.full(OCC_GRID_SHAPE, OCC_FREE_CLASS, np.uint8)
    fig, ax = plt.subplots()
    draw_bev(ax, occ, history_T2=np.zeros((4, 2)), future_T2=np.array([[float(i), 2.0 * i] for i in range(1, 7)]))
    assert ax.get_xlim() == (40.0, -40.0) and ax.get_ylim() == (-40.0, 40.0)
    future = ax.lines[1].get_xydata()  # plotted as (y, x)
    assert tuple(future[-1]) == (12.0, 6.0)
    plt.close(fig)


def test_box_corners_follow_the_yaw():
    corners = box_corners_N42(np.array([[10.0, 5.0]]), np.array([np.pi / 2]), np.array([[4.0, 2.0]]))[0]
    # Heading +y: the front-left corner is ahead (+y) and to the left (-x) of the centre.
    np.testing.assert_allclose(corners[0], [10.0 - 1.0, 5.0 + 2.0], atol=1e-12)
    np.testing.assert_allclose(corners.mean(axis=0), [10.0, 5.0], atol=1e-12)
