"""The paper's classical baseline (SKL): skeletonise the mask, fit a Bezier curve, recover the PCC
angles. The estimator is :class:`.estimator.SkeletonEstimator` (method ``skeleton``).

Modules, in the order a frame goes through them:

- :mod:`.graph`: the mask's skeleton as a pixel graph and its main path, root to tip;
- :mod:`.bezier`: the robust Bezier curve of that path;
- :mod:`.lift`: depth from the silhouette's width, and the closed-form PCC pose it gives;
- :mod:`.tube`: the tube fit of the pose to the mask's outline (the numpy reference);
- :mod:`._kernel`: its compiled twins (numba);
- :mod:`.judge`: the values the mask allows and the render check, behind the statuses;
- :mod:`.estimator`: the estimator that runs the steps and names the outcome.
"""
