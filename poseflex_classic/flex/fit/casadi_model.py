"""CasADi-symbolic twin of the PCC arm and the camera: the model side of the silhouette fit.

The forward model of :mod:`poseflex_classic.flex.model.arm` (SPEC section 3, the paper's Eq. 8-10 with the
length-preserving yaw) is rebuilt here in CasADi so that its Jacobians come from automatic
differentiation:

1. the planar chain at fixed arc lengths (the local length inside each part is then a constant,
   so every part contributes ``u sinc(phi)`` and ``u (phi / 2) sinc^2(phi / 2)`` with
   ``phi = theta u / l``; ``sinc`` is a Taylor series near 0 and ``sin(x) / x`` on a guarded
   argument elsewhere, so neither branch can produce a NaN and gradients are exact through
   ``theta = 0``);
2. ``R_e(delta) R_y(-gamma)`` (Rodrigues) and ``T_cam_robot``;
3. the silhouette of the tube: at each backbone sample the two points where rays from the
   camera graze the tube (exact for a straight cylinder: the tangent points of the cross-section
   circle seen from the camera), and at the tip the rim point of the end disc that reaches
   farthest along the arm's image direction;
4. OpenCV's distortion model (k1, k2, p1, p2, k3 and the rational k4..k6), applied symbolically.

:func:`build_silhouette_model` returns a compiled CasADi function of the pose: pixels and their
Jacobian, compiled once per scene and reused for every frame; the data side (the mask's
signed-distance image) is looked up outside CasADi, see :mod:`poseflex_classic.flex.fit.estimator`.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from ..._cache import cache_dir, cache_key, trusted_file
from ..model.scene import Scene

__all__ = [
    "SilhouetteModel",
    "arm_points_symbolic",
    "build_rim_model",
    "build_silhouette_model",
    "ca_sinc",
    "project_symbolic",
]

_SINC_SWITCH = 1e-3
#: this module's source: part of a compiled model's cache key (:func:`_recipe_key`)
_SOURCE = Path(__file__).read_bytes()


def ca_sinc(x):
    """``sin(x) / x`` for CasADi expressions, smooth through 0 (no NaN in either branch)."""
    small = ca.fabs(x) < _SINC_SWITCH
    x_safe = ca.if_else(small, 1.0, x)
    x2 = x * x
    return ca.if_else(small, 1.0 - x2 / 6.0 + x2 * x2 / 120.0, ca.sin(x_safe) / x_safe)


def _safe_norm(v, eps=1e-9):
    return ca.sqrt(ca.sumsqr(v) + eps)


def _rotation_yaw_roll(yaw, roll):
    cg, sg = ca.cos(yaw), ca.sin(yaw)
    Ry = ca.vertcat(ca.horzcat(cg, 0, -sg), ca.horzcat(0, 1, 0), ca.horzcat(sg, 0, cg))
    e = ca.vertcat(cg, 0, sg)
    ex = ca.vertcat(
        ca.horzcat(0, -e[2], e[1]), ca.horzcat(e[2], 0, -e[0]), ca.horzcat(-e[1], e[0], 0)
    )
    cd, sd = ca.cos(roll), ca.sin(roll)
    Re = cd * ca.SX.eye(3) + sd * ex + (1 - cd) * (e @ e.T)
    return Re @ Ry


def _arc_step(x, y, heading, theta, u, length):
    """The planar backbone after ``u`` more mm along a part of ``length`` mm bent by ``theta``:
    ``(x, y, heading)`` advanced along the arc (numeric or symbolic ``u``)."""
    phi = theta * (u / length)
    dx = u * ca_sinc(phi)
    dy = u * 0.5 * phi * ca_sinc(0.5 * phi) ** 2
    ch, sh = ca.cos(heading), ca.sin(heading)
    return x + ch * dx - sh * dy, y + sh * dx + ch * dy, heading + phi


def arm_points_symbolic(arm, q, s):
    """Backbone points and unit tangents (robot frame) at fixed arc lengths ``s``.

    Parameters
    ----------
    arm : ArmConfig
    q : (n + 2, 1) casadi.SX
        Bends, yaw, roll.
    s : (M,) ndarray
        Arc lengths (mm), numeric.

    Returns
    -------
    points, tangents : list of (3, 1) casadi.SX
    """
    n = arm.n_segments
    lengths = arm.part_lengths
    starts = arm.part_starts
    theta = [0.0, *[q[j] for j in range(n)], 0.0]
    R = _rotation_yaw_roll(q[n], q[n + 1])
    pts, tans = [], []
    for sk in np.asarray(s, dtype=float):
        x, y, heading = 0.0, 0.0, 0.0
        for p, (lp, sp) in enumerate(zip(lengths, starts, strict=True)):
            u = float(np.clip(sk - sp, 0.0, lp))
            if u <= 0.0:
                continue
            x, y, heading = _arc_step(x, y, heading, theta[p], u, lp)
        pts.append(R @ ca.vertcat(x, y, 0))
        tans.append(R @ ca.vertcat(ca.cos(heading), ca.sin(heading), 0))
    return pts, tans


def project_symbolic(camera, X):
    """Pixel of camera-frame point ``X`` (3, 1) through OpenCV's model; also r^2 and z."""
    k = np.zeros(8)
    d = camera.dist
    k[: min(8, d.size)] = d[:8]
    k1, k2, p1, p2, k3, k4, k5, k6 = (float(v) for v in k)
    z = ca.fmax(X[2], 1e-3)
    x, y = X[0] / z, X[1] / z
    r2_raw = x * x + y * y
    r2max = camera.max_valid_radius() ** 2
    # beyond the monotonic range OpenCV's polynomial folds back into the image; saturate there
    scale = ca.if_else(r2_raw > r2max, ca.sqrt(r2max / ca.fmax(r2_raw, 1e-12)), 1.0)
    x, y = x * scale, y * scale
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    if d.size > 8:
        s1, s2, s3, s4 = (float(v) for v in d[8:12])
        xd = xd + s1 * r2 + s2 * r2**2
        yd = yd + s3 * r2 + s4 * r2**2
    K = camera.K
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return ca.vertcat(u, v), r2_raw, X[2]


