"""A private per-user cache folder for per-scene set-up (compiled models, tables).

Anything loaded from a cache is code or data the process trusts, so the folder must be the
user's own: a fixed folder under the shared temporary directory would let another local user
create it first and plant a library that this process then loads and runs (issue 17).

- The root is ``$POSEFLEX_CACHE`` when set, else platformdirs' user cache folder
  (``$XDG_CACHE_HOME/poseflex-classic``, by default ``~/.cache/poseflex-classic`` on Linux);
  :func:`cache_dir` gives ``<root>/<kind>``.
- Folders are created with mode ``0o700``. A folder is refused when it is a symbolic link, not a
  folder, owned by another user, writable by group or others, or not writable by us; then
  :func:`cache_dir` returns None (the caller runs without a cache) and warns once per folder.
- :func:`cache_key` hashes the content together with the code version (and any other versions the
  caller names), so a new release never loads an old build; :func:`trusted_file` checks a file
  found in the cache the same way before it is loaded.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
import warnings
from pathlib import Path

from ._version import __version__

__all__ = ["APP_NAME", "cache_dir", "cache_key", "cache_root", "trusted_file"]

APP_NAME = "poseflex-classic"
_KIND = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*\Z")
_warned: set[tuple[str, str]] = set()


def cache_root() -> Path:
    """The cache root (module docstring); not created or checked here."""
    env = os.environ.get("POSEFLEX_CACHE")
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir(APP_NAME, appauthor=False))


def _refusal(path: Path) -> str | None:
    """Why ``path`` is not a private folder of ours, or None when it is."""
    try:
        st = os.lstat(path)
    except OSError as exc:
        return f"cannot inspect it ({exc.strerror or exc})"
    if stat.S_ISLNK(st.st_mode):
        return "it is a symbolic link"
    if not stat.S_ISDIR(st.st_mode):
        return "it is not a folder"
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        return f"it is owned by another user (uid {st.st_uid})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"others can write to it (mode {stat.S_IMODE(st.st_mode):o})"
    if not os.access(path, os.W_OK | os.X_OK):
        return "it is not writable"
    return None


def _private_folder(path: Path) -> str | None:
    """Create ``path`` (mode 0o700) unless it exists, then check it; the reason of a refusal."""
    try:
        if not path.parent.is_dir():
            path.parent.mkdir(mode=0o700, parents=True)
        os.mkdir(path, 0o700)
    except FileExistsError:
        if path.parent.is_dir():
            return _refusal(path)
        return "cannot create it (a file is in the way)"
    except OSError as exc:
        return f"cannot create it ({exc.strerror or exc})"
    return _refusal(path)


def _warn_once(path: Path, reason: str) -> None:
    key = (str(path), reason)
    if key in _warned:
        return
    _warned.add(key)
    warnings.warn(
        f"poseflex-classic: not using the cache folder {path}: {reason}; running without a cache",
        RuntimeWarning,
        stacklevel=3,
    )


def cache_dir(kind: str) -> Path | None:
    """The private cache folder ``<root>/<kind>``, created if needed; None when refused.

    Parameters
    ----------
    kind : str
        A plain folder name for one kind of cached thing, for example ``"casadi"``.

    Returns
    -------
    Path or None
        None (with a warning, once per folder) when the root or the folder cannot be created or
        is not private to this user (module docstring); the caller then works without a cache.

    Examples
    --------
    >>> import os, tempfile
    >>> os.environ["POSEFLEX_CACHE"] = tempfile.mkdtemp()
    >>> d = cache_dir("demo")
    >>> d.name, oct(d.stat().st_mode & 0o777)
    ('demo', '0o700')
    >>> del os.environ["POSEFLEX_CACHE"]
    """
    if not isinstance(kind, str) or not _KIND.match(kind):
        raise ValueError(f"kind must be a plain folder name (letters, digits, '_', '-', '.'), got {kind!r}")
    root = cache_root()
    for path in (root, root / kind):
        reason = _private_folder(path)
        if reason is not None:
            _warn_once(path, reason)
            return None
    return root / kind


def cache_key(*content: bytes | str, versions: tuple[str, ...] = ()) -> str:
    """A hex key (32 characters) from the content and the code version.

    Every part is hashed with its length, so ``("ab", "c")`` and ``("a", "bc")`` differ; the
    poseflex-classic version and ``versions`` (for example a compiler's or CasADi's) are part of it.

    Examples
    --------
    >>> cache_key(b"model") == cache_key(b"model"), cache_key(b"model") == cache_key(b"model", versions=("3.6",))
    (True, False)
    """
    h = hashlib.sha256()
    for part in (__version__, *versions, *content):
        b = part.encode() if isinstance(part, str) else bytes(part)
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()[:32]


def trusted_file(path) -> bool:
    """True when ``path`` is a regular file (not a link) of ours that no one else can write."""
    try:
        st = os.lstat(path)
    except OSError:
        return False
    if not stat.S_ISREG(st.st_mode) or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return False
    return not hasattr(os, "geteuid") or st.st_uid == os.geteuid()
