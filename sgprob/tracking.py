"""One entry point for the three tracking backends (MAP, MCMC, particle filter).

Each backend module under :mod:`sgprob.inference` has its own ``track(bundle, observations, ...)``;
this module only chooses one and passes on the options that backend understands.
"""

from __future__ import annotations

from sgprob.errors import InputError

BACKENDS = ("map", "mcmc", "pf")


def track(bundle, observations, backend: str = "map", use_prior: bool = True, rng=None, progress: bool = False,
          particles: int = 1000, n_jobs: int = 1, config=None):
    """Track every frame of ``observations`` with ``backend`` -> :class:`~sgprob.results.TrackingResult`.

    ``particles`` is the particle-filter size; ``n_jobs`` the worker processes of the MCMC backend;
    ``config`` the backend's own settings (``MapConfig``, ``McmcConfig`` or ``PFConfig``), defaults when None.
    """
    if backend == "map":
        from sgprob.inference.map import track as track_map

        return track_map(bundle, observations, use_prior=use_prior, rng=rng, progress=progress, config=config)
    if backend == "mcmc":
        from sgprob.inference.pose_mcmc import track as track_mcmc

        return track_mcmc(bundle, observations, use_prior=use_prior, rng=rng, progress=progress, n_jobs=n_jobs,
                          config=config)
    if backend == "pf":
        from sgprob.inference.pose_particle import track as track_pf

        return track_pf(bundle, observations, use_prior=use_prior, rng=rng, progress=progress,
                        n_particles=particles, config=config)
    raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