def _chain_symbolic(arm, q, s):
    """Backbone point and unit tangent (robot frame) at one arc length ``s`` (an SX symbol).

    :func:`arm_points_symbolic` at a symbolic ``s``: each part's local length is clipped to
    ``[0, l]`` in the expression, so one function serves every sample (called in a loop).
    """
    n = arm.n_segments
    theta = [0.0, *[q[j] for j in range(n)], 0.0]
    x, y, heading = 0.0, 0.0, 0.0
    for p, (lp, sp) in enumerate(zip(arm.part_lengths, arm.part_starts, strict=True)):
        u = ca.fmin(ca.fmax(s - float(sp), 0.0), float(lp))
        x, y, heading = _arc_step(x, y, heading, theta[p], u, float(lp))
    R = _rotation_yaw_roll(q[n], q[n + 1])
    return R @ ca.vertcat(x, y, 0), R @ ca.vertcat(ca.cos(heading), ca.sin(heading), 0)


def _edge_points(c, tt, r):
    """The two points (camera frame) where rays from the camera graze the tube at centre ``c``,
    tangent ``tt``: the tangent points of the cross-section circle seen from the camera."""
    e = -c + tt * ca.dot(tt, c)  # camera centre seen in the cross-section plane
    dist = ca.fmax(_safe_norm(e), 1.05 * r)
    eh = e / dist
    w = ca.cross(tt, eh)
    cphi = r / dist
    sphi = ca.sqrt(1 - cphi * cphi)
    return c + r * (cphi * eh + sphi * w), c + r * (cphi * eh - sphi * w)


