"""Render-and-compare fit of the PCC pose to the mask (method ``fit``): the CasADi silhouette
model (:mod:`.casadi_model`), its compiled kernels (:mod:`._kernel`) and the estimator
(:mod:`.estimator`)."""
