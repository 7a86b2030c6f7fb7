"""Render the README picture: a synthetic endoscope frame, its mask, and the estimates."""

from __future__ import annotations

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from poseflex_classic.estimators import available, get_flex
from poseflex_classic.flex.eval.pipeline import frames_from_arrays
from poseflex_classic.flex.eval.plotting import plot_frame
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.simulate import simulate_frames


def main(out: str = "docs/demo.png") -> None:
    scene = default_scene()
    f = next(iter(simulate_frames(scene, group="G3", n=1, seed=4)))
    frame = frames_from_arrays([f.name], [f.mask], [f.image])[0]
    poses = {"truth": f.pose}
    for m in available("flex"):
        r = get_flex(m)(scene).estimate(frame)
        poses[m] = r.pose
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.9))
    plot_frame(scene, f.image, {}, ax=axes[0], title="rendered endoscope frame (synthetic, exact)")
    plot_frame(scene, f.mask, poses, ax=axes[1], title="mask with true and estimated backbones")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
