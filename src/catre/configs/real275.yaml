# The paper's setting (DESIGN.md §5): REAL275 training split, one model for all six categories,
# N_o = N_p = 1024, batch 16, 120 epochs, Ranger lr 1e-4, warm-up + flat + cosine.
# Point data.train.root at NOCS/Real/train (with SPD's *_label.pkl files) and
# data.mean_shape_path at obj_models/cr_normed_mean_model_points_spd.pkl.
model:
  name: catre
data:
  train:
    root: datasets/NOCS/Real/train
    intrinsics: real275
  prior: mean_shape
  mean_shape_path: datasets/NOCS/obj_models/cr_normed_mean_model_points_spd.pkl
  workers: 8
optim:
  batch_size: 16
  epochs: 120
  iters: 4
  iters_warmup_epochs: 4
  lr: 1.0e-4
  warmup_iters: 1000
  warmup_factor: 0.001
  anneal_point: 0.72
  precision: bf16
log:
  out_dir: runs/real275
