"""The UnsupervisedR&R registration model (El Banani et al., CVPR 2021) in plain PyTorch.

encoder -> feature point clouds -> ratio-test correspondences -> randomized weighted Procrustes ->
point-splat rendering of each view from the other view's cloud -> photometric, depth and
correspondence losses. Nothing here reads files; see ``recon.io.formats.checkpoint`` for weights.
"""

from recon.model.network import MODEL_VERSION, RegistrationModel, RegistrationOutput, model_from_checkpoint

__all__ = ["MODEL_VERSION", "RegistrationModel", "RegistrationOutput", "model_from_checkpoint"]
