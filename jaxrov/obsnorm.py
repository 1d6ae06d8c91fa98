"""The observation normalisation shared by the trainer and the frozen policy.

The trainer keeps running statistics of the raw observations (:class:`jaxrov.ppo.ObsStats`)
and the policy file carries them (:mod:`jaxrov.export`); both normalise as
``clip((obs - mean) / sqrt(var + OBS_NORM_EPS), -clip, clip)``. This module holds the one
constant they share and imports nothing, so the vehicle (NumPy only) reads it too.
"""

#: Added to the running variance before the square root: a constant feature (variance 0)
#: normalises to 0 rather than dividing by zero.
OBS_NORM_EPS = 1e-8
