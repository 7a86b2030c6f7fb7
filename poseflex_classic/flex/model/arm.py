"""The flexible arm under piecewise constant curvature (PCC): configuration, pose, kinematics.

Implements SPEC section 3, which is the flexible-arm paper's Eq. 8-10 with a length-preserving
yaw:

1. a planar chain in the robot frame's x-y plane (root at the origin, root tangent +x), each
   bending segment an arc of angle ``theta_j`` that turns toward +y when positive (Eq. 8-9);
2. yaw: ``R_y(-gamma)``, which takes +x to ``e = (cos gamma, 0, sin gamma)``;
3. roll: a rotation by ``delta`` about ``e`` (Rodrigues' formula, Eq. 10).

So ``p_r = R_e(delta) R_y(-gamma) p_planar``. The paper's Eq. 7 instead shears the planar chain
by ``tan(gamma)`` (``z += x tan gamma``), which stretches the arm; the two agree to first order in
``gamma``. ``yaw_model="shear"`` gives that literal form where a reproduction needs it.

Every formula is smooth through ``theta = 0``: the arc is written with ``sinc`` (no branch, so no
NaN and no bad derivative near the straight arm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ArmConfig",
    "PCCPose",
    "arm_frames",
    "backbone",
    "canonical_array",
    "rotation_yaw_roll",
    "wrap_angle",
]

TWO_PI = 2.0 * np.pi


def wrap_angle(a):
    """Wrap angles into (-pi, pi].

    Examples
    --------
    >>> float(wrap_angle(np.pi)), float(wrap_angle(-np.pi)), round(float(wrap_angle(7.0)), 4)
    (3.141592653589793, 3.141592653589793, 0.7168)
    """
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), TWO_PI)


@dataclass(frozen=True)
class ArmConfig:
    """Geometry of the flexible arm (SPEC section 3; lengths in mm).

    Parameters
    ----------
    segment_lengths : tuple of float
        Arc lengths ``l_1..l_n`` of the bending segments, n >= 1, each > 0.
    proximal_length : float
        Straight part from the root to the first bending segment, >= 0.
    tip_length : float
        Rigid end effector after the last segment, >= 0.
    radius : float
        Radius of the solid tube around the backbone, > 0.
    bend_limit : float
        Joint limit ``|theta_j| <= bend_limit`` (rad), used by fitting estimators.
    yaw_limit : float
        Joint limit ``|gamma| <= yaw_limit`` (rad).
    """

    segment_lengths: tuple[float, ...]
    proximal_length: float = 0.0
    tip_length: float = 0.0
    radius: float = 1.0
    bend_limit: float = 0.6 * np.pi
    yaw_limit: float = 0.5 * np.pi

    def __post_init__(self) -> None:
        seg = tuple(float(x) for x in np.atleast_1d(np.asarray(self.segment_lengths, dtype=float)))
        if len(seg) < 1:
            raise ValueError("segment_lengths must hold at least one segment")
        if not all(np.isfinite(x) and x > 0 for x in seg):
            raise ValueError(f"segment_lengths must all be > 0, got {list(seg)}")
        for name in ("proximal_length", "tip_length"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be >= 0, got {v}")
            object.__setattr__(self, name, v)
        r = float(self.radius)
        if not np.isfinite(r) or r <= 0:
            raise ValueError(f"radius must be > 0, got {r}")
        object.__setattr__(self, "radius", r)
        object.__setattr__(self, "segment_lengths", seg)
        object.__setattr__(self, "bend_limit", float(self.bend_limit))
        object.__setattr__(self, "yaw_limit", float(self.yaw_limit))

    @property
    def n_segments(self) -> int:
        return len(self.segment_lengths)

    @property
    def part_lengths(self) -> np.ndarray:
        """Lengths of the parts ``[proximal, l_1, ..., l_n, tip]``, shape ``(n + 2,)``."""
        return np.array([self.proximal_length, *self.segment_lengths, self.tip_length])

    @property
    def part_starts(self) -> np.ndarray:
        """Arc length where each part starts, shape ``(n + 2,)``."""
        return np.concatenate([[0.0], np.cumsum(self.part_lengths)[:-1]])

    @property
    def length(self) -> float:
        """Total backbone length (mm)."""
        return float(self.part_lengths.sum())

    def part_of(self, s) -> np.ndarray:
        """Part index of arc lengths ``s``: 0 proximal, 1..n the segments, n + 1 the tip."""
        s = np.asarray(s, dtype=float)
        idx = np.searchsorted(np.cumsum(self.part_lengths), s, side="left")
        return np.clip(idx, 0, self.n_segments + 1)

    def replace(self, **changes) -> ArmConfig:
        kw = {
            "segment_lengths": self.segment_lengths,
            "proximal_length": self.proximal_length,
            "tip_length": self.tip_length,
            "radius": self.radius,
            "bend_limit": self.bend_limit,
            "yaw_limit": self.yaw_limit,
        }
        kw.update(changes)
        return ArmConfig(**kw)


@dataclass(frozen=True)
class PCCPose:
    """Pose of the flexible arm: bends ``theta_1..theta_n``, yaw ``gamma``, roll ``delta`` (rad).

    For the paper's two-segment robot ``alpha = bends[0]`` and ``beta = bends[1]``.

    Examples
    --------
    >>> p = PCCPose((-0.3, 0.2), yaw=0.1, roll=0.5)
    >>> c = p.canonical()
    >>> c.bends, round(c.roll, 4)
    ((0.3, -0.2), -2.6416)
    """

    bends: tuple[float, ...]
    yaw: float = 0.0
    roll: float = 0.0
    _: None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        bends = tuple(float(b) for b in np.atleast_1d(np.asarray(self.bends, dtype=float)))
        if len(bends) < 1:
            raise ValueError("bends must hold at least one value")
        object.__setattr__(self, "bends", bends)
        object.__setattr__(self, "yaw", float(self.yaw))
        object.__setattr__(self, "roll", float(self.roll))

    @property
    def n_segments(self) -> int:
        return len(self.bends)

    @property
    def alpha(self) -> float:
        """The paper's alpha: the first bend."""
        return self.bends[0]

    @property
    def beta(self) -> float:
        """The paper's beta: the second bend."""
        if len(self.bends) < 2:
            raise AttributeError("beta needs at least two bending segments")
        return self.bends[1]

    @property
    def gamma(self) -> float:
        return self.yaw

    @property
    def delta(self) -> float:
        return self.roll

    def as_array(self) -> np.ndarray:
        """``[theta_1, ..., theta_n, yaw, roll]``, shape ``(n + 2,)``."""
        return np.array([*self.bends, self.yaw, self.roll])

    @classmethod
    def from_array(cls, q) -> PCCPose:
        q = np.asarray(q, dtype=float).ravel()
        if q.size < 3:
            raise ValueError(f"a pose array needs n + 2 >= 3 values, got {q.size}")
        return cls(tuple(q[:-2]), float(q[-2]), float(q[-1]))

    def canonical(self) -> PCCPose:
        """The canonical representative: first non-zero bend >= 0, roll wrapped (SPEC 3)."""
        return PCCPose.from_array(canonical_array(self.as_array()))

    def equivalent(self) -> PCCPose:
        """The other representation of the same shape: ``(-theta, gamma, delta + pi)``."""
        return PCCPose(tuple(-b for b in self.bends), self.yaw, float(wrap_angle(self.roll + np.pi)))

    @staticmethod
    def names(n_segments: int) -> list[str]:
        """Column names ``bend_1..bend_n, yaw, roll`` (SPEC section 5)."""
        return [f"bend_{j + 1}" for j in range(n_segments)] + ["yaw", "roll"]


