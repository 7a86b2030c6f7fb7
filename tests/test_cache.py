"""The per-user cache folder: private, refused when it is not, keyed by content and version."""

from __future__ import annotations

import os
import stat

import pytest

from poseflex_classic import _cache
from poseflex_classic._cache import cache_dir, cache_key, cache_root, trusted_file

posix = pytest.mark.skipif(not hasattr(os, "geteuid"), reason="POSIX permissions")


@pytest.fixture(autouse=True)
def fresh(monkeypatch):
    monkeypatch.delenv("POSEFLEX_CACHE", raising=False)
    monkeypatch.setattr(_cache, "_warned", set())


def mode(p):
    return stat.S_IMODE(os.lstat(p).st_mode)


@posix
def test_created_private_under_xdg(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    d = cache_dir("casadi")
    assert d == tmp_path / "xdg" / "poseflex-classic" / "casadi"
    assert d.is_dir() and mode(d) == 0o700 and mode(d.parent) == 0o700
    assert cache_root() == d.parent
    assert cache_dir("casadi") == d  # a second call accepts its own folder


@posix
def test_poseflex_cache_overrides(tmp_path, monkeypatch):
    monkeypatch.setenv("POSEFLEX_CACHE", str(tmp_path / "mine"))
    assert cache_dir("tables") == tmp_path / "mine" / "tables"


@posix
@pytest.mark.parametrize("bad", [0o777, 0o770, 0o702])
def test_writable_by_others_refused(tmp_path, monkeypatch, bad):
    monkeypatch.setenv("POSEFLEX_CACHE", str(tmp_path / "c"))
    (tmp_path / "c").mkdir()
    os.chmod(tmp_path / "c", bad)
    with pytest.warns(RuntimeWarning, match="others can write"):
        assert cache_dir("casadi") is None
    assert not (tmp_path / "c" / "casadi").exists()


@posix
def test_kind_folder_checked_too(tmp_path, monkeypatch):
    monkeypatch.setenv("POSEFLEX_CACHE", str(tmp_path / "c"))
    (tmp_path / "c" / "casadi").mkdir(parents=True, mode=0o700)
    os.chmod(tmp_path / "c", 0o700)
    os.chmod(tmp_path / "c" / "casadi", 0o777)
    with pytest.warns(RuntimeWarning, match="others can write"):
        assert cache_dir("casadi") is None


@posix
def test_warns_once(tmp_path, monkeypatch):
    monkeypatch.setenv("POSEFLEX_CACHE", str(tmp_path / "c"))
    (tmp_path / "c").mkdir()
    os.chmod(tmp_path / "c", 0o777)
    with pytest.warns(RuntimeWarning):
        assert cache_dir("casadi") is None
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cache_dir("casadi") is None  # no second warning


@posix
def test_symlink_refused(tmp_path, monkeypatch):
    real = tmp_path / "real"
    real.mkdir(mode=0o700)
    (tmp_path / "link").symlink_to(real)
    monkeypatch.setenv("POSEFLEX_CACHE", str(tmp_path / "link"))
    with pytest.warns(RuntimeWarning, match="symbolic link"):
        assert cache_dir("casadi") is None


@posix
@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="chown to another uid needs root")
def test_foreign_owner_refused(tmp_path, monkeypatch):
    d = tmp_path / "c"
    d.mkdir(mode=0o700)
    os.chown(d, 12345, 12345)
    monkeypatch.setenv("POSEFLEX_CACHE", str(d))
    with pytest.warns(RuntimeWarning, match="another user"):
        assert cache_dir("casadi") is None
    f = tmp_path / "lib.so"
    f.write_bytes(b"x")
    os.chmod(f, 0o600)
    assert trusted_file(f)
    os.chown(f, 12345, 12345)
    assert not trusted_file(f)


@posix
def test_unwritable_falls_back(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("not a folder")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "file"))
    with pytest.warns(RuntimeWarning, match="cannot create"):
        assert cache_dir("casadi") is None
    monkeypatch.setenv("POSEFLEX_CACHE", str(tmp_path / "file"))
    with pytest.warns(RuntimeWarning, match="not a folder"):
        assert cache_dir("casadi") is None


def test_bad_kind():
    for kind in ("", "../x", "a/b", ".hidden", 3):
        with pytest.raises(ValueError, match="kind"):
            cache_dir(kind)


def test_key_from_content_and_version(monkeypatch):
    k = cache_key(b"code", "scene")
    assert len(k) == 32 and int(k, 16) >= 0
    assert k == cache_key(b"code", "scene")
    assert k != cache_key(b"code", "scenE")
    assert cache_key("ab", "c") != cache_key("a", "bc")
    assert k != cache_key(b"code", "scene", versions=("casadi 3.6",))
    monkeypatch.setattr(_cache, "__version__", "99.0")
    assert k != cache_key(b"code", "scene")


@posix
def test_trusted_file(tmp_path):
    f = tmp_path / "m.so"
    f.write_bytes(b"x")
    os.chmod(f, 0o644)
    assert trusted_file(f)
    os.chmod(f, 0o666)
    assert not trusted_file(f)
    (tmp_path / "l.so").symlink_to(f)
    assert not trusted_file(tmp_path / "l.so")
    assert not trusted_file(tmp_path / "missing.so") and not trusted_file(tmp_path)


@posix
def test_compiled_model_loads_from_the_cache_without_a_symbolic_build(tmp_path, monkeypatch):
    """A scene built once loads its compiled rims unbuilt; another scene or setting builds anew."""
    import numpy as np

    from poseflex_classic.flex.fit import casadi_model as cm
    from poseflex_classic.flex.model.scene import default_scene

    if cm._compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("POSEFLEX_CACHE", str(tmp_path / "c"))
    scene = default_scene()
    kw = {"n_rim": 4, "step_mm": 12.0}  # a few discs: a fast compile
    built = []
    real = cm.arm_points_symbolic
    monkeypatch.setattr(cm, "arm_points_symbolic", lambda *a: built.append(1) or real(*a))
    first, K = cm.build_rim_model(scene, **kw)
    assert built == [1] and len(list((tmp_path / "c" / "casadi").glob("rims_*.so"))) == 1
    again, K2 = cm.build_rim_model(scene, **kw)
    assert built == [1] and K2 == K  # loaded, nothing built
    plain, _ = cm.build_rim_model(scene, compile=False, **kw)
    q = np.array([0.4, -0.3, 0.05, 1.1])
    for fn in (first, again):
        assert np.allclose(np.asarray(fn(q)), np.asarray(plain(q)), rtol=1e-12, atol=1e-9)
    cm.build_rim_model(scene, n_rim=5, step_mm=12.0)  # another setting: another library
    other = scene.replace(arm=scene.arm.replace(radius=scene.arm.radius * 1.1))
    cm.build_rim_model(other, **kw)  # another arm: another library
    assert len(built) == 4 and len(list((tmp_path / "c" / "casadi").glob("rims_*.so"))) == 3
    # a library that is not trusted (others can write it) is built again, never loaded
    for f in (tmp_path / "c" / "casadi").glob("rims_*.so"):
        os.chmod(f, 0o666)
    cm.build_rim_model(scene, **kw)
    assert len(built) == 5
