# Stage 5 of the shipped model (issue: real detector masks). Fine-tunes the stage-4 release on
# scenes without six held-out REAL275 training instances (one per category; they form the
# real-shape test, docs/experiments/real_shapes.md), observed through detector-like masks (catre.data.sim.masks:
# leakage onto the support plane, bleed at occlusion borders, flying pixels, holes, truncation)
# and with realistic relative size errors (5-20 %), so that the TS-Head sees sizes worth correcting.
model:
  name: catre_256
  init: src/catre/assets/weights/catre_synth_256.pt  # the stage-4 release
data:
  train:
    root: data/synth/train_heldout6
    synth:
      scenes: 1000
      frames: 2
      seed: 11
      models: [../shared/data/nocs/real_train_spd.pkl]
      abs_scale: ../shared/data/nocs/abs_scale_real_train.pkl
      exclude_models: [bottle_starbuck_norm, bowl_chinese_blue_norm, camera_anastasia_norm,
                       can_porridge_norm, laptop_air_1_norm, mug_vignesh_norm]
      model_prob: 0.3
      workers: 2
  val:
    root: data/synth/val
    max_objects: 256
    synth: {scenes: 40, frames: 2, seed: 9001, workers: 2}
  prior: bundled
  workers: 1
  mask_noise: {clean: 0.25, maskrcnn: 0.45, harsh: 0.3}
noise:
  rot_std_deg: [20, 10, 5, 2.5, 1.25]
  size_rel_std: [0.2, 0.1, 0.05]
optim:
  batch_size: 16
  max_steps: 3000
  iters: 4
  iters_warmup_epochs: 0
  lr: 1.0e-4
  warmup_iters: 20
  precision: bf16
  seed: 5
log:
  out_dir: runs/synth_cpu_masks
  checkpoint_every_steps: 200
  checkpoint_every_minutes: 5
  val_every_steps: 1200
  log_every_steps: 20
