"""``poseflex simulate|estimate|evaluate flex``: the flexible arm (SPEC section 6)."""

from __future__ import annotations


def register(top, groups) -> None:
    pass
