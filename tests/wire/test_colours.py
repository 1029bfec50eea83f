import numpy as np

from swarm.wire.colours import SET_COLOURS, UNLABELLED, set_colour, set_rgb


def test_hex_and_rgb_agree_and_wrap():
    labels = np.array([0, 1, 9, 10, -1])
    rgb = set_rgb(labels)
    assert rgb.dtype == np.uint8 and rgb.shape == (5, 3)
    for label, row in zip(labels, rgb, strict=True):
        hex_colour = set_colour(int(label))
        assert tuple(row) == tuple(int(hex_colour[i : i + 2], 16) for i in (1, 3, 5))
    assert set_colour(10) == SET_COLOURS[0]
    assert set_colour(-1) == UNLABELLED


def test_the_palette_is_matplotlibs_tab10():
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    tab10 = colormaps["tab10"]
    assert [to_hex(tab10(k)) for k in range(10)] == list(SET_COLOURS)
