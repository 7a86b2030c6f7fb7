"""Calibration boards: the spec a user types, the board's 3D corner points, OpenCV board objects.

A board spec is a short string (SPEC section 6)::

    chessboard:COLSxROWS:SQUARE_MM                 inner corners, counted as OpenCV does
    charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]   squares (as cv2.aruco.CharucoBoard)

Board coordinates are millimetres in the board plane (z = 0). For a chessboard the first inner
corner is the origin and x runs along the ``COLS`` direction; ChArUco corners are OpenCV's
``CharucoBoard.getChessboardCorners()`` (origin at the board's outer top-left corner).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from poseflex_classic.errors import InputError

__all__ = ["Board", "parse_board"]

_KINDS = ("chessboard", "charuco")


def _dictionary_names() -> list[str]:
    import cv2

    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))


@dataclass(frozen=True)
class Board:
    """A planar calibration target.

    Parameters
    ----------
    kind : {'chessboard', 'charuco'}
    cols, rows : int
        Chessboard: inner corners per row and per column (OpenCV's ``patternSize``).
        ChArUco: squares along x and along y (OpenCV's ``CharucoBoard`` size).
    square_mm : float
        Side of one square, mm.
    marker_mm : float, optional
        ChArUco only: side of one marker, mm, smaller than ``square_mm``.
    dictionary : str, optional
        ChArUco only: an OpenCV predefined dictionary name such as ``'DICT_6X6_250'``.
    legacy : bool
        ChArUco only: OpenCV's pre-4.6 layout (``setLegacyPattern``), which differs from the new
        one for an even number of rows.

    Examples
    --------
    >>> b = parse_board("chessboard:9x6:25")
    >>> b.n_corners, b.object_points()[1].tolist()
    (54, [25.0, 0.0, 0.0])
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str | None = None
    legacy: bool = False

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise InputError(f"board kind must be one of {', '.join(_KINDS)}, got {self.kind!r}")
        minimum = 2 if self.kind == "chessboard" else 3
        if int(self.cols) < minimum or int(self.rows) < minimum:
            what = "inner corners" if self.kind == "chessboard" else "squares"
            raise InputError(
                f"board size must be at least {minimum}x{minimum} {what}, "
                f"got {self.cols}x{self.rows}"
            )
        if not np.isfinite(self.square_mm) or self.square_mm <= 0:
            raise InputError(f"board square_mm must be positive, got {self.square_mm}")
        if self.kind == "chessboard":
            if self.marker_mm is not None or self.dictionary is not None or self.legacy:
                raise InputError(
                    "board: a chessboard has no marker size, dictionary or legacy flag"
                )
        else:
            if self.marker_mm is None or not np.isfinite(self.marker_mm) or self.marker_mm <= 0:
                raise InputError(f"board marker_mm must be positive, got {self.marker_mm}")
            if self.marker_mm >= self.square_mm:
                raise InputError(
                    f"board marker_mm ({self.marker_mm:g}) must be smaller than square_mm "
                    f"({self.square_mm:g})"
                )
            names = _dictionary_names()
            if self.dictionary not in names:
                raise InputError(
                    f"board dictionary must be an OpenCV DICT_* name, got {self.dictionary!r}"
                )
            n_markers = (int(self.cols) * int(self.rows)) // 2
            size = _dictionary_size(self.dictionary)
            if n_markers > size:
                raise InputError(
                    f"board {self.cols}x{self.rows} needs {n_markers} markers but "
                    f"{self.dictionary} has only {size}"
                )
        object.__setattr__(self, "cols", int(self.cols))
        object.__setattr__(self, "rows", int(self.rows))
        object.__setattr__(self, "square_mm", float(self.square_mm))
        if self.marker_mm is not None:
            object.__setattr__(self, "marker_mm", float(self.marker_mm))

    # ------------------------------------------------------------------ geometry
    @property
    def pattern_size(self) -> tuple[int, int]:
        """Inner corners ``(cols, rows)``."""
        if self.kind == "chessboard":
            return (self.cols, self.rows)
        return (self.cols - 1, self.rows - 1)

    @property
    def squares(self) -> tuple[int, int]:
        """Squares ``(cols, rows)`` of the printed board."""
        if self.kind == "chessboard":
            return (self.cols + 1, self.rows + 1)
        return (self.cols, self.rows)

    @property
    def n_corners(self) -> int:
        c, r = self.pattern_size
        return c * r

    @property
    def size_mm(self) -> tuple[float, float]:
        """Width and height of the squared area, mm."""
        c, r = self.squares
        return (c * self.square_mm, r * self.square_mm)

    def object_points(self) -> np.ndarray:
        """Corner positions on the board, ``(n_corners, 3)`` mm, in detector id order."""
        if self.kind == "charuco":
            return np.asarray(self.cv_board().getChessboardCorners(), dtype=float).reshape(-1, 3)
        c, r = self.pattern_size
        jj, ii = np.mgrid[0:r, 0:c]
        pts = np.zeros((r * c, 3))
        pts[:, 0] = ii.ravel() * self.square_mm
        pts[:, 1] = jj.ravel() * self.square_mm
        return pts

    def outline_mm(self) -> np.ndarray:
        """Outermost corners ``(4, 3)``: row 0 first and last, then the last row last and first."""
        c, r = self.pattern_size
        obj = self.object_points()
        return obj[[0, c - 1, r * c - 1, (r - 1) * c]]

    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard`` of a ChArUco board."""
        import cv2

        if self.kind != "charuco":
            raise InputError("cv_board() is only defined for a charuco board")
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, d)
        b.setLegacyPattern(bool(self.legacy))
        return b

    # ------------------------------------------------------------------ text forms
    @property
    def spec(self) -> str:
        """The board spec string that :func:`parse_board` reads back."""
        if self.kind == "chessboard":
            return f"chessboard:{self.cols}x{self.rows}:{self.square_mm:g}"
        s = f"charuco:{self.cols}x{self.rows}:{self.square_mm:g}:{self.marker_mm:g}"
        s += f":{self.dictionary}"
        return s + (":legacy" if self.legacy else "")

    def to_dict(self) -> dict:
        """A plain description (for board description files and calibration provenance)."""
        d = {
            "kind": self.kind,
            "spec": self.spec,
            "cols": self.cols,
            "rows": self.rows,
            "inner_corners": list(self.pattern_size),
            "squares": list(self.squares),
            "square_mm": self.square_mm,
        }
        if self.kind == "charuco":
            d.update(marker_mm=self.marker_mm, dictionary=self.dictionary, legacy=self.legacy)
        return d


def _dictionary_size(name: str) -> int:
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    return int(d.bytesList.shape[0])


_SIZE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def parse_board(spec: str) -> Board:
    """Read a board spec string.

    Parameters
    ----------
    spec : str
        ``chessboard:COLSxROWS:SQUARE_MM`` (inner corners) or
        ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]`` (squares); ``DICT`` may omit
        the ``DICT_`` prefix and is case-insensitive (``6x6_250``).

    Raises
    ------
    ValueError
        Naming ``board`` and what is wrong: an unknown kind, a malformed size, a square that is
        not positive, a marker not smaller than its square, a dictionary with too few markers.

    Examples
    --------
    >>> parse_board("charuco:5x7:40:20:6x6_250").spec
    'charuco:5x7:40:20:DICT_6X6_250'
    """
    if not isinstance(spec, str):
        raise InputError(f"board must be a spec string, got {type(spec).__name__}")
    parts = [p.strip() for p in spec.split(":")]
    kind = parts[0].lower()
    if kind not in _KINDS:
        raise InputError(
            f"board {spec!r}: kind must be 'chessboard' or 'charuco' "
            "(chessboard:COLSxROWS:SQUARE_MM or "
            "charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy])"
        )
    expected = (3,) if kind == "chessboard" else (5, 6)
    if len(parts) not in expected:
        form = (
            "chessboard:COLSxROWS:SQUARE_MM"
            if kind == "chessboard"
            else "charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]"
        )
        raise InputError(f"board {spec!r}: expected {form}")
    m = _SIZE.match(parts[1])
    if not m:
        raise InputError(f"board {spec!r}: size must be COLSxROWS, got {parts[1]!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    try:
        square = float(parts[2])
    except ValueError:
        raise InputError(f"board {spec!r}: SQUARE_MM must be a number, got {parts[2]!r}") from None
    try:
        if kind == "chessboard":
            return Board("chessboard", cols, rows, square)
        try:
            marker = float(parts[3])
        except ValueError:
            raise InputError(f"MARKER_MM must be a number, got {parts[3]!r}") from None
        name = parts[4].upper()
        if not name.startswith("DICT_"):
            name = "DICT_" + name
        legacy = False
        if len(parts) == 6:
            if parts[5].lower() != "legacy":
                raise InputError(f"the optional last field must be 'legacy', got {parts[5]!r}")
            legacy = True
        return Board("charuco", cols, rows, square, marker, name, legacy)
    except ValueError as exc:
        msg = str(exc)
        if msg.startswith("board "):
            msg = msg[len("board ") :]
        raise InputError(f"board {spec!r}: {msg}") from None
