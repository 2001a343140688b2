"""vitjax: DINO ViT-S/8 patch segmentation and potential-field steering for Duckietown, in JAX.

The model library: importable with jax, flax, optax, orbax and numpy only (never torch).
"""

__version__ = "0.1.0"
from vitjax.segmenter import load  # noqa: E402,F401  (the trained model of a train.run directory)
