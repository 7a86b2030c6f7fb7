"""How often a binary mask cannot pin a PCC parameter down to 5 degrees (simulated G3, default scene).

For each frame, the mask of the true pose (coverage >= 0.5 at supersample 4, the simulator's mask)
is compared with the masks of alternative poses, each scored by its XOR count (pixels where the
two masks differ). Each parameter is scanned over its whole range with the other three at the
truth: the bends over +-bend_limit and the yaw over +-yaw_limit in 1-degree steps, the roll over
[-180, 180) in 2-degree steps. Beta is scanned once more with alpha re-fitted: for each beta', the
alpha' on a 0.5-degree grid within +-10 degrees of the truth's alpha with the least XOR.

A parameter is unresolved at 5 degrees on a frame when some alternative more than 5 degrees off
in that parameter (flex_errors_deg: canonical form, circular roll) has an XOR count <= T pixels,
for T = 10, 30, 60 (the renderer's own discretisation moves about 80-300 boundary pixels between
supersample 2 and 4, so T = 10 is strict and T = 60 generous). Every scan's alternatives count for
every parameter (the alpha scan's alpha' = -alpha is, canonically, beta -> -beta and roll + 180).
Beside it the report gives the library's local test (poseflex_classic.flex.eval.observability:
a move of 5 degrees either way changes the mask beyond the renderer's noise), the denominator of
`poseflex bench --scenes`' "Acc5 where determined": the scans here also find distant look-alikes.
The share of frames where a parameter is resolved is the highest Acc5 that an estimator seeing
only the mask could be sure of. "any" counts frames with at least one unresolved parameter;
"beta, a fixed" is beta from the scans without the alpha re-fit.

To keep it affordable, every scan is scored with a cheap render (supersample 2, discs every 1 mm,
48-point rims: about 1.7 ms against 8 ms) against the cheap render of the truth, and only the
alternatives within --screen pixels are rendered exactly; only exact counts decide. The alpha
re-fit walks outward from the truth's beta, and at each beta' descends on the alpha' grid from
the better of the truth's alpha and the previous beta's best alpha'. Both shortcuts can only miss
alternatives, never invent them, so the Acc5 bounds stay upper bounds; --exact scores everything
at supersample 4 (several times slower) to check the screen on a few frames. Not run by the tests.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/observability.py [--seeds 100 300] [--n 30] [--exact]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from poseflex_classic.flex.eval.metrics import flex_errors_deg
from poseflex_classic.flex.eval.observability import determined_parameters, mask_xor
from poseflex_classic.flex.model.arm import canonical_array
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.render import render_coverage
from poseflex_classic.flex.sim.simulate import simulate_frames

PARAMS = ("alpha", "beta", "gamma", "delta")
COLUMNS = (*PARAMS, "any", "beta, a fixed")
THRESHOLDS = (10, 30, 60)
LIST_T = 30  # threshold of the per-frame listing of unresolved beta
TOL_DEG = 5.0
EXACT = {"supersample": 4}
CHEAP = {"supersample": 2, "step_mm": 1.0, "n_rim": 48}
REFIT_HALF_DEG = 10.0
REFIT_STEP_DEG = 0.5
REFIT_HALF = round(REFIT_HALF_DEG / REFIT_STEP_DEG)  # grid points each side of the truth's alpha


def grid(limit_deg, step_deg):
    """Radians from -limit to +limit (degrees) in steps of step_deg."""
    k = round(2 * limit_deg / step_deg)
    return np.radians(np.linspace(-limit_deg, limit_deg, k + 1))


class Scorer:
    """XOR counts of poses' masks against the truth's: cheap (the screen) and exact."""

    def __init__(self, scene, q_true, exact_only=False):
        self.scene = scene
        self.exact_only = exact_only
        self.n_cheap = self.n_exact = 0
        self.m0 = self._mask(q_true, EXACT)
        self.c0 = self.m0 if exact_only else self._mask(q_true, CHEAP)

    def _mask(self, q, kw):
        return render_coverage(self.scene, q, **kw) >= 0.5

    def cheap(self, q):
        if self.exact_only:
            return self.exact(q)
        self.n_cheap += 1
        return mask_xor(self._mask(q, CHEAP), self.c0)

    def exact(self, q):
        self.n_exact += 1
        return mask_xor(self._mask(q, EXACT), self.m0)


def descend(score, k, lo, hi, reach=2):
    """A local minimum of ``score`` over the integers in [lo, hi], moving from k to the best point
    within ``reach`` while that improves (a reach of 2 steps over the counts' pixel noise)."""
    while True:
        j = min((i for i in range(k - reach, k + reach + 1) if lo <= i <= hi and i != k), key=score)
        if score(j) >= score(k):
            return k
        k = j


def with_alpha_beta(q, alpha, beta):
    p = q.copy()
    p[0], p[1] = alpha, beta
    return p


def refit_alpha(score_fn, q, betas, fixed_scores):
    """For each beta', the alpha' on the re-fit grid with the least ``score_fn`` (coarse walk).

    Walks outward from the grid point nearest the truth's beta; at each beta' a descent starts
    from the better of the truth's alpha (``fixed_scores``, from the alpha-fixed scan) and the
    previous beta's best alpha'. Returns the grid offsets (in REFIT_STEP_DEG) and their scores.
    """
    step = np.radians(REFIT_STEP_DEG)
    best_k = np.zeros(len(betas), int)
    best_s = np.zeros(len(betas), int)
    i0 = int(np.argmin(np.abs(betas - q[1])))
    for order in (range(i0, len(betas)), range(i0 - 1, -1, -1)):
        prev = best_k[i0]
        for i in order:
            cache = {0: int(fixed_scores[i])}

            def score(k, i=i, cache=cache):
                if k not in cache:
                    cache[k] = score_fn(with_alpha_beta(q, q[0] + k * step, betas[i]))
                return cache[k]

            k = descend(score, min((0, prev), key=score), -REFIT_HALF, REFIT_HALF)
            best_k[i], best_s[i], prev = k, cache[k], k
    return best_k, best_s


@dataclass
class FrameResult:
    seed: int
    index: int
    truth: np.ndarray
    unresolved: np.ndarray  # (len(THRESHOLDS), len(COLUMNS)) bool
    least: np.ndarray  # (len(COLUMNS),) least exact XOR of an alternative > 5 deg off (inf: none within the screen)
    best_beta: tuple  # (canonical pose, exact XOR, scan) of the closest alternative > 5 deg off in beta
    beta_span: tuple  # least and greatest beta (rad) of the alternatives > 5 deg off within LIST_T px
    n_cheap: int
    n_exact: int
    local: np.ndarray  # (len(PARAMS),) bool: determined_parameters' local test (+-5 deg)


def analyse_frame(scene, q, seed, index, screen, exact_only):
    arm = scene.arm
    sc = Scorer(scene, q, exact_only)
    bends = grid(np.degrees(arm.bend_limit), 1.0)
    values = (bends, bends, grid(np.degrees(arm.yaw_limit), 1.0), np.radians(np.arange(-180.0, 180.0, 2.0)))
    poses, cheap, source = [], [], []
    for j, vals in enumerate(values):
        p = np.tile(q, (len(vals), 1))
        p[:, j] = vals
        poses.append(p)
        cheap.append(np.array([sc.cheap(x) for x in p]))
        source += [PARAMS[j]] * len(vals)
    step = np.radians(REFIT_STEP_DEG)
    k_refit, s_refit = refit_alpha(sc.cheap, q, bends, cheap[1])
    p = np.tile(q, (len(bends), 1))
    p[:, 0] += k_refit * step
    p[:, 1] = bends
    poses.append(p)
    cheap.append(s_refit)
    source += ["beta+alpha"] * len(bends)
    poses, cheap, source = np.concatenate(poses), np.concatenate(cheap), np.array(source)

    truth = np.tile(q, (len(poses), 1))
    off = np.nan_to_num(flex_errors_deg(truth, poses), nan=0.0) > TOL_DEG
    xor = np.full(len(poses), np.inf)
    for i in np.nonzero(off.any(axis=1) & (cheap <= screen))[0]:
        if exact_only:
            xor[i] = cheap[i]
        elif source[i] == "beta+alpha":  # refine alpha' on the exact counts, from the cheap best
            cache = {}

            def score(k, i=i, cache=cache):
                if k not in cache:
                    cache[k] = sc.exact(with_alpha_beta(q, q[0] + k * step, poses[i, 1]))
                return cache[k]

            k = descend(score, round((poses[i, 0] - q[0]) / step), -REFIT_HALF, REFIT_HALF)
            poses[i, 0], xor[i] = q[0] + k * step, cache[k]
        else:
            xor[i] = sc.exact(poses[i])
    err = np.nan_to_num(flex_errors_deg(truth, poses), nan=0.0)  # alpha' may have moved
    off = err > TOL_DEG

    fixed = source != "beta+alpha"
    cols = np.column_stack([off, off.any(axis=1), off[:, 1] & fixed])
    least = np.array([xor[c].min(initial=np.inf) for c in cols.T])
    unresolved = least[None, :] <= np.array(THRESHOLDS)[:, None]
    b = np.nonzero(off[:, 1])[0]
    fool = canonical_array(poses[b[xor[b] <= LIST_T]])[:, 1]
    span = (fool.min(), fool.max()) if fool.size else (np.nan, np.nan)
    b = b[np.lexsort((err[b, 1], xor[b]))[0]]  # the least count; of equal counts, the nearest
    best = (canonical_array(poses[b]), xor[b], source[b])
    local = determined_parameters(scene, q)[0]
    return FrameResult(seed, index, q, unresolved, least, best, span, sc.n_cheap, sc.n_exact, local)


def deg(x):
    return " ".join(f"{v:7.1f}" for v in np.degrees(x))


def report(results, args, elapsed):
    U = np.array([r.unresolved for r in results], float)  # (frames, T, columns)
    share = 100 * U.mean(axis=0)
    n = len(results)
    head = f"{'T (px)':>7} |" + "".join(f"{c:>8}" for c in COLUMNS[:5]) + " | " + COLUMNS[5]
    print(
        f"Mask observability at {TOL_DEG:g} deg: G3, default scene, seeds {' '.join(map(str, args.seeds))}, "
        f"{args.n} frames each ({n} frames){', exact scoring' if args.exact else f', screen {args.screen} px'}"
    )
    for title, tab in (("unresolved frames (%)", share), ("max Acc5 a mask-only estimator can be sure of (%)",
                                                           100 - share)):
        print(f"\n{title}\n{head}")
        for t, T in enumerate(THRESHOLDS):
            row = tab[t]
            print(f"{T:>7} |" + "".join(f"{v:8.1f}" for v in row[:5]) + f" | {row[5]:8.1f}")
    local = 100 * np.mean([r.local for r in results], axis=0)
    print("\nlocal test (library determined_parameters: +-5 deg changes the mask beyond render noise), determined (%)\n"
          f"{'':>7} |" + "".join(f"{v:8.1f}" for v in local))
    screen = max(THRESHOLDS) if args.exact else args.screen
    least = np.array([r.least for r in results])
    cells = [f"{v:8.0f}" if np.isfinite(v) else f"{'>' + str(screen):>8}" for v in np.median(least, axis=0)]
    print(f"\nleast XOR (px) of an alternative > {TOL_DEG:g} deg off, median over frames\n{'':>7} |"
          + "".join(cells[:5]) + f" | {cells[5]}")
    t_list = THRESHOLDS.index(LIST_T)
    print(f"\nframes with beta unresolved at T = {LIST_T} px (degrees; alt: the alternative with the least "
          "XOR, of equal ones the nearest, canonical)")
    for seed in args.seeds:
        rows = [r for r in results if r.seed == seed and r.unresolved[t_list, 1]]
        print(f"seed {seed}: {len(rows)} of {sum(r.seed == seed for r in results)} frames"
              + (": " + " ".join(str(r.index) for r in rows) if rows else ""))
        if rows:
            print(f"  {'i':>3}   {'alpha':>7} {'beta':>7} {'gamma':>7} {'delta':>7} | "
                  f"{'alt a':>7} {'alt b':>7} {'xor':>5}  {'scan':<10} | beta' within {LIST_T} px, > 5 deg off")
        for r in rows:
            p, x, src = r.best_beta
            print(f"  {r.index:3d}   {deg(r.truth)} | {deg(p[:2])} {x:5.0f}  {src:<10} | "
                  + " to ".join(f"{v:.0f}" for v in np.degrees(r.beta_span)))
    print(
        f"\nrenders per frame: {np.mean([r.n_cheap for r in results]):.0f} cheap, "
        f"{np.mean([r.n_exact for r in results]):.0f} exact; {elapsed / n:.1f} s/frame CPU, "
        f"{elapsed / 60:.1f} min in all"
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 300])
    ap.add_argument("--n", type=int, default=30, help="frames per seed")
    ap.add_argument("--screen", type=int, default=150,
                    help="cheap XOR count (px) up to which an alternative is rendered exactly")
    ap.add_argument("--exact", action="store_true", help="score every alternative at supersample 4 (slow)")
    args = ap.parse_args()
    scene = default_scene()
    t0 = time.process_time()
    results = []
    with tqdm(total=len(args.seeds) * args.n, unit="frame") as bar:
        for seed in args.seeds:
            for i, f in enumerate(simulate_frames(scene, group="G3", n=args.n, seed=seed)):
                screen = max(THRESHOLDS) if args.exact else args.screen
                results.append(analyse_frame(scene, f.pose.as_array(), seed, i, screen, args.exact))
                bar.update()
    report(results, args, time.process_time() - t0)


if __name__ == "__main__":
    main()
