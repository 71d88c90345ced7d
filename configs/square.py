"""robomimic Square, trained on robomimic's human demonstrations and evaluated in robosuite.

Variants (``--config=configs/square.py:<variant>``): ``image`` (default), ``lowdim``, each with ``_transformer`` (the
transformer denoiser instead of the CNN) and/or ``_mh`` (multi-human demos instead of proficient-human), e.g.
``image_transformer_mh``; ``smoke`` / ``smoke_image`` for tests. See dp_jax/robomimic_config.py for the
hyperparameters and where the dataset (``dataset.path``) comes from.
"""

from dp_jax import robomimic_config

VARIANTS = robomimic_config.variants()


def get_config(variant: str | None = None):
    return robomimic_config.make_config("square", variant or "image")
