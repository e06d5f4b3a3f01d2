"""The stages of ``recon run``, each a plain function over arrays, a ``Sequence`` and dataclasses.

prepare (input preparation, colour registration) -> register -> loops -> optimize -> fuse -> export; the train
stage is ``recon.train.adapt``. ``recon.pipeline`` chains them and caches their results in the run directory.
"""
