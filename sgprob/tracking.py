"""One entry point for the three tracking backends (MAP, MCMC, particle filter).

Each backend module under :mod:`sgprob.inference` has its own ``track(bundle, observations, ...)``;
this module only chooses one and passes on the options that backend understands.
"""

from __future__ import annotations

import numpy as np

from sgprob.errors import InputError

BACKENDS = ("map", "mcmc", "pf")


def backend_config(backend: str, overrides: dict | str | None = None, **fields):
    """The backend's configuration (``MapConfig``, ``McmcConfig`` or ``PFConfig``) with ``overrides``.

    ``overrides``: a dict or a JSON object string of field values (lists become tuples; an ``McmcConfig``'s
    ``map_config`` may itself be such a dict); ``fields`` are applied after them. Unknown fields, malformed
    JSON and invalid values raise :class:`InputError` naming the field.
    """
    import dataclasses
    import json

    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if isinstance(overrides, str):
        try:
            overrides = json.loads(overrides)
        except json.JSONDecodeError as exc:
            raise InputError(f"config: not valid JSON ({exc.msg} at character {exc.pos})") from None
    if not isinstance(overrides or {}, dict):
        raise InputError(f"config must be a JSON object of field values, got {type(overrides).__name__}")
    values = {**(overrides or {}), **fields}
    if backend == "map":
        from sgprob.inference.map import MapConfig as cls
    elif backend == "mcmc":
        from sgprob.inference.pose_mcmc import McmcConfig as cls
    else:
        from sgprob.inference.pose_particle import PFConfig as cls
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise InputError(f"config: unknown {cls.__name__} field(s) {unknown}; known: {sorted(known)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    if isinstance(values.get("map_config"), dict):
        values["map_config"] = backend_config("map", values["map_config"])
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise InputError(f"config: invalid {cls.__name__} values {values}: {exc}") from None


def track(bundle, observations, backend: str = "map", use_prior: bool = True, rng=None, progress: bool = False,
          particles: int = 1000, n_jobs: int = 1, config=None):
    """Track every frame of ``observations`` with ``backend`` -> :class:`~sgprob.results.TrackingResult`.

    ``particles`` is the particle-filter size; ``n_jobs`` the worker processes of the MCMC backend;
    ``config`` the backend's own settings (``MapConfig``, ``McmcConfig`` or ``PFConfig``), defaults when None.
    The result's extras get ``reprojection_rms_px (T,)``, the fit of the point estimate to the keypoints
    (:func:`sgprob.results.image_fit`), and ``sigma_px``, the keypoint noise the backend assumed.
    """
    from sgprob.results import image_fit

    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    config = config if config is not None else backend_config(backend)
    if backend == "map":
        from sgprob.inference.map import track as track_map

        result = track_map(bundle, observations, use_prior=use_prior, rng=rng, progress=progress, config=config)
        sigma_px = config.sigma_px
    elif backend == "mcmc":
        from sgprob.inference.pose_mcmc import track as track_mcmc

        result = track_mcmc(bundle, observations, use_prior=use_prior, rng=rng, progress=progress, n_jobs=n_jobs,
                            config=config)
        sigma_px = config.map_config.sigma_px
    else:
        from sgprob.inference.pose_particle import track as track_pf

        result = track_pf(bundle, observations, use_prior=use_prior, rng=rng, progress=progress,
                          n_particles=particles, config=config)
        sigma_px = config.sigma_px
    result.extras["reprojection_rms_px"] = image_fit(result, observations)
    result.extras["sigma_px"] = np.float64(sigma_px)
    return result
