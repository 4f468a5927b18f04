"""The working precision of the derive engine's real arithmetic, in one place.

Every numeric rank, singular value, identity check and real Taylor series of
:mod:`obsanalysis.symbolic` runs with mpmath at :data:`DPS` significant digits; a singular
value counts as zero below ``RANK_RTOL * max(shape) * sigma_max``. Entries that are
identically zero evaluate to about ``10**-DPS`` relative, genuine ones at a random point
to many orders of magnitude above the threshold.
"""

DPS = 50                # mpmath precision (significant digits) of every real computation
RANK_RTOL = 1e-30       # relative singular-value threshold at DPS digits
WIDER_SCALES = (10, 100, 1000)
"""Where no point of [-2, 2] is usable (a model defined on part of the space only, e.g.
``sqrt(psi - 5)``), random points are drawn again from boxes this many times wider, by the
numeric rank and the real Taylor series alike."""