def _tip_cap(cam, c_tip, t_tip, r):
    """The end disc's rim point (camera frame) farthest along the arm's image direction."""
    uv_tip, _, _ = project_symbolic(cam, c_tip)
    uv_back, _, _ = project_symbolic(cam, c_tip - 1.0 * t_tip)
    tau = uv_tip - uv_back
    tau = tau / _safe_norm(tau)
    zt = ca.fmax(c_tip[2], 1e-3)
    g = ca.vertcat(tau[0], tau[1], -(tau[0] * c_tip[0] + tau[1] * c_tip[1]) / zt)
    g = g - t_tip * ca.dot(t_tip, g)
    return c_tip + r * g / _safe_norm(g)


@dataclass(frozen=True, eq=False)
class SilhouetteModel:
    """The compiled model of one scene (built once, reused for every frame).

    Attributes
    ----------
    s : (M,) ndarray
        Arc lengths of the backbone samples (mm).
    n_samples : int
        ``M``.
    n_points : int
        Points per pose, ``P = 3 M + 1``: ``M`` centres, ``M`` left and ``M`` right edge points,
        then the tip-cap point.
    silhouette : casadi.Function
        ``q -> packed``, one column holding, each flattened column-major, ``uv (2, P)``,
        ``J_uv (2 P, n + 2)``, ``half (M, 1)``, ``J_half (M, n + 2)``, ``r2 (P, 1)``, ``z (P, 1)``:
        the pixels of every point and their Jacobian (rows ``u_0, v_0, u_1, ...``), the projected
        tube half-width at each sample and its Jacobian, and each point's normalised squared
        radius and depth (for validity). :meth:`unpack` splits it.
    silhouette_batch : casadi.Function
        ``Q (n + 2, B) -> (uv (2 P, B), half (M, B))`` without Jacobians, to score many starts.
    n_batch : int
        ``B``.
    """

    s: np.ndarray
    n_samples: int
    n_points: int
    silhouette: ca.Function
    silhouette_batch: ca.Function
    n_batch: int

    def unpack(self, packed):
        """Split the output of :attr:`silhouette` into its six arrays (views, no copies)."""
        x = np.asarray(packed).ravel()
        P, M = self.n_points, self.n_samples
        nq = (x.size - 2 * P - M - 2 * P) // (2 * P + M)
        o = np.cumsum([0, 2 * P, 2 * P * nq, M, M * nq, P, P])
        return (
            x[o[0] : o[1]].reshape(P, 2).T,
            x[o[1] : o[2]].reshape(nq, 2 * P).T,
            x[o[2] : o[3]],
            x[o[3] : o[4]].reshape(nq, M).T,
            x[o[4] : o[5]],
            x[o[5] : o[6]],
        )


def _cache_dir() -> Path | None:
    """The user's private cache folder of compiled models (:mod:`poseflex_classic._cache`), or None."""
    return cache_dir("casadi")


def _compiler() -> str | None:
    return shutil.which("gcc") or shutil.which("cc")


def _recipe_key(kind: str, scene: Scene, *numbers: float) -> str | None:
    """The cache key of a model from what it is built from, or None without a C compiler.

    Everything the symbolic build reads: this module's source, the numbers it takes from the
    scene (camera matrix, distortion, the lens model's valid radius, image size, the camera's
    placement, the arm's parts and radius), the build's own settings and CasADi's and the
    compiler's versions. A cached scene's model then loads without being rebuilt symbolically
    (the build of the rim model alone takes seconds) or generated as C.
    """
    cc = _compiler()
    if cc is None:
        return None
    arm, cam = scene.arm, scene.camera
    parts = [
        np.asarray(cam.K, float),
        np.asarray(cam.dist, float).ravel(),
        np.array([cam.max_valid_radius(), *cam.shape], float),
        np.asarray(scene.T_cam_robot, float),
        np.array([arm.n_segments, arm.radius, arm.length], float),
        np.asarray(arm.part_lengths, float),
        np.asarray(arm.part_starts, float),
        np.asarray(numbers, float),
    ]
    return cache_key(kind, _SOURCE, *(a.tobytes() for a in parts), versions=(ca.__version__, cc))


