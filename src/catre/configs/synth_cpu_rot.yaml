# Stage 2 of the shipped model: continues from stage 1 (`catre train synth_cpu`) with twice the
# paper's rotation noise, a 3x learning rate and 2 iterations per sample. Stage 1 alone learned
# translation and size but not rotation in its ~8 epochs; this stage is what taught the Rot-Head
# (see MODEL_CARD.md). Same data as synth_cpu.
model:
  name: catre_256
  init: runs/synth_cpu/last.pt  # stage 1's final state (a train state or catre checkpoint)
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
noise:
  rot_std_deg: [20, 10, 5, 2.5]  # the paper's {10, 5, 2.5, 1.25} doubled
optim:
  batch_size: 16
  max_steps: 5000
  iters: 2
  iters_warmup_epochs: 1
  lr: 3.0e-4
  warmup_iters: 50
  precision: bf16
  seed: 0
log:
  out_dir: runs/synth_cpu_rot
  checkpoint_every_steps: 200
  checkpoint_every_minutes: 5
  val_every_steps: 2500
  log_every_steps: 20