def canonical_array(q, atol: float = 0.0) -> np.ndarray:
    """Canonical form of pose arrays of shape ``(..., n + 2)``.

    Flips ``(theta, delta) -> (-theta, delta + pi)`` where the first bend with
    ``|theta| > atol`` is negative, then wraps the roll.
    """
    q = np.array(q, dtype=float, copy=True)
    bends = q[..., :-2]
    nz = np.abs(bends) > atol
    first = np.argmax(nz, axis=-1)
    first_val = np.take_along_axis(bends, first[..., None], axis=-1)[..., 0]
    flip = np.any(nz, axis=-1) & (first_val < 0)
    q[..., :-2] = np.where(flip[..., None], -bends, bends)
    q[..., -1] = wrap_angle(np.where(flip, q[..., -1] + np.pi, q[..., -1]))
    return q


def rotation_yaw_roll(yaw, roll) -> np.ndarray:
    """``R_e(roll) @ R_y(-yaw)`` for arrays of angles, shape ``(..., 3, 3)`` (SPEC steps 2-3)."""
    g = np.asarray(yaw, dtype=float)
    d = np.asarray(roll, dtype=float)
    cg, sg = np.cos(g), np.sin(g)
    zero, one = np.zeros_like(g), np.ones_like(g)
    Ry = np.stack(
        [np.stack([cg, zero, -sg], -1), np.stack([zero, one, zero], -1), np.stack([sg, zero, cg], -1)],
        -2,
    )
    e = np.stack([cg, zero, sg], -1)
    cd, sd = np.cos(d)[..., None, None], np.sin(d)[..., None, None]
    ex = np.zeros((*np.shape(g), 3, 3))
    ex[..., 0, 1], ex[..., 0, 2] = -e[..., 2], e[..., 1]
    ex[..., 1, 0], ex[..., 1, 2] = e[..., 2], -e[..., 0]
    ex[..., 2, 0], ex[..., 2, 1] = -e[..., 1], e[..., 0]
    Re = cd * np.eye(3) + sd * ex + (1 - cd) * (e[..., :, None] * e[..., None, :])
    return Re @ Ry


