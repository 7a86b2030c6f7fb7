"""The paper's classical baseline (SKL): skeletonise the mask, fit a Bezier curve, recover the PCC
angles. The estimator is :class:`.estimator.SkeletonEstimator` (method ``skeleton``)."""
