"""Face motion from orofacial surface EMG (Kuratate et al. §2.1).

Raw EMG (:mod:`.io`: npz recording folder, EDF/BDF, C3D) -> envelopes at the motion
frame times (:mod:`.preprocess`) -> recurrent estimators of the face PCs
(:mod:`.ar2`: paper Eq. 1; :mod:`.rnn`: paper Eq. 2; :mod:`.ctxmlp`: window network +
AR(1) error carry-over, the default; dispatcher :mod:`.methods`) run
closed loop, optionally with resets to measured values (:mod:`.resets`); training and
evaluation in :mod:`.train`; FaceTrack output in :mod:`.pipeline`; CLI in :mod:`.cli`.

No public recording pairs EMG with 3-D face motion: the shipped models are trained on
``../shared/data/grid_s1_emg``, real GRID s1 face motion with *simulated* EMG.
"""

from .methods import DEFAULT_EMG_METHOD, EMG_METHODS, make_emg_estimator  # noqa: F401