def _sinc(x):
    """sin(x)/x, smooth through 0."""
    return np.sinc(np.asarray(x) / np.pi)


def _planar(arm: ArmConfig, bends: np.ndarray, s: np.ndarray):
    """Planar chain: positions (B, M, 2) and headings (B, M) for bends (B, n), arc lengths (M,)."""
    lengths = arm.part_lengths  # (n + 2,)
    starts = arm.part_starts
    local = np.clip(s[:, None] - starts[None, :], 0.0, lengths[None, :])  # (M, P)
    theta = np.concatenate(
        [np.zeros((bends.shape[0], 1)), bends, np.zeros((bends.shape[0], 1))], axis=1
    )  # (B, P)
    safe_len = np.where(lengths > 0, lengths, 1.0)
    kappa = theta / safe_len[None, :]  # curvature per part (B, P)
    phi_local = kappa[:, None, :] * local[None, :, :]  # angle turned inside each part (B, M, P)
    # heading at the start of each part
    base_heading = np.concatenate(
        [np.zeros((bends.shape[0], 1)), np.cumsum(theta, axis=1)[:, :-1]], axis=1
    )  # (B, P)
    # local displacement of an arc of length u with turned angle phi: (u sinc phi, u (phi/2) sinc^2(phi/2))
    u = local[None, :, :]
    dx = u * _sinc(phi_local)
    dy = u * 0.5 * phi_local * _sinc(0.5 * phi_local) ** 2
    c, sn = np.cos(base_heading)[:, None, :], np.sin(base_heading)[:, None, :]
    px = (c * dx - sn * dy).sum(-1)
    py = (sn * dx + c * dy).sum(-1)
    heading = phi_local.sum(-1)
    return np.stack([px, py], -1), heading


def _as_batch(q, n: int) -> tuple[np.ndarray, bool]:
    if isinstance(q, PCCPose):
        q = q.as_array()
    q = np.asarray(q, dtype=float)
    single = q.ndim == 1
    q = np.atleast_2d(q)
    if q.ndim != 2 or q.shape[1] != n + 2:
        raise ValueError(f"pose must have shape (n + 2,) or (B, n + 2) with n = {n}, got {q.shape}")
    return q, single


