"""Unsupervised training of the registration model on raw RGB-D sequences: the training loop (``loop``:
pair sampling, frame cache, checkpoints, log and curves) and the pipeline's train stage (``adapt``: fine-tune
on the sequence itself, then adopt the weights or not). ``train`` and its result types are re-exported here.
"""

from recon.train.loop import TrainProgress, TrainResult, train

__all__ = ["TrainProgress", "TrainResult", "train"]
