"""Render the README picture: a synthetic endoscope frame, its mask, and the estimates.

The same figure as the report's first part (``poseflex bench --report DIR --only frame`` writes it
as ``DIR/frame.png``; ``make figures`` regenerates every README figure from the report).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

from poseflex_classic.report import write_report


def main(out: str = "docs/demo.png") -> None:
    with tempfile.TemporaryDirectory() as tmp:
        write_report(tmp, parts=("frame",), progress=False)
        shutil.copyfile(Path(tmp) / "frame.png", out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
