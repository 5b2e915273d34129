"""sgprob: probabilistic 3D human pose tracking with learned Scaled-GPLVM pose priors."""

__version__ = "0.1.0"
