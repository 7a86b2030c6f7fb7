"""The flexible (PCC) surgical arm: its model, simulator, data files, estimators and evaluation.

Each folder is one part, and a module may import only from the parts above it in this list:

- :mod:`.model`: the arm under piecewise constant curvature (``ArmConfig``, ``PCCPose``, the one
  forward kinematics), the scene (camera placement, ``scene.yaml``) and the paper's shape prior.
- :mod:`.sim`: the exact renderer, corruptions, G1/G2/G3 datasets and simulated sequences.
- :mod:`.io`: dataset folders, pose CSVs and video input.
- :mod:`.base`: the estimator interface (``FlexFrame`` in, ``FlexResult`` out);
  :mod:`.segment`: the image segmenter every estimator uses on colour input.
- one folder per estimator: :mod:`.skeleton` (the paper's SKL baseline), :mod:`.fit` (the
  render-and-compare silhouette fit, with its public solver) and :mod:`.track` (filterpy tracking
  on the fit's measurements); the registry that names them is :mod:`poseflex_classic.estimators`.
- :mod:`.eval`: paper-style metrics, dataset runs, the benchmark and plots.
"""
