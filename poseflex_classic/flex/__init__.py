"""The flexible (PCC) surgical arm: its model, simulator, data files, estimators and evaluation.

Each folder or module is one part; a part imports only from the parts listed before it:

1. :mod:`.model`: the arm under piecewise constant curvature (``ArmConfig``, ``PCCPose``, the one
   forward kinematics), the scene (camera placement, ``scene.yaml``) and the paper's shape prior.
   Camera geometry is shared with the serial arm: :mod:`poseflex_classic.camera`.
2. :mod:`.mask` (the one mask clean-up and signed-distance convention, outside > 0) and
   :mod:`.segment` (the colour segmenter).
3. :mod:`.base`: the estimator interface (``FlexFrame`` in, ``FlexResult`` out), the SPEC status
   vocabulary, the one input check and the option check.
4. :mod:`.io`: dataset folders, pose CSVs and video input.
5. :mod:`.sim`: the exact renderer, corruptions, random scenes, G1/G2/G3 datasets, sequences.
6. one folder per estimator: :mod:`.skeleton` (the paper's SKL baseline), :mod:`.fit` (the
   render-and-compare silhouette fit and its public solver) and :mod:`.track` (filterpy tracking
   on the fit's solver); the registry that names them is :mod:`poseflex_classic.estimators`.
7. :mod:`.eval`: paper-style metrics, dataset runs, the benchmarks and plots.
"""
