"""Printable calibration boards at true scale: PNG, PDF and a board description file.

The PNG records its resolution (pHYs) and the PDF page is exactly the board plus its margins,
so printing at 100 % ("actual size") gives squares of ``square_mm``; the description file says
so and gives the numbers to check with a ruler.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._board import Board

__all__ = ["board_image", "write_board"]


def board_image(board: Board, *, px_per_mm: float = 10.0, margin_mm: float = 0.0) -> np.ndarray:
    """The board as an 8-bit gray image, ``px_per_mm`` pixels per millimetre.

    The squared area is ``board.size_mm`` wide and high; a chessboard's top-left square is black
    (OpenCV's convention), a ChArUco board is ``CharucoBoard.generateImage``.

    Examples
    --------
    >>> from calib import parse_board
    >>> board_image(parse_board("chessboard:3x2:10"), px_per_mm=1).shape
    (30, 40)
    """
    if px_per_mm <= 0:
        raise ValueError(f"px_per_mm must be positive, got {px_per_mm}")
    if margin_mm < 0:
        raise ValueError(f"margin_mm must be >= 0, got {margin_mm}")
    sq = board.square_mm * px_per_mm
    nx, ny = board.squares
    w, h = round(nx * sq), round(ny * sq)
    if board.kind == "chessboard":
        x = (np.arange(w) + 0.5) / sq
        y = (np.arange(h) + 0.5) / sq
        parity = (np.floor(x)[None, :] + np.floor(y)[:, None]) % 2
        img = np.where(parity == 0, 0, 255).astype(np.uint8)
    else:
        img = board.cv_board().generateImage((w, h), marginSize=0, borderBits=1)
    m = round(margin_mm * px_per_mm)
    if m:
        img = np.pad(img, m, constant_values=255)
    return img


def write_board(path, board: Board, *, dpi: int = 300, margin_mm: float = 10.0) -> list[Path]:
    """Write ``path.png``, ``path.pdf`` and ``path.yaml`` (the board description).

    Returns
    -------
    paths : list of Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import yaml

    from poseflex_classic._version import __version__

    if int(dpi) < 50:
        raise ValueError(f"dpi must be >= 50, got {dpi}")
    base = Path(path)
    if base.suffix.lower() in (".png", ".pdf", ".yaml"):
        base = base.with_suffix("")
    base.parent.mkdir(parents=True, exist_ok=True)
    px_per_mm = dpi / 25.4
    img = board_image(board, px_per_mm=px_per_mm, margin_mm=margin_mm)
    bw, bh = board.size_mm
    page_w, page_h = bw + 2 * margin_mm, bh + 2 * margin_mm
    png, pdf, desc = base.with_suffix(".png"), base.with_suffix(".pdf"), base.with_suffix(".yaml")
    plt.imsave(png, img, cmap="gray", vmin=0, vmax=255, dpi=dpi)

    fig = plt.figure(figsize=(page_w / 25.4, page_h / 25.4))
    ax = fig.add_axes((0, 0, 1, 1))
    ax.axis("off")
    extent = (0, page_w, page_h, 0)
    ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest", extent=extent)
    ax.set_xlim(0, page_w)
    ax.set_ylim(page_h, 0)
    if margin_mm >= 4:
        ax.text(
            1,
            page_h - 1,
            f"{board.spec}  (print at 100 %; square = {board.square_mm:g} mm)",
            fontsize=min(8, margin_mm * 1.5),
            va="bottom",
            ha="left",
            color="0.4",
        )
    fig.savefig(pdf, dpi=dpi)
    plt.close(fig)

    info = {
        "board": board.to_dict(),
        "size_mm": [bw, bh],
        "page_mm": [page_w, page_h],
        "margin_mm": margin_mm,
        "dpi": int(dpi),
        "png_px": [int(img.shape[1]), int(img.shape[0])],
        "check": f"print at 100 % (actual size): one square measures {board.square_mm:g} mm, "
        f"the squared area {bw:g} x {bh:g} mm",
        "written_by": f"poseflex-classic {__version__}",
    }
    desc.write_text(yaml.safe_dump(info, sort_keys=False))
    return [png, pdf, desc]
