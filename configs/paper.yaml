# The paper's full training settings (Sec. 4, "Training Details"), for a GPU.
model:
  image_height: 128
  image_width: 128
  feature_dim: 32
  encoder_width: 64
  precision: float32        # the paper trains in float32
  num_correspondences: 400
  subsets_train: 10
  subset_size_train: 80
  estimator_test: subsets   # the paper's test-time pose (recon's default: ransac)
  subsets_test: 100
  subset_size_test: 80
  matching_train: full      # exact matching, as the paper (cheap on a GPU)
  matching_test: full
train:
  steps: 200000
  batch_size: 8
  lr: 1.0e-4
  beta1: 0.9
  beta2: 0.99
  frame_gap: 20
  device: auto
  num_threads: 0
  checkpoint_every: 5000
  log_every: 100
  val_every: 5000