def _load_cached(name: str, key: str | None) -> ca.Function | None:
    """The cached library of ``name`` under ``key`` when it is there and ours, else None."""
    if key is None:
        return None
    cache = _cache_dir()
    if cache is None:
        return None
    lib = cache / f"{name}_{key}.so"
    if not trusted_file(lib):
        return None
    try:
        return ca.external(name, str(lib))
    except RuntimeError:  # a truncated or foreign file: build it again
        return None


def compiled(fn: ca.Function, key: str | None = None) -> ca.Function:
    """``fn`` as C code compiled with the system compiler and cached on disk.

    The compiled function is about ten times faster than CasADi's virtual machine; the first
    build of a scene's model takes several seconds, later ones load the cached library from the
    user's private cache folder. The library's name holds ``key`` (:func:`_recipe_key`, so that
    a later run can load it before building anything, :func:`_load_cached`) or, without one, a
    hash of the generated code with CasADi's and this package's versions; a library there that
    is not the user's own is compiled again. Without a private cache folder the library is built
    in a private temporary folder for this process only. Without a C compiler, or if compiling
    fails, ``fn`` is returned unchanged.
    """
    cc = _compiler()
    if cc is None:
        return fn
    tmp = Path(tempfile.mkdtemp(prefix="poseflex-cg-"))
    try:
        cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
        cg.add(fn)
        cg.generate(str(tmp) + os.sep)
        if key is None:
            code = (tmp / f"{fn.name()}.c").read_bytes()
            key = cache_key(code, versions=(ca.__version__, cc))
        cache = _cache_dir() or tmp  # tmp: mkdtemp's folder is private (0o700), gone afterwards
        lib = cache / f"{fn.name()}_{key}.so"
        if not trusted_file(lib):
            part = cache / f".{lib.name}.{os.getpid()}.part"  # same folder: the rename is atomic
            subprocess.run(
                [
                    cc,
                    "-O1",
                    "-shared",
                    "-fPIC",
                    str(tmp / f"{fn.name()}.c"),
                    "-o",
                    str(part),
                    "-lm",
                ],
                check=True,
                capture_output=True,
            )
            os.replace(part, lib)
        return ca.external(fn.name(), str(lib))  # loaded now; tmp may go
    except (OSError, subprocess.CalledProcessError, RuntimeError):
        return fn
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def build_silhouette_model(
    scene: Scene, *, n_samples: int = 40, n_batch: int = 64, compile: bool = True
) -> SilhouetteModel:
    """Build the symbolic silhouette model of a scene once (seconds), or load its cached build.

    Parameters
    ----------
    scene : Scene
    n_samples : int
        Backbone samples, evenly spaced over the whole arm (both ends included).
    n_batch : int
        Width of the batched residual function used to score coarse starts.
    compile : bool
        Compile the Jacobian function and the batched one to C (cached on disk, see
        :func:`compiled`); a scene built before loads from the cache without a symbolic build
        (:func:`_recipe_key`).
    """
    if n_samples < 4:
        raise ValueError(f"n_samples must be >= 4, got {n_samples}")
    arm, cam = scene.arm, scene.camera
    n = arm.n_segments
    s = np.linspace(0.0, arm.length, n_samples)
    n_points = 3 * n_samples + 1  # centres, left and right edges, the tip cap
    names = ("silhouette", f"map{int(n_batch)}_silhouette_b")
    key = _recipe_key("silhouette", scene, n_samples, n_batch) if compile else None
    loaded = [_load_cached(name, key) for name in names]
    if all(f is not None for f in loaded):
        return SilhouetteModel(s, n_samples, n_points, loaded[0], loaded[1], n_batch)
    nq, M = n + 2, n_samples
    P = n_points
    Rc = ca.DM(scene.T_cam_robot[:3, :3])
    tc = ca.DM(scene.T_cam_robot[:3, 3])
    r = arm.radius
    # the pieces, each a small function called in a loop (map), so that the generated C stays
    # small (a fast compile) where one flat expression of every point took gcc tens of seconds
    x = ca.SX.sym("x", 3)
    D = ca.SX.sym("D", 3, nq)
    uv, r2, z = project_symbolic(cam, x)
    proj = ca.Function("project", [x], [uv, r2, z]).map(P, "serial")
    proj_j = ca.Function("project_j", [x, D], [uv, (ca.jacobian(uv, x) @ D).T, r2, z]).map(P, "serial")
    q = ca.SX.sym("q", nq)
    sk = ca.SX.sym("s")
    p_k, t_k = _chain_symbolic(arm, q, sk)
    c_k = Rc @ p_k + tc
    X3 = ca.horzcat(c_k, *_edge_points(c_k, Rc @ t_k, r))  # centre, left, right
    sample_j = ca.Function("sample_j", [q, sk], [X3, ca.jacobian(ca.vec(X3), q)]).map(M, "serial")
    p_e, t_e = _chain_symbolic(arm, q, float(arm.length))
    cap = _tip_cap(cam, Rc @ p_e + tc, Rc @ t_e, r)
    cap_j = ca.Function("cap_j", [q], [cap, ca.jacobian(cap, q)])
    # the batch without Jacobians: the kinematics of every sample at once (shared chain prefixes)
    pts, tans = arm_points_symbolic(arm, q, s)
    C = ca.horzcat(*[Rc @ pt + tc for pt in pts])
    T = ca.horzcat(*[Rc @ t for t in tans])
    kin = ca.Function("kinematics", [q], [ca.cse(ca.vertcat(C, T)), ca.cse(_tip_cap(cam, C[:, -1], T[:, -1], r))])
    ct = ca.SX.sym("ct", 6)
    edges = ca.Function("edges", [ct], [ca.horzcat(*_edge_points(ct[:3], ct[3:], r))]).map(M, "serial")
    lefts, rights = range(M, 2 * M), range(2 * M, 3 * M)

    def half_width(UV):
        return 0.5 * ca.sqrt(ca.sum1((UV[:, M : 2 * M] - UV[:, 2 * M : 3 * M]) ** 2).T + 1e-9)

    qm = ca.MX.sym("q", nq)
    Xs, Ds = sample_j(ca.repmat(qm, 1, M), ca.DM(s).T)  # (3, 3 M) and (9, nq M), per sample
    Xc, Dc = cap_j(qm)
    order = [3 * k + j for j in range(3) for k in range(M)]  # centres, lefts, rights
    X = ca.horzcat(*[Xs[:, i] for i in order], Xc)
    DX = ca.horzcat(*[Ds[3 * (i % 3) : 3 * (i % 3) + 3, nq * (i // 3) : nq * (i // 3 + 1)] for i in order], Dc)
    UV, JT, r2v, zv = proj_j(X, DX)
    J_uv = JT.T  # (2 P, n + 2), u and v interleaved per point
    half = half_width(UV)
    a, b = ca.SX.sym("a", 2), ca.SX.sym("b", 2)
    Ja, Jb = ca.SX.sym("Ja", 2, nq), ca.SX.sym("Jb", 2, nq)
    h = 0.5 * ca.sqrt(ca.sumsqr(a - b) + 1e-9)
    half_j = ca.Function("half_j", [a, b, Ja, Jb], [(ca.jacobian(h, a) @ Ja + ca.jacobian(h, b) @ Jb).T])
    J_half = half_j.map(M, "serial")(
        UV[:, M : 2 * M],
        UV[:, 2 * M : 3 * M],
        ca.horzcat(*[J_uv[2 * i : 2 * i + 2, :] for i in lefts]),
        ca.horzcat(*[J_uv[2 * i : 2 * i + 2, :] for i in rights]),
    ).T  # (M, n + 2)
    outs = [UV, J_uv, half, J_half, r2v.T, zv.T]
    with_jac = ca.Function("silhouette", [qm], [ca.vertcat(*[ca.vec(o) for o in outs])], ["q"], ["packed"])

    q_b = ca.MX.sym("q", nq)
    CT, cap_b = kin(q_b)
    E = edges(CT)  # (3, 2 M): left, right of each sample
    X_b = ca.horzcat(CT[:3, :], *[E[:, 2 * k] for k in range(M)], *[E[:, 2 * k + 1] for k in range(M)], cap_b)
    UV_b, _, _ = proj(X_b)
    batch = ca.Function("silhouette_b", [q_b], [ca.vec(UV_b), half_width(UV_b)]).map(n_batch, "serial")
    if compile:  # under the recipe's key when CasADi names them as expected, else the code's
        with_jac = compiled(with_jac, key if with_jac.name() == names[0] else None)
        batch = compiled(batch, key if batch.name() == names[1] else None)
    return SilhouetteModel(s, n_samples, n_points, with_jac, batch, n_batch)


def build_rim_model(scene: Scene, *, n_rim: int = 16, step_mm: float = 1.0, compile: bool = True):
    """Projected disc rims of the tube as a compiled CasADi function of the pose.

    The discs and rims of :func:`poseflex_classic.flex.sim.render.render_mask_coarse` (discs every
    ``step_mm`` along the backbone, ``n_rim`` points per rim, circumscribed so that the
    polygon's mean radius is the tube's), through the same camera model: the fit tests which of
    its outline points the model's own silhouette hides without drawing that mask.

    Returns
    -------
    fn : casadi.Function
        ``q -> packed``: ``u (K n)``, ``v (K n)``, the normalised squared radius before
        distortion ``r2 (K n)`` and the depth ``z (K n)``, disc-major.
    K : int
        Number of discs.
    """
    arm, cam = scene.arm, scene.camera
    n = arm.n_segments
    K = max(int(np.ceil(arm.length / step_mm)) + 1, 2)
    key = _recipe_key("rims", scene, n_rim, step_mm) if compile else None
    loaded = _load_cached("rims", key)
    if loaded is not None:
        return loaded, K
    s = np.linspace(0.0, arm.length, K)
    q = ca.SX.sym("q", n + 2)
    pts, tans = arm_points_symbolic(arm, q, s)
    Rc = ca.DM(scene.T_cam_robot[:3, :3])
    tc = ca.DM(scene.T_cam_robot[:3, 3])
    binormal = Rc @ (_rotation_yaw_roll(q[n], q[n + 1]) @ ca.DM([0.0, 0.0, 1.0]))
    a = np.linspace(0.0, 2.0 * np.pi, int(n_rim), endpoint=False)
    rr = arm.radius / np.sqrt(np.cos(np.pi / int(n_rim)))
    rim = []
    for p, t in zip(pts, tans, strict=True):
        c = Rc @ p + tc
        normal = ca.cross(binormal, Rc @ t)
        rim += [c + rr * (float(np.cos(ak)) * normal + float(np.sin(ak)) * binormal) for ak in a]
    points = ca.Function("rim_points", [q], [ca.cse(ca.horzcat(*rim))])  # (3, K n_rim)
    x = ca.SX.sym("x", 3)
    uv, r2, z = project_symbolic(cam, x)
    proj = ca.Function("project", [x], [ca.vertcat(uv, r2, z)]).map(K * int(n_rim), "serial")  # a loop in C
    qm = ca.MX.sym("q", n + 2)
    Y = proj(points(qm))  # (4, K n_rim): u, v, r2, z
    flat = ca.vertcat(Y[0, :].T, Y[1, :].T, Y[2, :].T, Y[3, :].T)
    fn = ca.Function("rims", [qm], [flat], ["q"], ["packed"])
    return (compiled(fn, key) if compile else fn), K
