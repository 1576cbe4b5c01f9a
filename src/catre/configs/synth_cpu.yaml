# The shipped model: trained on this project's synthetic scenes (procedural shapes plus the 18
# REAL275 training instances of the public release) on a 2-core CPU. N_o = N_p = 256: on a CPU
# budget of a few hours it trains 4x more samples than the paper's 1024 points (see MODEL_CARD.md).
model:
  name: catre_256
data:
  train:
    root: data/synth/train
    synth:
      scenes: 1500
      frames: 2
      seed: 1
      models: [../shared/data/nocs/real_train_spd.pkl]
      abs_scale: ../shared/data/nocs/abs_scale_real_train.pkl
      model_prob: 0.25
      workers: 2
  val:
    root: data/synth/val
    max_objects: 256
    synth: {scenes: 40, frames: 2, seed: 9001, workers: 2}
  prior: bundled
  workers: 1
optim:
  batch_size: 16
  epochs: 8
  max_steps: 5400  # the shipped run stopped at step 5176 (time budget), see MODEL_CARD.md
  iters: 4
  iters_warmup_epochs: 1
  lr: 1.0e-4
  warmup_iters: 300
  precision: bf16
  seed: 0
log:
  out_dir: runs/synth_cpu
  checkpoint_every_steps: 200
  checkpoint_every_minutes: 5
  val_every_steps: 1000
  log_every_steps: 20