def arm_frames(arm: ArmConfig, pose, s, *, yaw_model: str = "spec"):
    """Backbone points and orthonormal frames at arc lengths ``s``.

    Parameters
    ----------
    arm : ArmConfig
    pose : PCCPose or (n + 2,) or (B, n + 2) array_like
        Bends, yaw, roll (rad).
    s : (M,) array_like
        Arc lengths (mm) from the root; clipped to ``[0, arm.length]``.
    yaw_model : {'spec', 'shear'}
        SPEC's rotation (default) or the paper's literal Eq. 7 shear ``z += x tan(gamma)``
        (whose frames are then only approximately orthonormal; tangents are renormalised).

    Returns
    -------
    points : (M, 3) or (B, M, 3) ndarray
        Backbone points in the robot frame (mm).
    frames : (M, 3, 3) or (B, M, 3, 3) ndarray
        Columns: unit tangent, in-plane normal (toward the bend), binormal.
    """
    q, single = _as_batch(pose, arm.n_segments)
    s = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, arm.length)
    xy, heading = _planar(arm, q[:, :-2], s)
    B, _M = heading.shape
    ch, sh = np.cos(heading), np.sin(heading)
    zeros = np.zeros_like(ch)
    P = np.concatenate([xy, zeros[..., None]], -1)  # (B, M, 3)
    T = np.stack([ch, sh, zeros], -1)
    N = np.stack([-sh, ch, zeros], -1)
    Z = np.broadcast_to(np.array([0.0, 0.0, 1.0]), T.shape)
    yaw, roll = q[:, -2], q[:, -1]
    if yaw_model == "spec":
        R = rotation_yaw_roll(yaw, roll)  # (B, 3, 3)
        P = np.einsum("bij,bmj->bmi", R, P)
        F = np.einsum("bij,bmjk->bmik", R, np.stack([T, N, Z], -1))
    elif yaw_model == "shear":
        tg = np.tan(yaw)[:, None]
        S = np.zeros((B, 3, 3)) + np.eye(3)
        S[:, 2, 0] = tg[:, 0]
        Re = rotation_yaw_roll(yaw, roll) @ np.linalg.inv(rotation_yaw_roll(yaw, np.zeros_like(roll)))
        A = Re @ S
        P = np.einsum("bij,bmj->bmi", A, P)
        t = np.einsum("bij,bmj->bmi", A, T)
        t /= np.linalg.norm(t, axis=-1, keepdims=True)
        z = np.einsum("bij,bmj->bmi", Re, Z)
        n = np.cross(z, t)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        z = np.cross(t, n)
        F = np.stack([t, n, z], -1)
    else:
        raise ValueError(f"yaw_model must be 'spec' or 'shear', got {yaw_model!r}")
    if single:
        return P[0], F[0]
    return P, F


def backbone(arm: ArmConfig, pose, s=None, *, n_points: int = 200, yaw_model: str = "spec"):
    """Backbone points and unit tangents.

    Parameters
    ----------
    arm : ArmConfig
    pose : PCCPose or array_like, see :func:`arm_frames`
    s : (M,) array_like, optional
        Arc lengths (mm); ``n_points`` evenly spaced over the whole arm by default.

    Returns
    -------
    points : (M, 3) or (B, M, 3) ndarray
    tangents : (M, 3) or (B, M, 3) ndarray

    Examples
    --------
    >>> arm = ArmConfig((10.0,), proximal_length=2.0, tip_length=1.0, radius=1.0)
    >>> p, t = backbone(arm, PCCPose((0.0,), 0.0, 0.0), [0.0, 13.0])
    >>> p.round(6).tolist()
    [[0.0, 0.0, 0.0], [13.0, 0.0, 0.0]]
    """
    if s is None:
        s = np.linspace(0.0, arm.length, n_points)
    P, F = arm_frames(arm, pose, s, yaw_model=yaw_model)
    return P, F[..., 0]
