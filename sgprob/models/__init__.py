"""Latent-variable pose priors: Scaled GPLVM and probabilistic PCA, and their model files."""

from sgprob.models.io import FORMAT, PriorBundle, load_model, save_model
from sgprob.models.pca import PPCA
from sgprob.models.sgplvm import SGPLVM

__all__ = ["FORMAT", "PPCA", "SGPLVM", "PriorBundle", "load_model", "save_model"]
