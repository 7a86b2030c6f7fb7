"""Render-and-compare fit of the PCC pose to the mask (method ``fit``).

- :mod:`.casadi_model`: the CasADi twin of the kinematics and the distorting camera;
- :mod:`._kernel`: the compiled residuals, cover tests and Levenberg-Marquardt algebra (numba);
- :mod:`.solver`: :class:`~.solver.SilhouetteSolver`, built once per scene, and its results,
  :class:`~.solver.FitSolution` (what a tracker composes);
- :mod:`.estimator`: :class:`~.estimator.SilhouetteFitEstimator`, the per-frame estimator on it.
"""
