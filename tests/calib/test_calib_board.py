import numpy as np
import pytest

from calib import Board, board_image, parse_board


def test_chessboard_spec_round_trip_and_points():
    b = parse_board("chessboard:9x6:25")
    assert b.pattern_size == (9, 6) and b.squares == (10, 7)
    assert parse_board(b.spec) == b
    obj = b.object_points()
    assert obj.shape == (54, 3)
    assert obj[9].tolist() == [0.0, 25.0, 0.0]  # row-major: second row starts at y = 25 mm


def test_charuco_spec_accepts_short_dictionary_and_legacy():
    b = parse_board("charuco:5x7:40:20:6x6_250:legacy")
    assert b.dictionary == "DICT_6X6_250" and b.legacy
    assert b.pattern_size == (4, 6) and b.object_points().shape == (24, 3)
    assert b.cv_board().getLegacyPattern()


@pytest.mark.parametrize(
    "spec, words",
    [
        ("chessboard:9x6", "expected"),
        ("chessboard:9by6:25", "COLSxROWS"),
        ("chessboard:1x6:25", "at least"),
        ("chessboard:9x6:-2", "positive"),
        ("charuco:5x7:40:45:DICT_6X6_250", "smaller than"),
        ("charuco:5x7:40:20:DICT_NOPE", "dictionary"),
        ("charuco:20x20:40:20:DICT_4X4_50", "needs 200 markers"),
        ("charuco:5x7:40:20:DICT_6X6_250:old", "legacy"),
        ("circles:4x11:20", "kind"),
    ],
)
def test_contradicting_specs_raise_naming_the_board(spec, words):
    with pytest.raises(ValueError, match="board") as exc:
        parse_board(spec)
    assert words in str(exc.value)


def test_board_dataclass_rejects_marker_on_chessboard():
    with pytest.raises(ValueError, match="chessboard has no marker"):
        Board("chessboard", 9, 6, 25.0, marker_mm=10.0)


def test_board_image_is_true_scale_with_black_first_square():
    img = board_image(parse_board("chessboard:3x2:10"), px_per_mm=2, margin_mm=5)
    assert img.shape == (2 * (30 + 10), 2 * (40 + 10))
    assert img[10, 10] == 0 and img[10, 30] == 255 and img[0, 0] == 255
    assert np.unique(img).tolist() == [0, 255]
