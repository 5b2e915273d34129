"""Inference backends. Each sees the model only through the :class:`sgprob.logdensity.LogDensity` protocol
(or, for the particle filter, through batched propose / log-weight callables).

- :mod:`sgprob.inference.mcmc`: ensemble MCMC (emcee) with an autocorrelation-time stopping rule.
- :mod:`sgprob.inference.particle`: sequential importance resampling with filterpy's resamplers.
"""

from sgprob.inference import mcmc, particle
from sgprob.inference.mcmc import map_frames

__all__ = ["map_frames", "mcmc", "particle"]
